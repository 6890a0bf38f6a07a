"""Every consumer of recording gaps under both synthetic gap encodings.

``gap_encoding="timestamp"`` (the default, as Open-H's dVRK converter writes): ``frame_index`` is
0..T-1 and a gap is only a timestamp jump. ``gap_encoding="frame_index"``: both jump. Checked
for each: the written columns, the reader's intervals, the manifest's gap records, the offset
convention on the repaired recording clock, and the frame counts of ``make_splits``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from openh_kin.errors import FormatError
from openh_kin.io.lerobot import LeafReader
from openh_kin.splits import EmptyValidationWarning, make_splits
from openh_kin.synth import GroundTruth, Manifest, SynthConfig, make_cohort

KW = {
    "episodes": 4,
    "seed": 11,
    "gap_share": 1.0,
    "resolution": (64, 36),
    "episode_frames": (30, 44),
    "codec": "mpeg4",
}
ENCODINGS = ("timestamp", "frame_index")


@pytest.fixture(scope="module")
def cohorts(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[Path, Manifest]]:
    out = {}
    for enc in ENCODINGS:
        root = tmp_path_factory.mktemp(f"gaps_{enc}")
        out[enc] = (root, make_cohort(root, "main", gap_encoding=enc, **KW))
    return out


def _episodes(m: Manifest) -> list[tuple[dict, dict]]:
    return [(lf, rec) for lf in m.leaves for rec in lf["episodes"]]


@pytest.mark.parametrize("enc", ENCODINGS)
def test_columns_and_manifest_gap_records(cohorts, enc: str) -> None:
    root, m = cohorts[enc]
    assert m.data["parameters"]["gap_encoding"] == enc
    n_gaps = 0
    for lf, rec in _episodes(m):
        f = root / lf["path"] / "data" / "chunk-000" / f"episode_{rec['episode_index']:06d}.parquet"
        tbl = pq.read_table(f, columns=["frame_index", "timestamp"])
        fi = tbl.column("frame_index").to_numpy()
        ts = tbl.column("timestamp").to_numpy().astype(np.float64)
        clock = np.rint(ts * lf["fps"]).astype(np.int64)
        if enc == "timestamp":
            np.testing.assert_array_equal(fi, np.arange(rec["n_frames"]))
        else:
            np.testing.assert_array_equal(fi, clock)
        for g in rec["gaps"]:
            i = g["after_row"]
            n_gaps += 1
            assert g["frame_index_before"] == fi[i] and g["frame_index_after"] == fi[i + 1]
            assert g["clock_index_before"] == clock[i] and g["clock_index_after"] == clock[i + 1]
            assert g["clock_index_after"] - g["clock_index_before"] == g["dropped_frames"] + 1
            step = g["frame_index_after"] - g["frame_index_before"]
            assert step == (1 if enc == "timestamp" else g["dropped_frames"] + 1)
            assert ts[i + 1] - ts[i] == pytest.approx(g["timestamp_jump_s"], abs=1e-5)
    assert n_gaps >= 4  # gap_share 1: every episode has at least one


@pytest.mark.parametrize("enc", ENCODINGS)
def test_reader_intervals_match_the_manifest(cohorts, enc: str) -> None:
    root, m = cohorts[enc]
    for lf, rec in _episodes(m):
        ep = LeafReader(root / lf["path"], root=root).read_episode(rec["episode_index"])
        assert ep.intervals.n_gaps == len(rec["gaps"])
        np.testing.assert_array_equal(ep.intervals.gap_after, [g["after_row"] for g in rec["gaps"]])
        assert ep.repairs == ()  # a gap is not a defect under either encoding


def test_encodings_differ_only_in_the_frame_index_column(cohorts) -> None:
    (ra, ma), (rb, mb) = cohorts["timestamp"], cohorts["frame_index"]
    for (lf, rec), (_, rec_b) in zip(_episodes(ma), _episodes(mb), strict=True):
        assert {k: v for k, v in rec.items() if k != "gaps"} == {
            k: v for k, v in rec_b.items() if k != "gaps"
        }
        a = LeafReader(ra / lf["path"], root=ra).read_episode(rec["episode_index"])
        b = LeafReader(rb / lf["path"], root=rb).read_episode(rec["episode_index"])
        np.testing.assert_array_equal(a.state8(), b.state8())
        np.testing.assert_array_equal(a.timestamp_s, b.timestamp_s)
        np.testing.assert_array_equal(a.intervals.interval_id, b.intervals.interval_id)
        with GroundTruth(ra / lf["ground_truth"]) as ga, GroundTruth(rb / lf["ground_truth"]) as gb:
            x, y = ga.episode(rec["episode_index"]), gb.episode(rec["episode_index"])
            np.testing.assert_array_equal(x.video_frame_index, y.video_frame_index)
            np.testing.assert_array_equal(x.video_state, y.video_state)


@pytest.mark.parametrize("enc", ENCODINGS)
def test_offsets_follow_the_convention_on_the_recording_clock(cohorts, enc: str) -> None:
    """Video frame t shows the state at clock index c[t] + k, c = timestamp * fps (repaired)."""
    root, m = cohorts[enc]
    checked = 0
    for lf, rec in _episodes(m):
        k = rec["offset_frames"]
        ep = LeafReader(root / lf["path"], root=root).read_episode(rec["episode_index"])
        clock = np.rint((ep.timestamp_s - ep.timestamp_s[0]) * ep.fps).astype(np.int64)
        state = ep.state8()
        with GroundTruth(root / lf["ground_truth"]) as gt:
            g = gt.episode(rec["episode_index"])
        np.testing.assert_array_equal(g.video_frame_index, clock + k)
        for t in range(ep.n_frames):
            rows = np.flatnonzero(clock == clock[t] + k)
            if rows.size:
                if ep.intervals.interval_id[t] == ep.intervals.interval_id[rows[0]]:
                    assert rows[0] == t + k  # no gap between them: row t + k
                np.testing.assert_allclose(g.video_state[t], state[:, rows[0]], atol=1e-6)
                checked += 1
            else:  # the shown state lies in a dropped run or outside the episode
                assert clock[t] + k not in clock
    assert checked > 50


@pytest.mark.parametrize("enc", ENCODINGS)
def test_split_frame_counts_are_the_rows(cohorts, enc: str) -> None:
    root, m = cohorts[enc]
    with pytest.warns(EmptyValidationWarning):  # 4 episodes are too few for validation sets
        splits = make_splits(root, "main", seed=0, allow_empty_val=True)
    want = {rec["key"]: rec["n_frames"] for _, rec in _episodes(m)}
    assert {k: a.n_frames for k, a in splits.episodes.items()} == want


def test_float32_epoch_loses_timestamp_only_gaps_and_says_so(tmp_path: Path) -> None:
    kw = {**KW, "episodes": 3}
    m = make_cohort(tmp_path, "main", quirks=["float32_epoch"], **kw)
    for lf, rec in _episodes(m):
        ep = LeafReader(tmp_path / lf["path"], root=tmp_path).read_episode(rec["episode_index"])
        assert ep.intervals.n_gaps == 0 < len(rec["gaps"])  # the clock held the only trace
        [rep] = [r for r in ep.repairs if r.kind == "timestamps_broken"]
        assert "gaps could not be detected" in rep.detail


def test_unknown_gap_encoding_is_refused() -> None:
    with pytest.raises(FormatError, match="gap_encoding='rows': expected one of timestamp"):
        SynthConfig(cohort="main", episodes=3, gap_encoding="rows").validate()
