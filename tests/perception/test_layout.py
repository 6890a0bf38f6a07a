"""Descriptor layouts: lengths, names, and the tables in docs/perception.md."""

from __future__ import annotations

import re
from pathlib import Path

from openh_kin.perception import (
    DEPTH_DESC_LAYOUT,
    DEPTH_DESC_NAMES,
    LANDMARK_NAMES,
    MASK_DESC_LAYOUT,
    MASK_DESC_NAMES,
)

DOC = Path(__file__).resolve().parents[2] / "docs" / "perception.md"


def _doc_table(title: str) -> list[tuple[int, str, str, str]]:
    text = DOC.read_text(encoding="utf-8")
    start = text.index(f"<!-- {title} layout")
    rows = []
    for line in text[start:].splitlines()[3:]:
        if not line.startswith("|"):
            break
        cells = [c.strip() for c in line.strip("|").split("|")]
        assert len(cells) == 4, line
        rows.append((int(cells[0]), cells[1].strip("`"), cells[2], cells[3]))
    return rows


def test_lengths_and_unique_names() -> None:
    assert len(MASK_DESC_NAMES) == 46 == len(set(MASK_DESC_NAMES))
    assert len(DEPTH_DESC_NAMES) == 41 == len(set(DEPTH_DESC_NAMES))
    assert len(LANDMARK_NAMES) == 6


def test_paper_contents_are_present() -> None:
    # x^mask: extent, axis, region geometry, segmentation scores and availability
    for name in ("area", "axis_dx", "axis_length", "wrist_area", "score", "present"):
        assert name in MASK_DESC_NAMES
    assert [n for n in MASK_DESC_NAMES if n.startswith("available_")] == [
        *(f"available_{n}" for n in LANDMARK_NAMES),
        "available_shaft",
    ]
    # x^depth: landmark depths, ratios, differences, statistics, products, availability
    for prefix in ("depth_", "ratio_", "diff_", "ratio_x_", "ratio_y_", "depth_available_"):
        assert any(n.startswith(prefix) for n in DEPTH_DESC_NAMES), prefix
    assert {"instrument_median", "background_median", "image_median"} <= set(DEPTH_DESC_NAMES)


def test_docs_tables_match_the_code() -> None:
    for title, layout in (("mask", MASK_DESC_LAYOUT), ("depth", DEPTH_DESC_LAYOUT)):
        rows = _doc_table(title)
        assert rows == [(i, e.name, e.unit, e.how) for i, e in enumerate(layout)], title
        assert not any(re.search(r"\|", e.how) for e in layout)
