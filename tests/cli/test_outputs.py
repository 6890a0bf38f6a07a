"""Outputs of every writing command: modes under the umask, unwritable targets, killed runs.

``openh-kin synth`` and ``openh-split make`` are run in-process on a two-episode cohort;
``LeafWriter`` (which ``convert`` and ``synth`` write through) directly for its staging.
"""

from __future__ import annotations

import contextlib
import io
import os
import stat
from collections.abc import Iterator
from pathlib import Path

import pytest
from factories import write_leaf

from openh_kin.cli.main import main
from openh_kin.cli.split import main as split_main
from openh_kin.errors import OutputError
from openh_kin.io.leaf_writer import stale_stages

SYNTH = ["synth", "--cohort", "cao", "--episodes", "2", "--resolution", "32x18",
         "--episode-frames", "8", "10", "--codec", "mpeg4", "--gap-share", "0", "--quiet"]  # fmt: skip


@contextlib.contextmanager
def umask(mask: int) -> Iterator[None]:
    old = os.umask(mask)
    try:
        yield
    finally:
        os.umask(old)


def run(fn: object, argv: list[str]) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = fn(argv)  # type: ignore[operator]
    return rc, out.getvalue(), err.getvalue()


def _not_group_readable(root: Path) -> list[str]:
    bad = []
    for p in [root, *root.rglob("*")]:
        mode = p.stat().st_mode
        need = stat.S_IRGRP | (stat.S_IXGRP if p.is_dir() else 0)
        if mode & need != need:
            bad.append(f"{p.relative_to(root)} {stat.filemode(mode)}")
    return bad


def test_synth_and_split_outputs_are_group_readable_under_umask_022(tmp_path: Path) -> None:
    out = tmp_path / "synth-data"
    with umask(0o022):
        argv = [*SYNTH, "--out", str(out), "--episodes", "8"]
        argv[argv.index("cao")] = "main"
        rc, _, err = run(main, argv)
        assert rc == 0, err
        rc, _, err = run(
            split_main,
            ["make", "--root", str(out), "--cohort", "main", "--out", str(tmp_path / "s.json"),
             "--allow-empty-val"],
        )  # fmt: skip
        assert rc == 0, err
    assert _not_group_readable(out) == []
    assert _not_group_readable(tmp_path / "s.json") == []
    leaf_modes = {stat.S_IMODE(p.stat().st_mode) for p in out.rglob("*") if p.is_dir()}
    assert leaf_modes == {0o755}


def test_leaf_writer_honours_the_umask(tmp_path: Path) -> None:
    with umask(0o027):
        built = write_leaf(tmp_path / "leaf", n_episodes=1)
    modes = {stat.S_IMODE(p.stat().st_mode) for p in [built.path, *built.path.rglob("*")]}
    assert modes <= {0o750, 0o640} and 0o750 in modes and 0o640 in modes


@pytest.mark.parametrize("where", ["parent_is_file", "out_is_file"])
def test_synth_into_an_unusable_folder_is_one_line(tmp_path: Path, where: str) -> None:
    blocker = tmp_path / "blocker"
    blocker.write_text("x")
    target = blocker / "sub" if where == "parent_is_file" else blocker
    rc, _, err = run(main, [*SYNTH, "--out", str(target), "--force"])
    assert rc == 1
    assert err.count("\n") == 1 and err.startswith("openh-kin: error:")


def test_split_make_onto_a_directory_is_one_line(tmp_path: Path) -> None:
    out = tmp_path / "synth-data"
    assert run(main, [*SYNTH, "--out", str(out)])[0] == 0
    (tmp_path / "dir.json").mkdir()
    for extra in ([], ["--force"]):
        rc, _, err = run(
            split_main,
            ["make", "--root", str(out), "--cohort", "cao", "--out", str(tmp_path / "dir.json"),
             "--allow-empty-val", *extra],
        )  # fmt: skip
        assert rc == 1 and err.count("\n") == 1, err


def test_killed_writer_staging_is_cleaned_by_the_next_run(tmp_path: Path) -> None:
    leaf = tmp_path / "leaf"
    dead = tmp_path / ".leaf.writing-999999999-abc"  # no such process
    old_style = tmp_path / ".leaf.writing-k3j2h1"  # older versions put no pid
    live = tmp_path / f".leaf.writing-{os.getpid()}-xyz"
    for d in (dead, old_style, live):
        d.mkdir()
        (d / "part.parquet").write_bytes(b"x")
    assert set(stale_stages(leaf)) == {dead, old_style}
    write_leaf(leaf, n_episodes=1)
    assert not dead.exists() and not old_style.exists() and live.exists()


def test_leaf_writer_parent_is_a_file(tmp_path: Path) -> None:
    (tmp_path / "f").write_text("x")
    with pytest.raises(OutputError, match="cannot write"):
        write_leaf(tmp_path / "f" / "leaf", n_episodes=1)


def test_inspect_reports_a_cohort_without_manifest_as_incomplete(tmp_path: Path) -> None:
    out = tmp_path / "synth-data"
    assert run(main, [*SYNTH, "--out", str(out)])[0] == 0
    rc, text, err = run(main, ["inspect", str(out)])
    assert rc == 0 and "INCOMPLETE" not in text, err
    (out / "synth" / "cao.manifest.json").unlink()  # as if killed before the end
    rc, text, err = run(main, ["inspect", str(out)])
    assert rc == 1
    assert "INCOMPLETE synthetic leaf without a cohort manifest" in text
    assert "incomplete" in err and err.count("\n") == 1
