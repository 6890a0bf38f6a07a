"""Progress of :func:`openh_kin.synth.make_cohort`: a bar, log lines, or a callable.

``progress=True`` shows a tqdm bar on stderr when stderr is a terminal and otherwise prints a
line at every tenth of the cohort (``synth main: 12/40 episodes (30%), 25 s``), so logs of
batch jobs show how far a run got; a callable is called as ``fn(done, total, key)`` after each
episode is written; ``False``/``None`` shows nothing.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from typing import IO, Any

from openh_kin.errors import ArgumentError

__all__ = ["CohortProgress", "ProgressArg"]

ProgressArg = bool | Callable[[int, int, str], None] | None
"""What ``make_cohort(progress=...)`` accepts."""


class CohortProgress:
    """Counts written episodes and reports them as ``progress`` asks.

    Args:
        progress: ``True``, ``False``/``None`` or ``fn(done, total, key)``.
        total: Episodes the run writes.
        desc: Label of the bar and the lines, e.g. ``"synth main"``.
        stream: Where bars and lines go (default ``sys.stderr``).
        steps: Lines per run when the stream is not a terminal (one at each ``1/steps``).

    Raises:
        ArgumentError: ``progress`` is none of these.
    """

    def __init__(
        self,
        progress: ProgressArg,
        total: int,
        desc: str,
        *,
        stream: IO[str] | None = None,
        steps: int = 10,
    ) -> None:
        if not (progress is None or isinstance(progress, bool) or callable(progress)):
            raise ArgumentError(
                f"progress={progress!r}: pass True, False or a callable fn(done, total, key)"
            )
        self.total, self.desc, self.done = int(total), desc, 0
        self._fn = progress if callable(progress) and not isinstance(progress, bool) else None
        self._stream = stream if stream is not None else sys.stderr
        self._bar: Any = None
        self._lines = False
        self._next = 0
        self._steps = max(1, int(steps))
        self._t0 = time.monotonic()
        if progress is True:
            isatty = getattr(self._stream, "isatty", None)
            if callable(isatty) and isatty():
                from tqdm import tqdm

                self._bar = tqdm(
                    total=self.total, desc=desc, unit="ep", leave=False, file=self._stream
                )
            else:
                self._lines = True
                self._next = self._threshold(1)

    def _threshold(self, k: int) -> int:
        return max(1, -(-self.total * k // self._steps))  # ceil(total * k / steps)

    def __call__(self, key: str) -> None:
        """One more episode (``key``) is written."""
        self.done += 1
        if self._fn is not None:
            self._fn(self.done, self.total, key)
        if self._bar is not None:
            self._bar.update(1)
        if self._lines and (self.done >= self._next or self.done == self.total):
            pct = 100 * self.done // max(self.total, 1)
            elapsed = time.monotonic() - self._t0
            print(
                f"{self.desc}: {self.done}/{self.total} episodes ({pct}%), {elapsed:.0f} s",
                file=self._stream,
                flush=True,
            )
            k = 1
            while self._threshold(k) <= self.done and k <= self._steps:
                k += 1
            self._next = self._threshold(k)

    def close(self) -> None:
        """Close the bar (if any)."""
        if self._bar is not None:
            self._bar.close()
            self._bar = None
