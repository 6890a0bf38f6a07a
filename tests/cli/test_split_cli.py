"""End-to-end tests of ``openh-split`` (make, show, check, cohorts) on real leaves on disk."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from factories import write_zero_leaf

from openh_kin.cli.split import main

CAM = "observation.images.endoscope.left"
MAIN_LEAVES = (
    "Surgical/jhu/lcsr/arcade/cholecystectomy",
    "Surgical/jhu/imerse/srth_porcine_chole",
    "Surgical/jhu/lcsr/arcade/cautery",
)


def write_leaf(root: Path, rel: str, lengths: list[int], *, force: bool = False) -> Path:
    """A real v2.1 leaf written by LeafWriter: tiny H.264 videos, zero states."""
    return write_zero_leaf(root, rel, lengths, camera=CAM, force=force)


@pytest.fixture(scope="module")
def synth_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("openh")
    rng = np.random.default_rng(0)
    for rel, n in zip(MAIN_LEAVES, (9, 6, 3), strict=True):
        write_leaf(root, rel, rng.integers(3, 9, n).tolist())
    return root


def run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    rc = main(argv)
    out, err = capsys.readouterr()
    return rc, out, err


def test_help_of_every_subcommand(capsys):
    for sub in ([], ["make"], ["show"], ["check"], ["cohorts"]):
        with pytest.raises(SystemExit) as exc:
            main([*sub, "--help"])
        assert exc.value.code == 0
        out = capsys.readouterr().out
        assert "usage: openh-split" in out
    assert main([]) == 2


def test_make_show_check_round_trip(synth_root: Path, tmp_path: Path, capsys):
    out_file = tmp_path / "splits" / "main.json"
    argv = ["make", "--root", str(synth_root), "--cohort", "main", "--folds", "3", "--seed", "0"]
    rc, out, err = run([*argv, "--out", str(out_file)], capsys)
    assert rc == 0, err
    assert "wrote" in out and "18 episodes" in out
    first = out_file.read_bytes()
    # an existing output needs --force, and regeneration is byte-identical
    rc, _, err = run([*argv, "--out", str(out_file)], capsys)
    assert rc == 1 and "already exists; pass --force" in err
    rc, _, _ = run([*argv, "--out", str(out_file), "--force"], capsys)
    assert rc == 0 and out_file.read_bytes() == first
    assert not list(out_file.parent.glob(".*.tmp"))

    rc, out, _ = run(["show", str(out_file)], capsys)
    assert rc == 0
    lines = out.splitlines()
    header = next(ln for ln in lines if ln.startswith("fold"))
    assert header.split() == [
        "fold",
        "split",
        "episodes",
        "groups",
        "frames",
        "cautery",
        "cholecystectomy_training",
        "porcine_cholecystectomy",
    ]
    tv = next(ln for ln in lines if ln.split()[:2] == ["1", "trainval"]).split()
    test = next(ln for ln in lines if ln.split()[:2] == ["1", "test"]).split()
    assert int(tv[2]) == 12 and int(test[2]) == 6
    assert [int(x) for x in test[5:]] == [1, 3, 2]

    rc, out, _ = run(["show", str(out_file), "--json"], capsys)
    obj = json.loads(out)
    assert obj["episodes"] == 18 and obj["policy"] == "kfold" and len(obj["rows"]) == 12

    rc, out, err = run(["check", str(out_file), "--root", str(synth_root)], capsys)
    assert rc == 0, err
    assert "checksum ok" in out and "leaves ok" in out and "regenerates identically" in out


def test_check_detects_tampering(synth_root: Path, tmp_path: Path, capsys):
    f = tmp_path / "s.json"
    assert main(["make", "--root", str(synth_root), "--cohort", "main", "--out", str(f)]) == 0
    obj = json.loads(f.read_text())
    key = sorted(obj["episodes"])[0]
    obj["episodes"][key]["n_frames"] += 1
    f.write_text(json.dumps(obj))
    capsys.readouterr()
    rc, _, err = run(["check", str(f), "--root", str(synth_root)], capsys)
    assert rc == 1
    assert err.count("\n") == 1 and "fails its checksum" in err
    rc, _, err = run(["show", str(f)], capsys)
    assert rc == 1 and "fails its checksum" in err


def test_check_detects_changed_leaves(tmp_path: Path, capsys):
    root = tmp_path / "root"
    for rel, lengths in zip(MAIN_LEAVES, ([4, 5, 6, 7], [3, 4, 5], [5, 6, 7]), strict=True):
        write_leaf(root, rel, lengths)
    f = tmp_path / "s.json"
    assert main(["make", "--root", str(root), "--cohort", "main", "--out", str(f)]) == 0
    capsys.readouterr()
    # a new episode on disk that the splits do not hold
    write_leaf(root, MAIN_LEAVES[1], [3, 4, 5, 6], force=True)
    rc, _, err = run(["check", str(f), "--root", str(root)], capsys)
    assert rc == 1
    assert "srth_porcine_chole changed since the splits were made" in err
    assert "3 usable episodes then, 4 now; new on disk: [3]" in err
    # an episode of the splits gone from disk
    write_leaf(root, MAIN_LEAVES[1], [3, 4, 5], force=True)
    data = next((root / MAIN_LEAVES[2]).rglob("episode_000002.parquet"))
    data.unlink()
    rc, _, err = run(["check", str(f), "--root", str(root)], capsys)
    assert rc == 1 and "cautery changed" in err and "gone from disk: [2]" in err
    (tmp_path / "empty").mkdir()
    rc, _, err = run(["check", str(f), "--root", str(tmp_path / "empty")], capsys)
    assert rc == 1 and "leaf Surgical/jhu/" in err and "is missing under" in err


def test_make_with_manifest_and_missing_episodes(synth_root: Path, tmp_path: Path, capsys):
    keys = [f"{MAIN_LEAVES[0]}/episode_{i:06d}" for i in range(6)]
    keys += [f"{MAIN_LEAVES[1]}/episode_000000", f"{MAIN_LEAVES[2]}/episode_000001"]
    man = tmp_path / "keep.json"
    man.write_text(json.dumps({"episodes": keys}))
    f = tmp_path / "s.json"
    argv = ["make", "--root", str(synth_root), "--cohort", "main", "--manifest", str(man)]
    rc, out, err = run([*argv, "--out", str(f)], capsys)
    assert rc == 0, err
    obj = json.loads(f.read_text())
    assert sorted(obj["episodes"]) == sorted(keys)
    assert obj["inputs"]["manifest"]["kind"] == "keys"
    assert obj["inputs"]["excluded"] == {"not_in_manifest": 18 - 8}
    rc, out, err = run(["check", str(f), "--root", str(synth_root)], capsys)
    assert rc == 0 and "narrowed by manifest" in out
    man.write_text(json.dumps({"episodes": [*keys, f"{MAIN_LEAVES[2]}/episode_000042"]}))
    rc, _, err = run([*argv, "--out", str(tmp_path / "t.json")], capsys)
    assert rc == 1 and "cautery/episode_000042 (no such episode on disk)" in err
    assert not (tmp_path / "t.json").exists()


def test_errors_are_one_line(synth_root: Path, tmp_path: Path, capsys):
    out = str(tmp_path / "x.json")
    rc, _, err = run(["make", "--root", str(synth_root), "--cohort", "nope", "--out", out], capsys)
    assert rc == 1 and "unknown cohort 'nope'; known cohorts: main" in err
    rc, _, err = run(["make", "--root", str(synth_root), "--cohort", "cao", "--out", out], capsys)
    assert rc == 1 and "leaf Surgical/jhu/imerse/cao_cautery_combined not found" in err
    argv = ["make", "--root", str(synth_root), "--cohort", "main", "--folds", "40", "--out", out]
    rc, _, err = run(argv, capsys)
    assert rc == 1 and "n_splits=40 is greater than the number of groups: 18" in err
    rc, _, err = run(
        ["make", "--root", str(synth_root), "--cohort", "jhu_extra", "--out", out], capsys
    )
    assert rc == 1 and "pass an episode manifest" in err
    rc, _, err = run(["show", str(tmp_path / "none.json")], capsys)
    assert rc == 1 and "does not exist" in err
    assert err.count("\n") == 1 and err.startswith("openh-split: error: ")


def test_user_cohort_file_and_cohorts_listing(synth_root: Path, tmp_path: Path, capsys):
    c = tmp_path / "two.json"
    c.write_text(
        json.dumps(
            {
                "name": "two_settings",
                "grouping": "block:2",
                "balance": "setting",
                "camera_key": CAM,
                "leaves": [
                    {"path": MAIN_LEAVES[0], "stratum": "chole"},
                    {"path": MAIN_LEAVES[1], "stratum": "porcine"},
                ],
            }
        )
    )
    f = tmp_path / "s.json"
    rc, _, err = run(
        ["make", "--root", str(synth_root), "--cohort", str(c), "--out", str(f)], capsys
    )
    assert rc == 0, err
    obj = json.loads(f.read_text())
    assert obj["cohort"] == "two_settings"
    groups = {e["group"] for e in obj["episodes"].values()}
    assert groups == {f"{MAIN_LEAVES[0]}/block_{b:05d}" for b in range(5)} | {
        f"{MAIN_LEAVES[1]}/block_{b:05d}" for b in range(3)
    }
    rc, out, _ = run(["check", str(f), "--root", str(synth_root)], capsys)
    assert rc == 0 and "leaves ok: 2 leaves" in out
    rc, out, _ = run(["cohorts"], capsys)
    assert "main: kfold, grouping episode, balance setting, paper: 930 episodes" in out
    assert "Surgical/hamlyn/peg_transfer  [peg_transfer]" in out
    rc, out, _ = run(["cohorts", "--json"], capsys)
    assert [c["name"] for c in json.loads(out)][:5] == [
        "main",
        "cao",
        "hamlyn",
        "jhu_extra",
        "sanoscience",
    ]


def test_evaluate_only_cohort_from_manifest(synth_root: Path, tmp_path: Path, capsys):
    keys = [f"{MAIN_LEAVES[2]}/episode_{i:06d}" for i in range(3)]
    man = tmp_path / "extra.txt"
    man.write_text("\n".join(keys) + "\n")
    f = tmp_path / "extra.json"
    argv = ["make", "--root", str(synth_root), "--cohort", "jhu_extra", "--manifest", str(man)]
    rc, _, err = run([*argv, "--out", str(f)], capsys)
    assert rc == 0, err
    rc, out, _ = run(["show", str(f)], capsys)
    assert "cohort jhu_extra (evaluate_only)" in out
    assert "fitted on cohort main, fold 1, trainval" in out
    rc, out, err = run(["check", str(f), "--root", str(synth_root)], capsys)
    assert rc == 0, err
    rc, _, err = run([*argv, "--folds", "3", "--out", str(tmp_path / "x.json")], capsys)
    assert rc == 1 and "does not apply" in err


def test_help_has_descriptions_examples_and_numeric_defaults(capsys):
    texts = {}
    for sub in ("make", "show", "check", "cohorts"):
        with pytest.raises(SystemExit):
            main([sub, "--help"])
        texts[sub] = capsys.readouterr().out
    assert "Verify a splits file's checksum" in texts["show"]
    assert "Every episode is read again" in " ".join(texts["check"].split())
    assert "List the built-in cohorts" in texts["cohorts"]
    for sub, example in (
        ("make", "openh-split make --root"),
        ("show", "openh-split show splits/main.json"),
        ("check", "openh-split check splits/main.json --root"),
        ("cohorts", "openh-split cohorts --json"),
    ):
        assert "examples:" in texts[sub] and example in texts[sub], sub
    make = " ".join(texts["make"].split())
    assert "seed of the group order (default: 0)" in make
    assert "(default: the cohort's n_folds, 3 for the built-in k-fold cohorts)" in make
    assert "(default: None)" not in make and "--allow-empty-val" in make


def test_make_keeps_what_the_reader_accepts_and_check_notices_changes(tmp_path: Path, capsys):
    import pyarrow.parquet as pq
    from factories import edit_jsonl

    root = tmp_path / "root"
    for rel in MAIN_LEAVES:
        write_leaf(root, rel, [5, 6, 7, 8, 5, 6, 7])
    chole = root / MAIN_LEAVES[0]
    empty = next(chole.rglob("episode_000002.parquet"))  # zero rows: the reader rejects it
    pq.write_table(pq.read_table(empty).slice(0, 0), empty)
    # declared length 99, 6 rows on disk: the splits record the rows
    edit_jsonl(
        chole / "meta" / "episodes.jsonl",
        lambda rows: [{**r, "length": 99} if r["episode_index"] == 1 else r for r in rows],
    )
    f = tmp_path / "s.json"
    rc, out, err = run(["make", "--root", str(root), "--cohort", "main", "--out", str(f)], capsys)
    assert rc == 0, err
    assert "20 episodes" in out
    obj = json.loads(f.read_text())
    assert f"{MAIN_LEAVES[0]}/episode_000002" not in obj["episodes"]
    assert obj["episodes"][f"{MAIN_LEAVES[0]}/episode_000001"]["n_frames"] == 6
    assert obj["inputs"]["excluded"] == {"unreadable: no rows": 1}
    assert obj["inputs"]["leaves"][MAIN_LEAVES[0]]["checked"] == "episodes"
    rc, out, err = run(["check", str(f), "--root", str(root)], capsys)
    assert rc == 0 and "every episode read again" in out, err
    # an episode of the splits becomes unreadable: check reads it and says so
    bad = next((root / MAIN_LEAVES[2]).rglob("episode_000003.parquet"))
    bad.write_bytes(bad.read_bytes()[:100])
    rc, _, err = run(["check", str(f), "--root", str(root)], capsys)
    assert rc == 1 and err.count("\n") == 1
    assert "cautery changed since the splits were made: 7 usable episodes then, 6 now" in err
    assert "gone from disk: [3] (excluded now: 3: unreadable: parquet cannot be opened" in err


def test_check_from_the_surgical_folder_hints_at_its_parent(
    synth_root: Path, tmp_path: Path, capsys
):
    f = tmp_path / "s.json"
    assert main(["make", "--root", str(synth_root), "--cohort", "main", "--out", str(f)]) == 0
    capsys.readouterr()
    rc, _, err = run(["check", str(f), "--root", str(synth_root / "Surgical")], capsys)
    assert rc == 1 and "is missing under" in err
    assert f"looks like the Surgical/ folder itself: pass its parent {synth_root}" in err
    rc, _, err = run(
        [
            "make",
            "--root",
            str(synth_root / "Surgical"),
            "--cohort",
            "main",
            "--out",
            str(tmp_path / "x.json"),
        ],
        capsys,
    )
    assert (
        rc == 1 and f"looks like the Surgical/ folder itself: pass its parent {synth_root}" in err
    )


def test_empty_validation_is_an_error_unless_allowed(tmp_path: Path, capsys):
    root = tmp_path / "root"
    for rel in MAIN_LEAVES:
        write_leaf(root, rel, [4, 5])
    f = tmp_path / "s.json"
    argv = ["make", "--root", str(root), "--cohort", "main", "--out", str(f)]
    rc, _, err = run(argv, capsys)
    assert rc == 1 and err.count("\n") == 1 and not f.exists()
    assert "is empty: fold 1 trains on 4 groups" in err and "--allow-empty-val" in err
    rc, out, err = run([*argv, "--allow-empty-val"], capsys)
    assert rc == 0 and "wrote" in out
    assert err.startswith("openh-split: warning: cohort 'main': the validation set of folds")
    rc, out, err = run(["check", str(f), "--root", str(root)], capsys)
    assert rc == 0 and "regenerates identically" in out, err


def test_the_docs_keep_file_example_runs_as_written(tmp_path: Path, monkeypatch, capsys):
    """docs/splits.md's keep-file block: its synthetic set (faster video), keep file, commands."""
    import re
    import shlex

    from openh_kin.synth import make_cohort

    doc = (Path(__file__).parents[2] / "docs" / "splits.md").read_text()
    block = next(b for b in re.findall(r"```bash\n(.*?)```", doc, re.S) if "keep.txt" in b)
    lines = block.splitlines()
    synth = shlex.split(next(ln for ln in lines if ln.startswith("openh-kin synth")))
    start = next(i for i, ln in enumerate(lines) if ln.startswith("cat > keep.txt"))
    end = lines.index("KEYS", start)
    commands = [shlex.split(ln) for ln in lines[end + 1 :] if ln.startswith("openh-split")]
    assert [c[1] for c in commands] == ["make", "check"]
    monkeypatch.chdir(tmp_path)
    opt = dict(zip(synth[2::2], synth[3::2], strict=True))
    make_cohort(
        opt["--out"],
        opt["--cohort"],
        episodes=int(opt["--episodes"]),
        resolution=(96, 54),
        episode_frames=(24, 32),
        codec="mpeg4",
    )
    Path("keep.txt").write_text("\n".join(lines[start + 1 : end]) + "\n")
    outs = []
    for argv in commands:
        rc, out, err = run(argv[1:], capsys)
        assert rc == 0, (argv, err)
        outs.append(out)
    assert "9 episodes" in outs[0]
    assert "leaves ok: 3 leaves hold the same 12 usable episodes" in outs[1]
    assert "narrowed by manifest keep.txt" in outs[1]
    obj = json.loads(Path("splits/keep.json").read_text())
    assert len(obj["episodes"]) == 9
    for fold in ("1", "2", "3"):  # every fold has validation data
        assert any(int(fold) in e["val"] for e in obj["episodes"].values())
