"""``OpenHKinematics(..., download=True)`` through ``openh_kin.hub`` against a stand-in Hub."""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch
from hub_server import FakeHub

from openh_kin import hub
from openh_kin.dataset import OpenHKinematics
from openh_kin.errors import ArgumentError, DatasetNotFoundError

LEAVES = (
    "Surgical/jhu/imerse/srth_porcine_chole",
    "Surgical/jhu/lcsr/arcade/cautery",
    "Surgical/jhu/lcsr/arcade/cholecystectomy",
)


@pytest.fixture
def fake(synth_main: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[FakeHub]:
    """The synthetic main cohort's leaves served as the Open-H repository."""
    pytest.importorskip("huggingface_hub")
    from huggingface_hub import constants

    monkeypatch.setattr(constants, "HF_HUB_OFFLINE", False)  # read once, at import
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    monkeypatch.delenv("HF_TOKEN", raising=False)
    repo = tmp_path / "repo"
    for leaf in LEAVES:
        shutil.copytree(synth_main / leaf, repo / leaf)
    server = FakeHub(repo, hub.REPO_ID, page_size=50)
    monkeypatch.setenv("HF_ENDPOINT", server.url)
    try:
        yield server
    finally:
        server.close()


def _open(root: Path | None, splits: Path, **kw: object) -> OpenHKinematics:
    return OpenHKinematics(
        root, "main", 1, "test", splits=splits, stats_cache=False, progress=False, **kw
    )  # type: ignore[arg-type]


def test_missing_cohort_names_the_command_and_the_variable(
    synth_main: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
):
    splits = synth_main / "splits" / "main.json"
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(DatasetNotFoundError) as exc:
        _open(empty, splits)
    msg = str(exc.value)
    assert f"openh-kin download --cohort main --root {empty}" in msg
    assert "root= argument" in msg and "OPENH_ROOT" in msg and "download=True" in msg
    monkeypatch.setenv("OPENH_ROOT", str(empty))
    with pytest.raises(DatasetNotFoundError, match=r"comes from \$OPENH_ROOT"):
        _open(None, splits)
    with pytest.raises(DatasetNotFoundError, match="openh-kin download --cohort main --root"):
        _open(tmp_path / "absent", splits)
    assert not (tmp_path / "absent").exists()  # nothing is created without download=True
    partial = tmp_path / "partial"
    shutil.copytree(synth_main / LEAVES[1], partial / LEAVES[1])
    with pytest.raises(DatasetNotFoundError, match="2 of 3 leaves.*--leaves"):
        _open(partial, splits)
    with pytest.raises(ArgumentError, match="download_options="):
        _open(synth_main, splits, download_options=["jobs", 2])


def test_download_true_fetches_the_cohort_then_reads_it(
    fake: FakeHub, synth_main: Path, tmp_path: Path
):
    splits = synth_main / "splits" / "main.json"
    root = tmp_path / "fresh" / "open-h"  # created by the download
    ds = _open(root, splits, download=True, download_options={"jobs": 1})
    assert fake.body_gets()  # the files came through the hub client
    for leaf in LEAVES:
        assert (root / leaf / "meta" / "info.json").is_file()
    ref = _open(synth_main, splits, stats=ds.stats)
    assert ds.keys == ref.keys and len(ds) == len(ref) > 0
    for i in range(len(ds)):
        a, b = ds[i], ref[i]
        for k, v in a.items():
            if isinstance(v, torch.Tensor):
                assert torch.equal(torch.nan_to_num(v), torch.nan_to_num(b[k])), k
    fake.requests.clear()
    again = _open(root, splits, download=True)  # everything on disk: nothing is fetched
    assert len(again) == len(ds) and fake.body_gets() == []
