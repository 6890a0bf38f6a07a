"""Download planning and fetching (``openh_kin.hub``), without network.

* The plan (files, bytes, patterns) comes from ``tests/data/hub/open_h_tree.json``: a tree
  listing *constructed* from the documented Open-H layout (see ``make_open_h_tree.py``), not
  recorded from the Hub.
* Full downloads run against :class:`hub_server.FakeHub`, a stand-in Hub on 127.0.0.1 that
  speaks the endpoints huggingface_hub itself calls (revision info, paginated tree listing,
  HEAD/GET resolve with ETag, X-Repo-Commit and the LFS CDN redirect), pointed at with
  ``HF_ENDPOINT``. The real huggingface_hub client does every request.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from factories import write_zero_leaf
from hub_server import FakeHub

from openh_kin import hub
from openh_kin.cli.main import main as cli_main
from openh_kin.errors import (
    ArgumentError,
    DatasetNotFoundError,
    FormatError,
    MissingDependencyError,
    OutputError,
)
from openh_kin.io.lerobot import LeafReader

FIXTURE = Path(__file__).parent / "data" / "hub" / "open_h_tree.json"
MAIN = (
    "Surgical/jhu/imerse/srth_porcine_chole",
    "Surgical/jhu/lcsr/arcade/cautery",
    "Surgical/jhu/lcsr/arcade/cholecystectomy",
)
CAO = "Surgical/jhu/imerse/cao_cautery_combined"
CAUTERY = "Surgical/jhu/lcsr/arcade/cautery"


@pytest.fixture(scope="module")
def listing() -> dict[str, Any]:
    return json.loads(FIXTURE.read_text())


def _leaf_bytes(tree: list[dict[str, Any]], leaf: str, sub: str = "") -> int:
    return sum(
        e["size"] for e in tree if e["type"] == "file" and e["path"].startswith(f"{leaf}/{sub}")
    )


# ----------------------------------------------------------------------------- planning


def test_fixture_is_the_generators_output(listing):
    sys.path.insert(0, str(FIXTURE.parent))
    try:
        import make_open_h_tree
    finally:
        sys.path.pop(0)
    assert make_open_h_tree.build() == listing
    assert "not recorded" in listing["note"]


def test_plan_of_a_cohort_covers_its_leaves_only(listing):
    tree = listing["tree"]
    plan = hub.plan_download(tree, MAIN, commit=listing["commit"], cohort="main")
    assert plan.leaves == MAIN
    assert plan.patterns == tuple(f"{leaf}/*" for leaf in MAIN)
    want = sorted(e["path"] for e in tree if e["path"].startswith(tuple(f"{x}/" for x in MAIN)))
    assert [f.path for f in plan.files] == want
    assert plan.total_bytes == sum(_leaf_bytes(tree, leaf) for leaf in MAIN)
    assert plan.bytes_by_leaf() == {leaf: _leaf_bytes(tree, leaf) for leaf in MAIN}
    assert not any(f.path.startswith(CAO) for f in plan.files)
    lfs = [f for f in plan.files if f.path.endswith((".mp4", ".parquet"))]
    assert lfs and all(f.sha256 and f.hash.startswith("sha256:") for f in lfs)
    info = next(f for f in plan.files if f.path.endswith("meta/info.json"))
    assert info.sha256 is None and info.hash == f"gitsha1:{info.oid}"
    d = plan.to_dict()
    assert d["total_bytes"] == plan.total_bytes and d["n_files"] == len(plan.files)


def test_plan_meta_only(listing):
    tree = listing["tree"]
    plan = hub.plan_download(tree, [CAO], commit=listing["commit"], meta_only=True)
    assert all("/meta/" in f.path for f in plan.files)
    assert {Path(f.path).name for f in plan.files} == {
        "info.json", "episodes.jsonl", "tasks.jsonl", "episodes_stats.jsonl", "modality.json"
    }  # fmt: skip
    assert plan.total_bytes == _leaf_bytes(tree, CAO, "meta/")
    assert plan.total_bytes < 0.01 * _leaf_bytes(tree, CAO)


def test_plan_episodes_from_the_leaf_templates(listing):
    tree = listing["tree"]
    plan = hub.plan_download(
        tree, [CAUTERY], commit=listing["commit"], episodes="1-3", infos=listing["info"]
    )
    names = [f.path[len(CAUTERY) + 1 :] for f in plan.files]
    data = [n for n in names if n.startswith("data/")]
    assert data == [f"data/chunk-000/episode_{e:06d}.parquet" for e in (1, 2, 3)]
    videos = [n for n in names if n.startswith("videos/")]
    # the fixture's cautery leaf has videos for episodes 0 and 1 only (as the release)
    assert len(videos) == 4 and all(n.endswith("episode_000001.mp4") for n in videos)
    assert len(plan.absent) == 8 and all(
        a.endswith(("episode_000002.mp4", "episode_000003.mp4")) for a in plan.absent
    )
    assert sum(n.startswith("meta/") for n in names) == 5
    assert f"{CAUTERY}/data/chunk-000/episode_000002.parquet" in plan.patterns


def test_plan_episode_beyond_the_leaf_is_an_argument_error(listing):
    with pytest.raises(
        ArgumentError, match=r"episode 9 has no data file .*4 episodes, indices 0\.\.3"
    ):
        hub.plan_download(
            listing["tree"],
            [CAUTERY],
            commit=listing["commit"],
            episodes=[9],
            infos=listing["info"],
        )


def test_plan_episodes_refuses_v3_leaves_and_needs_infos(listing):
    infos = {CAUTERY: {**listing["info"][CAUTERY], "codebase_version": "v3.0"}}
    with pytest.raises(ArgumentError, match="v3.0"):
        hub.plan_download(listing["tree"], [CAUTERY], commit="c" * 40, episodes=[0], infos=infos)
    with pytest.raises(ArgumentError, match="info.json"):
        hub.plan_download(listing["tree"], [CAUTERY], commit="c" * 40, episodes=[0])
    with pytest.raises(ArgumentError, match="exclude"):
        hub.plan_download(listing["tree"], [CAUTERY], commit="c" * 40, episodes=[0], meta_only=True)


def test_wildcard_leaves_and_unknown_leaves(listing):
    tree = listing["tree"]
    plan = hub.plan_download(tree, ["Surgical/hamlyn/*"], commit=listing["commit"], meta_only=True)
    assert len(plan.leaves) == 7 and all(x.startswith("Surgical/hamlyn/") for x in plan.leaves)
    with pytest.raises(DatasetNotFoundError, match="not in the repository tree"):
        hub.plan_download(tree, ["Surgical/jhu/nowhere"], commit=listing["commit"])
    with pytest.raises(DatasetNotFoundError, match="matches"):
        hub.plan_download(tree, ["Surgical/nobody/*"], commit=listing["commit"])


@pytest.mark.parametrize(
    ("text", "want"),
    [("3", (3,)), ("0-2,5", (0, 1, 2, 5)), (" 4 - 6 , 1 ", (1, 4, 5, 6)), ("2,2,1", (1, 2))],
)
def test_parse_episodes(text, want):
    assert hub.parse_episodes(text) == want


@pytest.mark.parametrize("text", ["", "a", "3-1", "1-", "-2", ","])
def test_parse_episodes_rejects(text):
    with pytest.raises(ArgumentError, match="--episodes"):
        hub.parse_episodes(text)


def test_git_blob_sha1_matches_git(tmp_path):
    # `printf 'hello\n' | git hash-object --stdin` -> ce013625030ba8dba906f756967f9e9ca394464a
    p = tmp_path / "f"
    p.write_bytes(b"hello\n")
    assert hub.git_blob_sha1(p) == "ce013625030ba8dba906f756967f9e9ca394464a"


# ----------------------------------------------------------------------------- the stand-in hub


@pytest.fixture(scope="module")
def repo(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A repository folder with the main and CAO leaves (tiny real LeafWriter leaves)."""
    folder = tmp_path_factory.mktemp("repo")
    for i, leaf in enumerate((*MAIN, CAO)):
        write_zero_leaf(folder, leaf, [5 + i, 6, 4 + i])
    return folder


def _online(monkeypatch: pytest.MonkeyPatch) -> None:
    """huggingface_hub reads HF_HUB_OFFLINE once, at import; other test modules set it to 1."""
    from huggingface_hub import constants

    monkeypatch.setattr(constants, "HF_HUB_OFFLINE", False)
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)


@pytest.fixture
def fake(repo: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[FakeHub]:
    pytest.importorskip("huggingface_hub")
    _online(monkeypatch)
    server = FakeHub(repo, hub.REPO_ID, page_size=5)
    monkeypatch.setenv("HF_ENDPOINT", server.url)
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    monkeypatch.delenv("HF_TOKEN", raising=False)
    try:
        yield server
    finally:
        server.close()


def _repo_files(repo: Path, leaf: str) -> dict[str, bytes]:
    base = repo / leaf
    return {p.relative_to(repo).as_posix(): p.read_bytes() for p in base.rglob("*") if p.is_file()}


def test_full_download_lands_files_where_the_reader_reads_them(fake, repo, tmp_path):
    root = tmp_path / "open-h"
    res = hub.download(root, "cao", jobs=3, progress=False)
    want = _repo_files(repo, CAO)
    assert sorted(res.fetched) == sorted(want)
    for rel, data in want.items():
        assert (root / rel).read_bytes() == data
    assert res.bytes_fetched == sum(len(b) for b in want.values())
    # the tree was read page by page (5 entries a page) through the Hub's Link header
    tree_calls = [p for m, p, _ in fake.requests if "/tree/" in p]
    assert len(tree_calls) > 2 and any("cursor=" in p for p in tree_calls)
    man = hub.DOWNLOAD_MANIFEST.read_json(res.manifest)
    assert man["commit"] == fake.commit and man["revision"] == "main"
    assert man["repo_id"] == hub.REPO_ID and man["leaves"] == [CAO]
    assert set(man["files"]) == set(want)
    mp4 = next(k for k in want if k.endswith(".mp4"))
    assert man["files"][mp4]["hash"] == hub.local_hash(root / mp4, hub.RemoteFile(mp4, 0, "", "x"))
    reader = LeafReader(root / CAO, root=root)
    assert reader.leaf == CAO and len(reader) == 3
    assert reader.read_episode(1).n_frames == 6
    # a second run fetches nothing
    again = hub.download(root, "cao", jobs=3, progress=False)
    assert again.fetched == () and sorted(again.skipped) == sorted(want)


def test_resume_after_a_server_failure_fetches_only_the_rest(fake, repo, tmp_path):
    root = tmp_path / "r"
    fake.fail_after_bodies = 4
    with pytest.raises(OutputError, match=r"files failed.*run the same command again"):
        hub.download(root, "cao", jobs=1, progress=False)
    man = hub.read_manifest(hub.manifest_path(root, "cao"))
    assert man is not None and len(man["files"]) == 4
    first = set(fake.body_gets())
    assert set(man["files"]) <= first
    fake.fail_after_bodies = None
    fake.requests.clear()
    res = hub.download(root, "cao", jobs=2, progress=False)
    want = _repo_files(repo, CAO)
    assert set(res.fetched) == set(want) - set(man["files"])
    assert set(fake.body_gets()) == set(res.fetched)
    assert all((root / k).read_bytes() == v for k, v in want.items())


def test_resume_after_ctrl_c_and_damaged_files_are_fetched_again(fake, repo, tmp_path):
    root = tmp_path / "r"
    seen: list[str] = []

    def stop_after_two(path: str, size: int) -> None:
        seen.append(path)
        if len(seen) == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        hub.download(root, "cao", jobs=1, progress=False, on_file=stop_after_two)
    man = hub.read_manifest(hub.manifest_path(root, "cao"))
    assert man is not None and set(man["files"]) == set(seen)
    hub.download(root, "cao", jobs=2, progress=False)
    want = _repo_files(repo, CAO)
    # damage two complete files: same size with one byte changed, and cut short
    flipped, cut = sorted(k for k in want if k.endswith(".parquet"))[:2]
    data = bytearray((root / flipped).read_bytes())
    data[len(data) // 2] ^= 0xFF
    (root / flipped).write_bytes(bytes(data))
    (root / cut).write_bytes(want[cut][:10])
    fake.requests.clear()
    res = hub.download(root, "cao", jobs=2, progress=False)
    assert sorted(res.fetched) == sorted([flipped, cut])
    assert (root / flipped).read_bytes() == want[flipped] and (root / cut).read_bytes() == want[cut]


def test_meta_only_and_episodes_fetch_just_those_files(fake, repo, tmp_path):
    root = tmp_path / "m"
    res = hub.download(root, "main", meta_only=True, jobs=2, progress=False)
    assert res.fetched and all("/meta/" in p for p in res.fetched)
    assert set(fake.body_gets()) == set(res.fetched)
    assert len({p.split("/meta/")[0] for p in res.fetched}) == 3
    assert not (root / CAUTERY / "data").exists()
    fake.requests.clear()
    res = hub.download(root, "main", leaves=[CAUTERY], episodes="0,2", jobs=2, progress=False)
    assert sorted(res.fetched) == sorted(
        f"{CAUTERY}/{sub}/episode_{e:06d}.{ext}"
        for e in (0, 2)
        for sub, ext in (("data/chunk-000", "parquet"),
                         ("videos/chunk-000/observation.images.endoscope.left", "mp4"))
    )  # fmt: skip
    assert set(fake.body_gets()) == set(res.fetched)  # meta/ was complete already
    reader = LeafReader(root / CAUTERY)
    assert reader.read_episode(2).n_frames == 5 and 1 in reader.rejected  # 1 was not fetched
    man = hub.read_manifest(hub.manifest_path(root, "main"))
    assert man is not None and man["parameters"]["episodes"] == [0, 2]


def test_dry_run_reports_bytes_and_free_space_and_writes_nothing(fake, repo, tmp_path, capsys):
    root = tmp_path / "d"
    res = hub.download(root, "cao", dry_run=True, progress=False)
    want = _repo_files(repo, CAO)
    assert res.dry_run and res.manifest is None
    assert res.plan.total_bytes == res.bytes_to_fetch == sum(len(b) for b in want.values())
    assert res.free_bytes > 0 and not root.exists()
    assert fake.body_gets() == []
    rc = cli_main(["download", "--cohort", "cao", "--root", str(root), "--dry-run"])
    out = capsys.readouterr().out
    assert rc == 0 and f"{len(want):,} files" in out and "free on" in out
    rc = cli_main(["download", "--cohort", "cao", "--root", str(root), "--dry-run", "--json"])
    obj = json.loads(capsys.readouterr().out)
    assert rc == 0 and obj["total_bytes"] == res.plan.total_bytes and obj["dry_run"] is True
    assert not root.exists()


def test_cli_download_then_offline_verification(fake, repo, tmp_path, capsys, monkeypatch):
    root = tmp_path / "c"
    rc = cli_main(["download", "--cohort", "cao", "--root", str(root), "--jobs", "2"])
    out = capsys.readouterr().out
    assert rc == 0 and "files fetched" in out
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    fake.requests.clear()
    res = hub.download(root, "cao", progress=False)
    assert fake.requests == [] and len(res.skipped) == len(_repo_files(repo, CAO))
    victim = next(p for p in res.skipped if p.endswith(".mp4"))
    (root / victim).unlink()
    with pytest.raises(DatasetNotFoundError, match="HF_HUB_OFFLINE is set and 1 files"):
        hub.download(root, "cao", progress=False)
    with pytest.raises(DatasetNotFoundError, match="HF_HUB_OFFLINE is set"):
        hub.download(tmp_path / "empty", "cao", progress=False)
    rc = cli_main(["download", "--cohort", "cao", "--root", str(root)])
    assert rc == 1 and "HF_HUB_OFFLINE" in capsys.readouterr().err
    assert fake.requests == []


def test_token_from_hf_token_reaches_every_request(repo, tmp_path, monkeypatch):
    pytest.importorskip("huggingface_hub")
    _online(monkeypatch)
    server = FakeHub(repo, hub.REPO_ID, token="hf_test_token")
    monkeypatch.setenv("HF_ENDPOINT", server.url)
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    try:
        monkeypatch.delenv("HF_TOKEN", raising=False)
        with pytest.raises(DatasetNotFoundError, match="HF_TOKEN"):
            hub.download(tmp_path / "a", "cao", progress=False)
        monkeypatch.setenv("HF_TOKEN", "hf_test_token")
        server.requests.clear()
        hub.download(tmp_path / "b", "cao", progress=False, meta_only=True)
        hub_calls = [r for r in server.requests if not r[1].startswith("/cdn/")]
        assert hub_calls and all(auth == "Bearer hf_test_token" for _, _, auth in hub_calls)
    finally:
        server.close()


def test_revision_is_pinned_by_the_manifest(fake, tmp_path):
    root = tmp_path / "p"
    hub.download(root, "cao", meta_only=True, progress=False, revision=fake.commit)
    man = hub.read_manifest(hub.manifest_path(root, "cao"))
    assert man is not None and man["revision"] == fake.commit == man["commit"]
    other = "f" * 40
    with pytest.raises(ArgumentError, match="pins commit"):
        hub.download(root, "cao", meta_only=True, progress=False, revision=other)
    with pytest.raises(DatasetNotFoundError, match="revision"):
        hub.download(tmp_path / "q", "cao", meta_only=True, progress=False, revision="v9")


def test_not_enough_disk_space_stops_before_fetching(fake, tmp_path, monkeypatch):
    monkeypatch.setattr(hub.fetch, "_free_bytes", lambda root: 100)
    with pytest.raises(OutputError, match="bytes free"):
        hub.download(tmp_path / "s", "cao", progress=False)
    assert fake.body_gets() == []


def test_ensure_cohort_names_the_command_or_downloads(fake, tmp_path):
    root = tmp_path / "e"
    with pytest.raises(DatasetNotFoundError) as exc:
        hub.ensure_cohort(root, "cao")
    msg = str(exc.value)
    assert f"openh-kin download --cohort cao --root {root}" in msg and CAO in msg
    assert fake.requests == []
    got = hub.ensure_cohort(root, "cao", meta_only=True, download=True, progress=False)
    assert got == [root / CAO]
    # meta/ alone does not satisfy a caller that needs the data
    with pytest.raises(DatasetNotFoundError, match="data/"):
        hub.ensure_cohort(root, "cao")
    got = hub.ensure_cohort(root, "cao", download=True, progress=False)
    assert got == [root / CAO] and any((root / CAO / "data").rglob("*.parquet"))
    assert hub.ensure_cohort(root, "cao") == [root / CAO]


def test_ensure_cohort_downloads_only_missing_leaves(fake, repo, tmp_path):
    root = tmp_path / "e2"
    hub.download(root, "main", leaves=[CAUTERY], progress=False)
    with pytest.raises(DatasetNotFoundError) as exc:
        hub.ensure_cohort(root, "main")
    assert "2 of 3 leaves" in str(exc.value) and "--leaves" in str(exc.value)
    fake.requests.clear()
    got = hub.ensure_cohort(root, "main", download=True, progress=False)
    assert got == sorted(root / x for x in MAIN)
    assert not any(p.startswith(CAUTERY) for p in fake.body_gets())


def test_arguments_are_checked(tmp_path):
    with pytest.raises(ArgumentError, match="jobs"):
        hub.download(tmp_path, "cao", jobs=0)
    with pytest.raises(ArgumentError, match="not in cohort"):
        hub.download(tmp_path, "cao", leaves=[CAUTERY])
    with pytest.raises(ArgumentError, match="lists no leaves"):
        hub.download(tmp_path, "jhu_extra")
    with pytest.raises(ArgumentError, match="--cohort"):
        hub.download(tmp_path, None)


def test_a_damaged_manifest_is_a_format_error(tmp_path):
    p = hub.manifest_path(tmp_path, "cao")
    p.parent.mkdir(parents=True)
    p.write_text(json.dumps({"schema": "openh_kin.splits", "schema_version": 1}))
    with pytest.raises(FormatError, match="schema"):
        hub.download(tmp_path, "cao")


def test_missing_huggingface_hub_names_the_extra(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "huggingface_hub", None)
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    with pytest.raises(MissingDependencyError, match=r"openh-kin\[hub\]"):
        hub.download(tmp_path, "cao")


def test_cli_help_and_bad_arguments(capsys):
    with pytest.raises(SystemExit) as exc:
        cli_main(["download", "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "--meta-only" in out and "--episodes" in out and "HF_HUB_OFFLINE" in out
    with pytest.raises(SystemExit) as exc:
        cli_main(["download", "--root", "x", "--meta-only", "--episodes", "1"])
    assert exc.value.code == 2
    assert cli_main(["download", "--root", "x"]) == 1
    assert "--cohort" in capsys.readouterr().err
