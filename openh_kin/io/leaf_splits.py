"""The ``splits`` of a leaf's ``info.json``: ``"a:b"`` ranges, checked against the episodes.

LeRobot reads ``"a:b"`` end-exclusive, and so does openh-kin; ranges written end-inclusive
(``a..b``) are detected and reported both ways, never silently reinterpreted.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence

from openh_kin.episode import Repair
from openh_kin.io._text import index_runs
from openh_kin.io.leaf_meta import LeafInfo

__all__ = ["parse_splits"]

_SPLIT_RE = re.compile(r"\s*(\d+)\s*:\s*(\d+)\s*")


def parse_splits(
    info: LeafInfo, episode_indices: Sequence[int]
) -> tuple[dict[str, tuple[int, int]], dict[str, tuple[int, int]], list[Repair], list[str]]:
    """Parse ``splits`` (``"a:b"``, end-exclusive as in LeRobot) and check them.

    ``total_episodes`` is a count, and episode indices may be non-contiguous (an index at or
    above the count is legal), so ranges are checked against ``limit = max(total_episodes,
    max(episode_indices) + 1)``, not against ``total_episodes``.

    Returns:
        ``(ranges, ranges_inclusive, repairs, notes)``: ``ranges`` is ``{name: (start, stop)}``
        read end-exclusive (LeRobot's reading, the one openh-kin uses), clipped to ``limit``;
        ``ranges_inclusive`` is the same strings read end-inclusive (``"a:b"`` as ``(a, b + 1)``,
        clipped to ``limit``), for leaves whose writer meant ``a..b``; names are kept as
        written, any case. Repairs are leaf-level: ``splits_out_of_range`` for a range past
        ``limit``, ``splits_unparsed`` for a value that is not ``"a:b"`` with ``a <= b``.
        Notes list the episodes covered by no split; when reading the ranges end-inclusive
        would cover every episode, the note says so and gives both readings.
    """
    total = info.total_episodes
    limit = max(total, max(episode_indices) + 1) if episode_indices else total
    ranges: dict[str, tuple[int, int]] = {}
    inclusive: dict[str, tuple[int, int]] = {}
    repairs: list[Repair] = []
    notes: list[str] = []
    for name, value in info.splits.items():
        m = _SPLIT_RE.fullmatch(value)
        if m is None:
            repairs.append(
                Repair("splits_unparsed", f"split {name!r} = {value!r} is not 'a:b'; ignored")
            )
            continue
        a, b = int(m.group(1)), int(m.group(2))
        if b < a:
            repairs.append(
                Repair(
                    "splits_unparsed", f"split {name!r} = {value!r} ends before it starts; ignored"
                )
            )
            continue
        if b > limit:
            repairs.append(
                Repair(
                    "splits_out_of_range",
                    f"split {name!r} = {value!r} reaches past the episodes (total_episodes="
                    f"{total}, largest index {limit - 1}); clipped to {min(a, limit)}:{limit}",
                )
            )
        ranges[name] = (min(a, limit), min(b, limit))
        inclusive[name] = (min(a, limit), min(b + 1, limit))
    if ranges:
        uncovered = [i for i in episode_indices if not _covered(i, ranges)]
        runs = index_runs(uncovered, limit=6)
        if uncovered and all(_covered(i, inclusive) for i in episode_indices):
            readings = "; ".join(
                f"{name!r} = {info.splits[name]!r} covers {_span(ranges[name])} end-exclusive "
                f"(LeRobot), {_span(inclusive[name])} end-inclusive"
                for name in ranges
            )
            notes.append(
                f"{len(uncovered)} episodes are in no split ({runs}) read "
                "end-exclusive as LeRobot does; the ranges look end-inclusive: read "
                f"end-inclusive they cover every episode ({readings}); openh-kin keeps the "
                "end-exclusive reading (LeafReader.split_ranges_inclusive has the other)"
            )
        elif uncovered:
            notes.append(f"{len(uncovered)} episodes are in no split ({runs}); splits may be stale")
    return ranges, inclusive, repairs, notes


def _covered(i: int, ranges: Mapping[str, tuple[int, int]]) -> bool:
    return any(a <= i < b for a, b in ranges.values())


def _span(r: tuple[int, int]) -> str:
    """``(0, 3)`` (end-exclusive) -> ``"0-2"``; an empty range -> ``"nothing"``."""
    a, b = r
    return "nothing" if b <= a else (f"{a}" if b == a + 1 else f"{a}-{b - 1}")
