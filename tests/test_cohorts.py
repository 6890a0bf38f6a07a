"""Tests of openh_kin.cohorts: the registry, user cohorts, definitions and episode keys."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from openh_kin.cohorts import (
    Cohort,
    episode_key,
    get_cohort,
    known_cohorts,
    parse_episode_key,
    register_cohort,
    resolve_cohort,
    unregister_cohort,
)
from openh_kin.errors import FormatError, SplitError

CAM = "observation.images.endoscope.left"


@pytest.fixture
def clean_registry():
    yield
    for name in set(known_cohorts()) - {"main", "cao", "hamlyn", "jhu_extra", "sanoscience"}:
        unregister_cohort(name)
    for name in ("main",):
        unregister_cohort(name)


# --------------------------------------------------------------------------- registry


def test_builtin_cohorts_match_the_paper():
    assert known_cohorts()[:5] == ("main", "cao", "hamlyn", "jhu_extra", "sanoscience")
    main = get_cohort("main")
    assert [s.path for s in main.leaves] == [
        "Surgical/jhu/lcsr/arcade/cholecystectomy",
        "Surgical/jhu/imerse/srth_porcine_chole",
        "Surgical/jhu/lcsr/arcade/cautery",
    ]
    assert (main.policy, main.n_folds, main.val_every, main.balance) == ("kfold", 3, 5, "setting")
    assert main.grouping == "episode" and main.paper["episodes"] == 930
    assert all(s.camera_key == CAM for s in main.leaves)
    cao = get_cohort("cao")
    assert cao.grouping == "block:20" and cao.block_size == 20
    assert [s.path for s in cao.leaves] == ["Surgical/jhu/imerse/cao_cautery_combined"]
    ham = get_cohort("hamlyn")
    assert ham.balance == "task" and len(ham.leaves) == 7
    assert {s.stratum for s in ham.leaves} == {
        "knot_tying",
        "needle_grasp_and_handover",
        "peg_transfer",
        "suturing_1",
        "suturing_2",
        "tissue_lifting",
        "tissue_retraction",
    }
    assert all(s.path == f"Surgical/hamlyn/{s.stratum}" for s in ham.leaves)
    assert all(s.camera_key == "observation.images.color" for s in ham.leaves)
    extra = get_cohort("jhu_extra")
    assert extra.policy == "evaluate_only" and extra.leaves == ()
    assert extra.fit_on is not None and extra.fit_on.to_dict() == {
        "cohort": "main",
        "fold": 1,
        "split": "trainval",
    }
    san = get_cohort("sanoscience")
    assert san.policy == "fixed" and dict(san.partition or ()) == {"train": 18, "val": 4, "test": 4}
    assert san.leaves[0].is_pattern


def test_unknown_cohort_lists_known_ones():
    with pytest.raises(
        SplitError, match=r"unknown cohort 'mian'; known cohorts: main, cao, hamlyn"
    ):
        get_cohort("mian")


def test_register_user_cohort_from_file(tmp_path: Path, clean_registry):
    (tmp_path / "keep.txt").write_text("X/a/episode_000001\n")
    f = tmp_path / "mine.json"
    f.write_text(
        json.dumps(
            {
                "name": "mine",
                "grouping": "block:3",
                "balance": "task",
                "leaves": [{"path": "X/a", "stratum": "a"}, "X/b"],
                "episode_manifest": "keep.txt",
            }
        )
    )
    c = register_cohort(f)
    assert get_cohort("mine") is c and "mine" in known_cohorts()
    assert c.leaves[1].stratum == "b"  # default stratum: the leaf's folder name
    assert c.episode_manifest == str(tmp_path.resolve() / "keep.txt")
    with pytest.raises(SplitError, match="already registered"):
        register_cohort(f)
    register_cohort(f, replace=True)
    assert resolve_cohort(str(f)).name == "mine"
    with pytest.raises(SplitError, match="already registered"):
        register_cohort({"name": "main", "leaves": ["X/a"]})
    register_cohort({"name": "main", "leaves": ["X/a"]}, replace=True)
    assert get_cohort("main").leaves[0].path == "X/a"
    unregister_cohort("main")
    assert get_cohort("main").leaves[0].path.startswith("Surgical/")


@pytest.mark.parametrize(
    ("patch", "match"),
    [
        ({"grouping": "blocks"}, "grouping 'blocks' is not"),
        ({"grouping": "block:0"}, "grouping 'block:0'"),
        ({"policy": "loo"}, "policy 'loo' is not one of"),
        ({"balance": "site"}, "balance 'site'"),
        ({"leaves": ["/abs/leaf"]}, "must be a relative POSIX path"),
        ({"leaves": ["a/../b"]}, "must be a relative POSIX path"),
        ({"leaves": ["a", "a"]}, "listed twice"),
        ({"policy": "fixed"}, "needs partition"),
        ({"policy": "evaluate_only"}, "needs fit_on"),
        ({"n_folds": 1}, "n_folds is 1"),
        ({"leaves": []}, "lists no leaves"),
    ],
)
def test_invalid_definitions_quote_the_value(patch, match):
    obj = {"name": "bad", "leaves": ["X/a"], **patch}
    with pytest.raises(FormatError, match=match):
        Cohort.from_dict(obj)


def test_definition_round_trips_and_hash_ignores_manifest():
    for name in ("main", "cao", "hamlyn", "jhu_extra", "sanoscience"):
        c = get_cohort(name)
        again = Cohort.from_dict(c.to_dict())
        assert again.to_dict() == c.to_dict()
        assert again.definition_hash() == c.definition_hash()
    main = get_cohort("main")
    assert main.with_manifest("m.json").definition_hash() == main.definition_hash()
    assert get_cohort("cao").definition_hash() != main.definition_hash()


def test_episode_keys():
    assert episode_key("Surgical/a/b", 12) == "Surgical/a/b/episode_000012"
    assert parse_episode_key("Surgical/a/b/episode_000012") == ("Surgical/a/b", 12)
    with pytest.raises(FormatError, match="is not an episode key"):
        parse_episode_key("Surgical/a/b/ep12")


# --------------------------------------------------------------------------- the file format


def _registry(schema: str, version: int) -> dict:
    return {
        "schema": schema,
        "schema_version": version,
        "cohorts": [{"name": "reg", "leaves": ["X/a"]}],
    }


def test_registry_files_old_and_new_versions(tmp_path: Path):
    f = tmp_path / "reg.json"
    for schema, version in (("openh-kin.cohorts", 1), ("openh_kin.cohorts", 2)):
        f.write_text(json.dumps(_registry(schema, version)))
        assert resolve_cohort(str(f)).leaves[0].path == "X/a"
    f.write_text(json.dumps(_registry("openh_kin.cohorts", 3)))
    with pytest.raises(
        FormatError, match=r"schema_version 3 is not supported: .*upgrade openh-kin"
    ):
        resolve_cohort(str(f))
    f.write_text(json.dumps(_registry("openh_kin.splits", 2)))
    with pytest.raises(
        FormatError, match="schema is 'openh_kin.splits', expected 'openh_kin.cohorts'"
    ):
        resolve_cohort(str(f))
    # a single cohort object may carry the header too
    f.write_text(
        json.dumps(
            {"schema": "openh_kin.cohorts", "schema_version": 2, "name": "one", "leaves": ["X/a"]}
        )
    )
    assert resolve_cohort(str(f)).name == "one"


@pytest.mark.parametrize(
    ("patch", "match"),
    [
        ({"val_evry": 3}, r"cohort 'bad': val_evry: value 3: Extra inputs are not permitted"),
        ({"n_folds": 2.5}, r"n_folds: value 2\.5: n_folds is 2\.5, expected an integer >= 2"),
        ({"n_folds": True}, "n_folds is True"),
        ({"leaves": [{"path": "X/a", "stratum": ""}]}, "stratum must not be empty"),
        (
            {"leaves": [{"path": "X/a", "camera": "c"}]},
            r"leaves\.0\.camera: value 'c': Extra inputs",
        ),
        ({"leaves": [7]}, "leaf entry 7 needs a string 'path'"),
        ({"name": "a b"}, "name 'a b' may only use letters"),
        (
            {
                "policy": "evaluate_only",
                "fit_on": {"cohort": "main", "fold": 0, "split": "trainval"},
            },
            r"fit_on\.fold: value 0",
        ),
        (
            {"policy": "fixed", "partition": {"train": 1, "val": 0}},
            r"partition\.test: .*Field required",
        ),
        ({"paper": []}, r"paper: value \[\]: Input should be a valid dictionary"),
    ],
)
def test_invalid_definitions_name_field_value_and_rule(patch, match):
    with pytest.raises(FormatError, match=match) as err:
        Cohort.from_dict({"name": "bad", "leaves": ["X/a"], **patch}, source="mine.json")
    assert str(err.value).startswith("mine.json: cohort ")


def test_cohort_file_errors_are_one_line(tmp_path: Path):
    from openh_kin.errors import DatasetNotFoundError

    with pytest.raises(DatasetNotFoundError, match="cohort file .* does not exist"):
        resolve_cohort(str(tmp_path / "none.json"))
    (tmp_path / "bin.json").write_bytes(b'{"name": "\xff"}')
    with pytest.raises(FormatError, match="is not UTF-8 text"):
        resolve_cohort(str(tmp_path / "bin.json"))
    (tmp_path / "two.json").write_text(
        json.dumps({"cohorts": {"a": {"leaves": ["X/a"]}, "b": {"leaves": ["X/b"]}}})
    )
    with pytest.raises(FormatError, match="holds 2 cohorts, expected exactly one"):
        resolve_cohort(str(tmp_path / "two.json"))
    (tmp_path / "list.json").write_text("[]")
    with pytest.raises(FormatError, match="expected a cohort object, found list"):
        resolve_cohort(str(tmp_path / "list.json"))


def test_groups_and_description():
    main, cao = get_cohort("main"), get_cohort("cao")
    key = "L/episode_000045"
    assert main.group_of("L", key, 45) == key
    assert cao.group_of("L", key, 45) == "L/block_00002"
    leafy = Cohort.from_dict({"name": "l", "grouping": "leaf", "leaves": ["X/a"]})
    assert leafy.group_of("X/a", "X/a/episode_000001", 1) == "X/a"
    lines = main.describe()
    assert lines[0] == "main: kfold, grouping episode, balance setting, paper: 930 episodes"
    assert lines[1] == "    Surgical/jhu/lcsr/arcade/cholecystectomy  [cholecystectomy_training]"
    assert get_cohort("jhu_extra").describe()[-1].endswith("give the episodes with --manifest)")


def test_builtin_registry_uses_the_current_header():
    from importlib import resources

    obj = json.loads(resources.files("openh_kin").joinpath("data/cohorts.json").read_text())
    assert (obj["schema"], obj["schema_version"]) == ("openh_kin.cohorts", 2)
