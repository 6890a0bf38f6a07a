"""The reader example at the top of ``docs/formats.md`` runs as written."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

DOC = Path(__file__).resolve().parents[2] / "docs" / "formats.md"


def test_reader_example_runs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    block = re.search(r"```python\n(.*?)```", DOC.read_text(), re.S)
    assert block is not None
    monkeypatch.chdir(tmp_path)
    scope: dict[str, object] = {}
    exec(compile(block.group(1), str(DOC), "exec"), scope)  # the doc's own code
    reader = scope["reader"]
    assert reader.leaf == "Surgical/jhu/lcsr/arcade/cholecystectomy"  # type: ignore[attr-defined]
    assert scope["state"].shape[1] == 16  # type: ignore[attr-defined]
