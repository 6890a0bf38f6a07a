"""Segmenters: gt (shuffled, arm-free), masks (PNG folder, HDF5, corrupt files), classical."""

from __future__ import annotations

from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest

from openh_kin.errors import ArgumentError, DatasetNotFoundError, FormatError
from openh_kin.io.lerobot import LeafReader
from openh_kin.perception.segmenters import (
    ClassicalSegmenter,
    EpisodeRef,
    GroundTruthSegmenter,
    MaskSegmenter,
    instances_from_labels,
    make_segmenter,
)
from openh_kin.synth import GroundTruth

LEAF = "Surgical/jhu/lcsr/arcade/cholecystectomy"


def ref_of(root: Path, episode: int = 0) -> EpisodeRef:
    leaf_dir = root / LEAF
    with GroundTruth(leaf_dir / "synth" / "ground_truth.h5") as gt:
        lab = gt.labels(episode, [0])
        n = gt.episode(episode).n_frames
    return EpisodeRef(
        f"{LEAF}/episode_{episode:06d}", LEAF, leaf_dir, episode, n, (lab.shape[2], lab.shape[1])
    )


def test_instances_from_labels() -> None:
    lab = np.zeros((4, 6), np.uint8)
    lab[0, :3] = [1, 2, 3]
    lab[3, 3:] = [5, 8, 8]
    got = instances_from_labels(lab)
    assert len(got) == 2
    assert got[0].parts is not None and got[0].parts[0, :3].tolist() == [1, 2, 3]
    assert got[1].parts is not None and got[1].parts[3, 3:].tolist() == [1, 4, 4]
    assert got[1].mask.sum() == 3
    plain = instances_from_labels(lab, "instances", scores=[0.5])
    assert [int(i.mask.sum()) for i in plain] == [1, 1, 1, 1, 2] and plain[0].score == 0.5
    assert all(i.parts is None for i in plain)
    assert instances_from_labels(np.zeros((3, 3), np.uint8)) == []
    with pytest.raises(ArgumentError, match="encoding"):
        instances_from_labels(lab, "rgb")


def test_gt_segmenter_shuffles_and_carries_no_arm(synth_root: Path) -> None:
    ref = ref_of(synth_root)
    seg = GroundTruthSegmenter(seed=0)
    seg.begin_episode(ref)
    frames = list(range(ref.n_frames))
    batch = seg.segment_batch([None] * len(frames), frames)
    with GroundTruth(ref.leaf_dir / "synth" / "ground_truth.h5") as gt:
        lab = gt.labels(0)
    first_is_psm2 = []
    for t, insts in enumerate(batch):
        present = [a for a in (0, 1) if ((lab[t] > 4 * a) & (lab[t] <= 4 * a + 4)).any()]
        assert len(insts) == len(present)
        for i in insts:
            assert i.parts is not None and set(np.unique(i.parts[i.mask])) <= {1, 2, 3, 4}
            assert not hasattr(i, "arm")
        if len(insts) == 2:
            arm_of_first = int(lab[t][insts[0].mask].max() > 4)
            first_is_psm2.append(arm_of_first)
    # both orders occur: the emission order says nothing about the arm
    assert 0 < sum(first_is_psm2) < len(first_is_psm2)
    # deterministic for a seed
    seg2 = GroundTruthSegmenter(seed=0)
    seg2.begin_episode(ref)
    again = seg2.segment_batch([None] * 3, [0, 1, 2])
    assert all(
        np.array_equal(a.mask, b.mask)
        for x, y in zip(batch[:3], again, strict=True)
        for a, b in zip(x, y, strict=True)
    )
    bad = EpisodeRef(ref.key, ref.leaf, ref.leaf_dir, 0, ref.n_frames + 1, ref.size)
    with pytest.raises(FormatError, match="label frames but its video has"):
        seg2.begin_episode(bad)


def write_png_masks(root: Path, out: Path, episode: int = 0) -> Path:
    ref = ref_of(root, episode)
    folder = out / ref.key
    folder.mkdir(parents=True)
    with GroundTruth(ref.leaf_dir / "synth" / "ground_truth.h5") as gt:
        lab = gt.labels(episode)
    for t in range(lab.shape[0]):
        cv2.imwrite(str(folder / f"{t:06d}.png"), lab[t])
    return folder


def test_mask_segmenter_png_folder(synth_root: Path, tmp_path: Path) -> None:
    folder = write_png_masks(synth_root, tmp_path / "masks")
    ref = ref_of(synth_root)
    seg = make_segmenter("masks", masks=tmp_path / "masks")
    seg.begin_episode(ref)
    got = seg.segment_batch([None, None], [0, 5])
    gt = GroundTruthSegmenter()
    gt.begin_episode(ref)
    want = gt.segment_batch([None, None], [0, 5])
    for g, w in zip(got, want, strict=True):
        assert sorted(int(i.mask.sum()) for i in g) == sorted(int(i.mask.sum()) for i in w)
    assert seg.parameters()["layout"] == "png"  # type: ignore[attr-defined]
    # a truncated PNG: one line naming the file, the episode and the frame
    png = folder / "000003.png"
    png.write_bytes(png.read_bytes()[:40])
    with pytest.raises(FormatError) as info:
        seg.segment_batch([None], [3])
    msg = str(info.value)
    assert str(png) in msg and ref.key in msg and "frame 3" in msg and "\n" not in msg
    (folder / "000004.png").unlink()
    with pytest.raises(FormatError, match="frame 4 is missing"):
        seg.segment_batch([None], [4])
    cv2.imwrite(str(folder / "000006.png"), np.zeros((10, 10), np.uint8))
    with pytest.raises(FormatError, match="has shape"):
        seg.segment_batch([None], [6])
    other = EpisodeRef(f"{LEAF}/episode_000009", LEAF, ref.leaf_dir, 9, ref.n_frames, ref.size)
    with pytest.raises(DatasetNotFoundError, match="no label maps"):
        seg.begin_episode(other)


def test_mask_segmenter_hdf5(synth_root: Path, tmp_path: Path) -> None:
    ref = ref_of(synth_root)
    path = tmp_path / "masks.h5"
    with GroundTruth(ref.leaf_dir / "synth" / "ground_truth.h5") as gt:
        lab = gt.labels(0)
    with h5py.File(path, "w") as f:
        f.attrs["encoding"] = "parts4"
        f.create_dataset(f"{ref.key}/labels", data=lab, chunks=(1, *lab.shape[1:]), fletcher32=True)
        f.create_dataset(f"{ref.key}/scores", data=np.full((lab.shape[0], 2), 0.8))
    seg = MaskSegmenter(path)
    seg.begin_episode(ref)
    got = seg.segment_batch([None], [2])[0]
    assert len(got) >= 1 and all(i.score == pytest.approx(0.8) for i in got)
    # damage the bytes of frame 2's chunk: one line naming file, episode and frame
    seg.close()
    with h5py.File(path) as f:
        off = f[f"{ref.key}/labels"].id.get_chunk_info(2).byte_offset
    with open(path, "r+b") as fh:
        fh.seek(off + 4)
        fh.write(b"\xff\x00\xff\x00\xff\x00")
    seg = MaskSegmenter(path)
    seg.begin_episode(ref)
    with pytest.raises(FormatError) as info:
        seg.segment_batch([None], [2])
    msg = str(info.value)
    assert str(path) in msg and ref.key in msg and "frame 2" in msg and "\n" not in msg
    seg.close()
    with h5py.File(path, "r+") as f:
        del f[f"{ref.key}/labels"]
        f.create_dataset(f"{ref.key}/labels", data=lab[:3])
    seg = MaskSegmenter(path)
    with pytest.raises(FormatError, match="expected"):
        seg.begin_episode(ref)
    seg.close()
    (tmp_path / "junk.h5").write_bytes(b"junk")
    with pytest.raises(FormatError, match="not a readable HDF5"):
        MaskSegmenter(tmp_path / "junk.h5")


def test_classical_segmenter_on_a_rendering(synth_root: Path) -> None:
    reader = LeafReader(synth_root / LEAF)
    with reader.open_video(0) as video:
        frames = video.read([0, 10])
    with GroundTruth(synth_root / LEAF / "synth" / "ground_truth.h5") as gt:
        lab = gt.labels(0, [0, 10])
    seg = ClassicalSegmenter()
    for f, lb in zip(frames, lab, strict=True):
        insts = seg.segment(f)
        truth = [(lb > 4 * a) & (lb <= 4 * a + 4) for a in (0, 1) if (lb > 4 * a).any()]
        truth = [m for m in truth if m.sum() > 30]
        assert len(insts) == len(truth)
        for m in truth:  # each true instrument is matched by one instance with IoU > 0.6
            ious = [float((m & i.mask).sum() / (m | i.mask).sum()) for i in insts]
            assert max(ious) > 0.6, ious
        for i in insts:
            assert i.parts is not None and (i.parts[i.mask] > 0).all()
            assert 0.0 <= i.score <= 1.0
    with pytest.raises(ArgumentError, match="needs decoded frames"):
        seg.segment_batch([None], [0])


def test_make_segmenter_errors() -> None:
    with pytest.raises(ArgumentError, match="must be one of"):
        make_segmenter("nope")
    with pytest.raises(ArgumentError, match="--masks"):
        make_segmenter("masks")
    with pytest.raises(ArgumentError, match="needs weights"):
        make_segmenter("sam3")


def test_classical_segmenter_names_the_blue_jaw_left(synth_root: Path) -> None:
    """Jaw pixels the classical segmenter labels agree with the true left/right jaw."""
    agree = total = 0
    seg = ClassicalSegmenter()
    with GroundTruth(synth_root / LEAF / "synth" / "ground_truth.h5") as gt:
        labels = {ep: gt.labels(ep) for ep in gt.episode_indices}
    for ep, lab in labels.items():
        with LeafReader(synth_root / LEAF).open_video(ep) as video:
            frames = list(video)
        for f, lb in zip(frames, lab, strict=True):
            for inst in seg.segment(f):
                assert inst.parts is not None
                for a in (0, 1):
                    truth = lb.astype(np.int16) - 4 * a
                    jaws = inst.mask & (truth >= 3) & (truth <= 4) & (inst.parts >= 3)
                    if jaws.sum() < 20:
                        continue
                    agree += int((inst.parts[jaws] == truth[jaws]).sum())
                    total += int(jaws.sum())
    assert total > 500
    assert agree / total > 0.7, agree / total  # mirror-symmetric guessing gives about 0.5


def _drawn(
    shafts: list[tuple[list[tuple[int, int]], list[tuple[int, int]]]],
) -> tuple[np.ndarray, list[np.ndarray]]:
    """A 320 x 180 frame of red tissue with dark shafts and grey metal drawn far to near.

    Each shaft is ``(shaft polygon, metal polygon)`` in pixel ``(x, y)``; the truth of each is
    its visible pixels (later shafts occlude earlier ones).
    """
    frame = np.zeros((180, 320, 3), np.uint8)
    frame[:] = (190, 90, 70)
    owner = np.full((180, 320), -1, np.int64)
    for i, (shaft, metal) in enumerate(shafts):
        layer = np.zeros((180, 320), np.uint8)
        cv2.fillPoly(layer, [np.array(shaft, np.int32)], 1)
        frame[layer > 0] = (35, 35, 40)
        owner[layer > 0] = i
        layer[:] = 0
        cv2.fillPoly(layer, [np.array(metal, np.int32)], 1)
        frame[layer > 0] = (185, 185, 195)
        owner[layer > 0] = i
    return frame, [owner == i for i in range(len(shafts))]


@pytest.mark.parametrize(
    "case",
    [
        # side by side: tapered shafts from the left and right borders meet along an edge
        [
            (
                [(0, 65), (0, 122), (187, 130), (187, 95)],
                [(187, 97), (187, 128), (207, 118), (207, 106)],
            ),
            (
                [(319, 73), (319, 130), (160, 105), (160, 72)],
                [(160, 74), (160, 103), (140, 95), (140, 82)],
            ),
        ],
        # a crossing: the far instrument continues beyond the near one
        [
            (
                [(0, 20), (0, 50), (230, 130), (230, 112)],
                [(230, 113), (230, 129), (250, 125), (250, 118)],
            ),
            (
                [(319, 10), (319, 45), (90, 140), (90, 122)],
                [(90, 123), (90, 139), (70, 136), (70, 128)],
            ),
        ],
        # the tip of one instrument touches the side of the other's wrist
        [
            (
                [(0, 40), (0, 80), (200, 95), (200, 78)],
                [(200, 79), (200, 94), (225, 90), (225, 82)],
            ),
            (
                [(319, 120), (319, 160), (215, 120), (215, 103)],
                [(215, 104), (215, 119), (200, 100), (207, 94)],
            ),
        ],
    ],
    ids=["side_by_side", "crossing", "tip_to_wrist"],
)
def test_classical_split_of_touching_instruments(
    case: list[tuple[list[tuple[int, int]], list[tuple[int, int]]]],
) -> None:
    """Each instrument of a merged component is recovered (IoU > 0.93, under 6% of its area
    taken from the other; the constant-width bands of the previous split gave 0.84-0.91):
    edge-fitted shaft bands cut where the shaft ends, the 3-px body rule, the nearest-claimed
    rest. The overlap of a crossing has no silhouette cue to the nearer instrument."""
    frame, truth = _drawn(case)
    insts = ClassicalSegmenter().segment(frame)
    assert len(insts) == 2
    for m in truth:
        ious = [float((m & i.mask).sum() / (m | i.mask).sum()) for i in insts]
        best = insts[int(np.argmax(ious))]
        assert max(ious) > 0.93, ious
        assert (best.mask & ~m).sum() < 0.06 * m.sum()


def test_theil_sen_matches_scipy() -> None:
    from scipy.stats import theilslopes

    from openh_kin.perception._classical import _theil_sen

    rng = np.random.default_rng(3)
    for n in (2, 7, 60, 201):
        x = np.sort(rng.uniform(0, 100, n))
        x[n // 3] = x[n // 3 - 1] if n > 3 else x[0]  # a repeated x
        y = 4.0 - 0.3 * x + rng.normal(0, 0.5, n)
        y[: n // 4] += 25.0  # outliers
        ref = theilslopes(y, x)
        assert _theil_sen(x, y) == pytest.approx((ref.slope, ref.intercept), abs=1e-9)
