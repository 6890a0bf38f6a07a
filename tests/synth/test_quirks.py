"""Tests of openh_kin.synth.quirks: the registry, its checks, and a user quirk end to end."""

from __future__ import annotations

import ast
import inspect
from pathlib import Path

import pytest

from openh_kin.errors import ArgumentError, FormatError
from openh_kin.synth import QUIRKS, make_cohort, quirks
from openh_kin.synth.quirks import (
    QuirkContext,
    check_quirks,
    get_quirk,
    quirk_names,
    register_quirk,
    unregister_quirk,
)

FAST = {"resolution": (96, 54), "episode_frames": (24, 32), "codec": "mpeg4"}


def test_builtin_quirks_are_registered_in_order():
    assert QUIRKS == (
        "float32_epoch",
        "singleton_lists",
        "missing_video",
        "stale_splits",
        "missing_episodes_jsonl",
        "missing_video_batch",
    )
    assert quirk_names()[:6] == QUIRKS
    assert get_quirk("missing_episodes_jsonl").versions == ("v2.1",)
    assert get_quirk("missing_video").versions == ("v2.1", "v3.0")
    assert get_quirk("missing_video_batch").versions == ("v2.1",)
    assert all(get_quirk(q).description for q in QUIRKS)


def test_quirks_never_import_the_generator():
    """The registry breaks the generate <-> quirks cycle: quirks imports no synth module."""
    tree = ast.parse(inspect.getsource(quirks))
    imported = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module:
            imported.add(node.module)
        elif isinstance(node, ast.Import):
            imported.update(a.name for a in node.names)
    assert not {m for m in imported if m.startswith("openh_kin.synth")}
    assert imported & {"openh_kin.errors", "openh_kin.files"}


def test_checks_name_the_quirk_and_the_formats():
    check_quirks(["float32_epoch", "missing_episodes_jsonl"], "v2.1")
    with pytest.raises(
        FormatError, match=r"unknown quirks \['nope', 'bad'\]; known: float32_epoch"
    ):
        check_quirks(["nope", "float32_epoch", "bad"], "v2.1")
    with pytest.raises(
        FormatError, match="quirk missing_episodes_jsonl exists only for v2.1 leaves"
    ):
        check_quirks(["missing_episodes_jsonl"], "v3.0")
    with pytest.raises(ArgumentError, match="already registered"):
        register_quirk("stale_splits")(lambda ctx: {})
    with pytest.raises(ArgumentError, match=r"versions \['v9'\]"):
        register_quirk("new", versions=("v9",))


def test_a_registered_quirk_runs_in_make_cohort(tmp_path: Path):
    seen: list[QuirkContext] = []

    @register_quirk("readme_note", versions=("v3.0",), description="a note in meta/")
    def _note(ctx: QuirkContext) -> dict:
        seen.append(ctx)
        (ctx.leaf / "meta" / "NOTE.txt").write_text(f"{ctx.info['codebase_version']}\n")
        return {
            "files": ["meta/NOTE.txt"],
            "detail": "wrote a note",
            "draw": float(ctx.rng.random()),
        }

    try:
        assert "readme_note" in quirk_names()
        with pytest.raises(FormatError, match="exists only for v3.0"):
            make_cohort(tmp_path / "a", "cao", episodes=1, quirks=["readme_note"], **FAST)
        m = make_cohort(
            tmp_path / "b", "cao", episodes=2, version="v3.0", quirks=["readme_note"], **FAST
        )
        (rec,) = m.data["quirks"]
        assert rec["quirk"] == "readme_note" and rec["leaf"] == m.leaves[0]["path"]
        assert (tmp_path / "b" / rec["leaf"] / "meta" / "NOTE.txt").read_text() == "v3.0\n"
        (ctx,) = seen
        assert ctx.record["path"] == rec["leaf"] and len(ctx.record["episodes"]) == 2
        # the draw comes from the cohort seed: the same seed draws the same value
        m2 = make_cohort(
            tmp_path / "c", "cao", episodes=2, version="v3.0", quirks=["readme_note"], **FAST
        )
        assert m2.data["quirks"][0]["draw"] == rec["draw"]
    finally:
        unregister_quirk("readme_note")
    assert "readme_note" not in quirk_names()


def test_missing_video_batch_leaves_pngs_that_the_reader_serves(tmp_path: Path) -> None:
    """The converter's variant: no mp4 for the last partial batch, PNG frames under images/."""
    import json

    import numpy as np

    from openh_kin.io.lerobot import LeafReader
    from openh_kin.io.video.reader import ImageSequenceReader, VideoReader

    kw = {**FAST, "episodes": 3, "seed": 2, "gap_share": 0.0}
    plain = make_cohort(tmp_path / "a", "main", **kw)
    make_cohort(tmp_path / "b", "main", quirks=["missing_video_batch"], **kw)
    rec = json.loads((tmp_path / "b/synth/main.manifest.json").read_text())["quirks"]
    for lf in plain.leaves:
        leaf_a, leaf_b = tmp_path / "a" / lf["path"], tmp_path / "b" / lf["path"]
        [q] = [r for r in rec if r["leaf"] == lf["path"]]
        n = lf["n_episodes"]
        assert q["episodes"] == list(range(n))  # fewer than 12 episodes: one partial batch
        assert not list((leaf_b / "videos").rglob("*.mp4"))
        info = json.loads((leaf_b / "meta/info.json").read_text())
        assert info["total_videos"] == n  # still counts them
        ra, rb = LeafReader(leaf_a, root=tmp_path / "a"), LeafReader(leaf_b, root=tmp_path / "b")
        assert rb.check_videos() == {}
        for e in range(n):
            assert rb.meta(e).flags == (f"video_from_images:{lf['camera_key']}",)
            assert rb.read_episode(e).flags == rb.meta(e).flags
            with ra.open_video(e) as va, rb.open_video(e) as vb:
                assert type(va) is VideoReader and isinstance(vb, ImageSequenceReader)
                assert len(vb) == len(va) == lf["episodes"][e]["n_frames"] and vb.missing == ()
                want = np.stack(list(va))
                np.testing.assert_array_equal(np.stack(list(vb)), want)  # PNG is lossless
                np.testing.assert_array_equal(vb.read([2, 0, 2]), want[[2, 0, 2]])
                assert vb.shape == va.shape
        assert "Injected defects" in (leaf_b / "meta/README.md").read_text()


def test_missing_video_batch_keeps_whole_batches(tmp_path: Path) -> None:
    m = make_cohort(
        tmp_path, "cao", episodes=12, quirks=["missing_video_batch"], gap_share=0.0, **FAST
    )
    [q] = m.data["quirks"]
    assert q["episodes"] == [] and "fill whole batches of 12" in q["detail"]
    assert len(list((tmp_path / m.leaves[0]["path"] / "videos").rglob("*.mp4"))) == 12
    with pytest.raises(FormatError, match="missing_video_batch exists only for v2.1"):
        make_cohort(tmp_path / "v3", "cao", episodes=2, version="v3.0",
                    quirks=["missing_video_batch"], **FAST)  # fmt: skip
