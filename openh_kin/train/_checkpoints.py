"""Stage checkpoints (schema :data:`TRAIN_CHECKPOINT`) and the run's JSON-lines log.

Private to :mod:`openh_kin.train`; import these names from :mod:`openh_kin.train.staged`.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import torch

from openh_kin.errors import FormatError
from openh_kin.files import Schema, atomic_path

TRAIN_CHECKPOINT = Schema("openh_kin.checkpoints.train", 1)
"""Schema of ``stage<k>.pt`` (a ``torch.save`` dict with the provenance header)."""

LOG_NAME = "train.log.jsonl"
"""The run's JSON-lines log."""


# ------------------------------------------------------------------------------ checkpoints


def _save(path: Path, payload: Mapping[str, Any], force: bool) -> None:
    with atomic_path(path, force=force) as tmp:
        torch.save(dict(payload), tmp)


def _load_checkpoint(path: Path, device: str = "cpu") -> dict[str, Any]:
    try:
        ck = torch.load(path, map_location=device, weights_only=False)
    except Exception as exc:  # a truncated or foreign file
        raise FormatError(f"{path}: not a readable training checkpoint ({exc})") from exc
    if not isinstance(ck, dict):
        raise FormatError(f"{path}: not a {TRAIN_CHECKPOINT.id} checkpoint")
    TRAIN_CHECKPOINT.check(ck.get("schema"), ck.get("schema_version"), where=str(path))
    return ck


def _stage_path(out: Path, stage: int) -> Path:
    return out / f"stage{stage}.pt"


def _log_to(path: Path) -> Callable[[dict[str, Any]], None]:
    def log(record: dict[str, Any]) -> None:
        with path.open("a", encoding="utf-8") as fh:
            fh.write(json.dumps(record, sort_keys=True) + "\n")

    return log
