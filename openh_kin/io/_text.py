"""Short texts for messages, shared by the io modules."""

from __future__ import annotations

from collections.abc import Iterable

__all__ = ["index_runs"]


def index_runs(indices: Iterable[int], limit: int = 8) -> str:
    """Sorted indices as runs: ``[3, 4, 5, 9]`` -> ``"3-5, 9"``.

    At most ``limit`` runs are shown, then ``", ..."``; an empty input gives ``""``.
    """
    runs: list[list[int]] = []
    for i in sorted(int(x) for x in indices):
        if runs and i == runs[-1][1] + 1:
            runs[-1][1] = i
        else:
            runs.append([i, i])
    text = ", ".join(f"{a}-{b}" if b > a else f"{a}" for a, b in runs[:limit])
    return text + (", ..." if len(runs) > limit else "")
