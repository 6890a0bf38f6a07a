"""Fetch a cohort's Open-H leaves from the Hugging Face Hub onto disk (``openh-kin download``).

Open-H is one Hugging Face dataset repository (:data:`REPO_ID`, leaves under ``Surgical/...``,
terabytes in all); a cohort needs only its leaves. :func:`plan_download` turns the repository
tree (listed with ``huggingface_hub.HfApi.list_repo_tree``) into the list of files a cohort, a
leaf, its ``meta/`` folder only (``meta_only``) or a few episodes (``episodes``, paths built from
the leaf's ``info.json`` templates) need; :func:`download` fetches them with
``huggingface_hub.hf_hub_download(local_dir=root)`` in parallel, so they land at the paths the
reader expects (``root/Surgical/...``) and every Hugging Face setting applies: ``HF_TOKEN``,
``HF_ENDPOINT``, ``HF_HUB_OFFLINE`` and the hub's local-folder metadata
(``root/.cache/huggingface/``). :func:`ensure_cohort` is what ``download=True`` calls.

Conventions (stated once here, tested in ``tests/test_hub.py``):

* Every run pins one commit: ``revision`` (a branch, tag or commit) is resolved to the commit
  hash first and every file is fetched at that commit. The download manifest
  (``root/downloads/<cohort>.download.json``, schema :data:`DOWNLOAD_MANIFEST`) records the
  repository, the revision asked for, the commit, and each file's size and hash; a later run
  without ``revision`` stays on the recorded commit, and a run asking for another commit
  needs ``force=True``.
* A file is *complete* when its size and hash equal the tree's: ``sha256:<hex>`` for LFS files
  (the tree's ``lfs.oid``), ``gitsha1:<hex>`` (the git blob id) for the others. Complete files
  are never fetched again; a file whose size and modification time equal its manifest record
  is trusted without hashing it again. Files of the wrong size or hash are fetched again.
* An interrupted run (failure, Ctrl-C, killed process) is resumed by running the same command:
  the manifest is written after every run, also a failed one, listing the files completed.

Modules: :mod:`~openh_kin.hub.plan` (tree and plan), :mod:`~openh_kin.hub.integrity` (hashes,
manifest), :mod:`~openh_kin.hub.client` (huggingface_hub calls), :mod:`~openh_kin.hub.fetch`
(``download``), :mod:`~openh_kin.hub.ensure` (``ensure_cohort``); every public name is here.
"""

from __future__ import annotations

from openh_kin.hub.client import list_remote_files, resolve_commit
from openh_kin.hub.ensure import download_command, ensure_cohort, plan_to_text
from openh_kin.hub.fetch import DownloadResult, download
from openh_kin.hub.integrity import (
    file_complete,
    git_blob_sha1,
    local_hash,
    manifest_path,
    read_manifest,
)
from openh_kin.hub.plan import (
    DOWNLOAD_MANIFEST,
    REPO_ID,
    REPO_TYPE,
    DownloadPlan,
    RemoteFile,
    episode_files,
    expand_leaves,
    parse_episodes,
    plan_download,
    remote_files_from_tree,
)

__all__ = [
    "DOWNLOAD_MANIFEST",
    "REPO_ID",
    "REPO_TYPE",
    "DownloadPlan",
    "DownloadResult",
    "RemoteFile",
    "download",
    "download_command",
    "ensure_cohort",
    "episode_files",
    "expand_leaves",
    "file_complete",
    "git_blob_sha1",
    "list_remote_files",
    "local_hash",
    "manifest_path",
    "parse_episodes",
    "plan_download",
    "plan_to_text",
    "read_manifest",
    "remote_files_from_tree",
    "resolve_commit",
]
