"""v2.1 -> v3.0 -> v2.1 conversion (``openh_kin.convert``) of a synthetic cohort with every quirk.

The source is ``make_cohort(..., quirks=QUIRKS)``: float32 epoch timestamps, one-element list
columns, a deleted video per leaf, stale ``splits`` and a missing ``episodes.jsonl``, plus
recording gaps. The oracle is :class:`LeafReader` on the source: the output's states must equal
its repaired states (as stored float32), its intervals must be the same, and its video frames
must be bit-identical to the source's (stream copy). The lerobot 0.6.1 load of the same output is
in ``tests/test_convert_lerobot.py``.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pytest
from factories import synthetic_episode

from openh_kin.cli.main import main as cli_main
from openh_kin.convert import (
    CONVERSION_RECORD,
    RECORD_PATH,
    convert,
    convert_leaf,
    cut_video,
    gap_frame_index,
    read_record,
)
from openh_kin.episode import Intervals
from openh_kin.errors import ArgumentError, OutputExistsError, VideoError
from openh_kin.io.lerobot import LeafReader, find_leaves
from openh_kin.io.video import VideoReader, encode_video
from openh_kin.synth import QUIRKS, make_cohort

CAM = "observation.images.endoscope.left"


@pytest.fixture(scope="module")
def quirky(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """The quirky v2.1 cohort, its v3.0 conversion and that converted back to v2.1."""
    base = tmp_path_factory.mktemp("convert")
    src = base / "src"
    manifest = make_cohort(
        src, "main", episodes=7, resolution=(64, 64), episode_frames=(24, 36), quirks=QUIRKS[:5],
        seed=3, gap_share=0.5, gap_frames=(2, 4),
        gap_encoding="frame_index",  # gaps survive float32_epoch only where frame_index jumps
        # QUIRKS[:5]: missing_video_batch re-encodes PNG frames (lossy), which the bit-identity
        # checks here cannot take; tests/test_convert.py tests it on its own
    )  # fmt: skip
    v3 = convert(src, base / "v3", to="v3.0")
    v2 = convert(base / "v3", base / "v2", to="v2.1")
    return {"src": src, "v3": base / "v3", "v2": base / "v2", "manifest": manifest,
            "r3": v3, "r2": v2}  # fmt: skip


def _missing_video_episodes(manifest: Any) -> dict[str, list[int]]:
    return {
        q["leaf"]: list(q["episodes"])
        for q in manifest.data["quirks"]
        if q["quirk"] == "missing_video"
    }


def _state32(ep: Any) -> np.ndarray:
    return ep.state8().astype(np.float32)


def _frames(reader: LeafReader, idx: int) -> np.ndarray:
    with reader.open_video(idx, CAM) as vr:
        return vr.read(list(range(len(vr))))


def test_every_quirk_is_repaired_and_recorded(quirky):
    r3 = quirky["r3"]
    missing = _missing_video_episodes(quirky["manifest"])
    # the cautery leaf has one episode, and the missing_video quirk took its video: no v3.0 leaf
    cautery = quirky["src"] / "Surgical/jhu/lcsr/arcade/cautery"
    assert list(r3.failed) == [cautery] and "no episode can be converted" in r3.failed[cautery]
    assert len(r3.leaves) == 2
    for res in r3.leaves:
        leaf = res.source.relative_to(quirky["src"]).as_posix()
        rec = read_record(res.target)
        assert rec["schema"] == CONVERSION_RECORD.id and rec["source"]["codebase_version"] == "v2.1"
        assert rec["parameters"]["video"] == "stream copy"
        # missing_video: that episode is left out, and listed with the reason
        assert [r["source_episode_index"] for r in rec["rejected"]] == missing[leaf]
        assert "missing_video" in rec["rejected"][0]["reason"]
        kinds = {r["kind"] for e in rec["episodes"] for r in e["repairs"]}
        leaf_kinds = {r["kind"] for r in rec["leaf_repairs"]}
        assert "timestamps_broken" in kinds  # float32_epoch
        assert "singleton_list_column" in kinds  # singleton_lists
        assert "episodes_table_missing" in leaf_kinds  # missing_episodes_jsonl
        src_reader = LeafReader(res.source, root=quirky["src"])
        assert rec["leaf_notes"] == list(src_reader.notes)
        assert any("split" in n for n in rec["leaf_notes"])  # stale_splits
        assert rec["repair_counts"] == res.repair_counts
        # the output needs no repair at all
        out = LeafReader(res.target)
        assert out.repairs == () and out.info.codebase_version == "v3.0"
        assert all(ep.repairs == () for ep in out)
        assert json.loads((res.target / "meta" / "info.json").read_text())["splits"] == {
            "train": f"0:{res.episodes}"
        }


@pytest.mark.parametrize("which", ["v3", "v2"])
def test_states_equal_the_readers_repaired_states_and_frames_are_bit_identical(quirky, which):
    report = quirky["r3" if which == "v3" else "r2"]
    base_src = quirky["src"]
    n_gaps = 0
    for res in report.leaves:
        rec = read_record(res.target)
        rel = res.target.relative_to(quirky[which])
        src = LeafReader(base_src / rel)
        out = LeafReader(res.target)
        assert len(out) == len(rec["episodes"]) == res.episodes
        for e in rec["episodes"]:
            if which == "v3":
                s_idx = e["source_episode_index"]
            else:  # through the v3.0 record back to the original episode
                mid = read_record(quirky["v3"] / rel)["episodes"][e["source_episode_index"]]
                s_idx = mid["source_episode_index"]
            a, b = src.read_episode(s_idx), out.read_episode(e["episode_index"])
            np.testing.assert_array_equal(_state32(b), _state32(a))
            np.testing.assert_array_equal(b.valid, a.valid)
            assert np.array_equal(b.intervals.interval_id, a.intervals.interval_id)
            # synthetic frame indices already jump at gaps, so they are kept as they are
            np.testing.assert_array_equal(b.frame_index, a.frame_index)
            np.testing.assert_array_equal(
                b.timestamp_s, (np.arange(b.n_frames) / b.fps).astype(np.float32)
            )
            assert (b.task, dict(b.tools)) == (a.task, dict(a.tools))
            np.testing.assert_array_equal(_frames(out, e["episode_index"]), _frames(src, s_idx))
            n_gaps += a.intervals.n_gaps
            assert e["recording_gaps"] == a.intervals.n_gaps
    assert n_gaps >= 1  # the converted episodes have recording gaps, and they survived


def test_v2_output_keeps_the_layout_and_a_video_less_episode(quirky, tmp_path):
    leaf = quirky["src"] / "Surgical/jhu/lcsr/arcade/cautery"
    res = convert_leaf(leaf, tmp_path / "cautery", to="v2.1")
    assert res.episodes == 1 and res.rejected == {}
    rec = read_record(res.target)
    assert any(r["kind"] == "missing_video" for r in rec["episodes"][0]["repairs"])
    out = LeafReader(res.target)
    assert (res.target / "meta" / "episodes.jsonl").is_file()
    assert out.meta(0).flags == (f"missing_video:{CAM}",)
    np.testing.assert_array_equal(
        _state32(out.read_episode(0)), _state32(LeafReader(leaf).read_episode(0))
    )


def test_cameras_select_what_is_kept(quirky, tmp_path):
    leaf = quirky["src"] / "Surgical/jhu/lcsr/arcade/cautery"
    res = convert_leaf(leaf, tmp_path / "novideo", to="v3.0", cameras=[])
    assert res.episodes == 1 and res.rejected == {}
    assert LeafReader(res.target).info.video_keys == ()
    with pytest.raises(ArgumentError, match="not video features"):
        convert_leaf(leaf, tmp_path / "x", cameras=["observation.images.nope"])
    with pytest.raises(ArgumentError, match="v2.1 or v3.0"):
        convert_leaf(leaf, tmp_path / "x", to="v2.0")
    with pytest.raises(ArgumentError, match="jobs"):
        convert_leaf(leaf, tmp_path / "x", jobs=0)


def test_outputs_are_never_replaced_without_force_and_jobs_give_the_same_bytes(quirky, tmp_path):
    leaf = quirky["src"] / "Surgical/jhu/lcsr/arcade/cholecystectomy"
    one = convert_leaf(leaf, tmp_path / "a", to="v3.0", jobs=1)
    with pytest.raises(OutputExistsError, match="--force"):
        convert_leaf(leaf, tmp_path / "a", to="v3.0")
    with pytest.raises(OutputExistsError, match="--force"):
        convert(quirky["src"], quirky["v3"], to="v3.0")
    two = convert_leaf(leaf, tmp_path / "b", to="v3.0", jobs=2)
    files_a = sorted(p.relative_to(one.target) for p in one.target.rglob("*") if p.is_file())
    files_b = sorted(p.relative_to(two.target) for p in two.target.rglob("*") if p.is_file())
    assert files_a == files_b
    for rel in files_a:
        assert (one.target / rel).read_bytes() == (two.target / rel).read_bytes(), rel
    again = convert_leaf(leaf, tmp_path / "a", to="v3.0", force=True)
    assert (again.target / RECORD_PATH).read_bytes() == (one.target / RECORD_PATH).read_bytes()


def test_gap_frame_index_marks_gaps_known_only_from_timestamps():
    ep = synthetic_episode(20, gap_after=(6, 12), gap_frames=4)
    assert np.array_equal(gap_frame_index(ep), ep.frame_index)  # already marked: unchanged
    # an Open-H style gap: frame_index 0..T-1, only the timestamp jumps (by 4 frame periods)
    flat = type(ep)(**{**ep.__dict__, "frame_index": np.arange(20),
                       "intervals": Intervals.from_timestamps(ep.timestamp_s, ep.fps)})  # fmt: skip
    assert flat.intervals.n_gaps == 2
    fi = gap_frame_index(flat)
    np.testing.assert_array_equal(fi, ep.frame_index)
    again = Intervals.from_timestamps(np.arange(20) / ep.fps, ep.fps, frame_index=fi)
    assert np.array_equal(again.interval_id, flat.intervals.interval_id)


def test_cut_video_needs_a_keyframe_at_the_episode_start(tmp_path):
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 255, size=(20, 32, 32, 3), dtype=np.uint8)
    src = tmp_path / "long.mp4"
    encode_video(src, frames, fps=30, codec="mpeg4", gop=30)
    with pytest.raises(VideoError, match="keyframe"):
        cut_video(src, tmp_path / "cut.mp4", fps=30, from_timestamp_s=5 / 30, n_frames=6)
    assert not (tmp_path / "cut.mp4").exists()
    cut_video(src, tmp_path / "head.mp4", fps=30, from_timestamp_s=0.0, n_frames=8)
    with VideoReader(tmp_path / "head.mp4", fps=30) as a, VideoReader(src, fps=30) as b:
        assert len(a) == 8
        np.testing.assert_array_equal(a.read(list(range(8))), b.read(list(range(8))))


def test_cli_convert(quirky, tmp_path, capsys):
    leaf = quirky["src"] / "Surgical/jhu/imerse/srth_porcine_chole"
    out = tmp_path / "porcine"
    rc = cli_main(["convert", str(leaf), "--to", "v3.0", "--out", str(out)])
    text = capsys.readouterr().out
    assert rc == 0 and "v2.1 -> v3.0" in text and "left out episode" in text
    assert find_leaves(out) == [out]
    rc = cli_main(["convert", str(leaf), "--to", "v3.0", "--out", str(out)])
    assert rc == 1 and "--force" in capsys.readouterr().err
    rc = cli_main(["convert", str(quirky["src"]), "--to", "v3.0", "--out", str(tmp_path / "all"),
                   "--json"])  # fmt: skip
    obj = json.loads(capsys.readouterr().out)
    assert rc == 1 and len(obj["leaves"]) == 2 and len(obj["failed"]) == 1
    with pytest.raises(SystemExit) as exc:
        cli_main(["convert", "--help"])
    assert exc.value.code == 0 and "stream" in capsys.readouterr().out


@pytest.fixture(scope="module")
def png_batch(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """14 cautery episodes, the last partial batch of 12 (episodes 12, 13) kept as PNG only."""
    base = tmp_path_factory.mktemp("png-batch")
    make_cohort(
        base / "src", "cao", episodes=14, resolution=(64, 48), episode_frames=(20, 30),
        quirks=["missing_video_batch"], gap_share=0.0, seed=4, codec="mpeg4",
    )  # fmt: skip
    return {"src": base / "src", "base": base}


@pytest.mark.parametrize("to", ["v3.0", "v2.1"])
def test_png_served_episodes_are_encoded_and_recorded(png_batch, to):
    """missing_video_batch: no episode is lost; the PNG frames become the episode's video."""
    out = png_batch["base"] / f"out-{to}"
    [lc] = convert(png_batch["src"], out, to=to).leaves
    assert lc.episodes == 14 and lc.rejected == {}
    assert lc.repair_counts == {"video_encoded_from_images": 2}
    rec = read_record(lc.target)
    by_source = {e["source_episode_index"]: e for e in rec["episodes"]}
    for e in range(14):
        kinds = [r["kind"] for r in by_source[e]["repairs"]]
        assert kinds == (["video_encoded_from_images"] if e >= 12 else [])
    assert "PNG encoded with" in rec["parameters"]["video"]
    src, dst = LeafReader(lc.source), LeafReader(lc.target)
    for e in (0, 11, 12, 13):
        assert src.read_episode(e).n_frames == dst.read_episode(e).n_frames
        with src.open_video(e, CAM) as a, dst.open_video(e, CAM) as b:
            assert type(b) is VideoReader and len(a) == len(b)
            fa, fb = np.stack(list(a)).astype(float), np.stack(list(b)).astype(float)
        if e < 12:
            np.testing.assert_array_equal(fa, fb)  # stream copy
        else:
            psnr = 10 * np.log10(255.0**2 / np.mean((fa - fb) ** 2))
            assert 30.0 < psnr < 100.0  # encoded once, lossy
    assert dst.check_videos() == {}


def test_png_episode_with_another_codec_header_is_rejected_with_the_reason(png_batch, monkeypatch):
    """v3.0 joins by stream copy: a re-encoded episode that cannot join is left out, named."""
    import openh_kin.convert as conv

    real = conv._codec_header
    calls = {"n": 0}

    def header(path):
        name, data = real(path)
        if "out-mismatch" in str(path):  # the episode encoded for the output
            calls["n"] += 1
            return name, data + b"-other"
        return name, data

    monkeypatch.setattr(conv, "_codec_header", header)
    [lc] = convert(png_batch["src"], png_batch["base"] / "out-mismatch", to="v3.0").leaves
    assert calls["n"] > 0
    assert sorted(lc.rejected) == [12, 13] and lc.episodes == 12
    assert all("codec header differs" in r and "Convert to v2.1" in r for r in lc.rejected.values())
