"""Fork safety of open decoders: DataLoader workers fork while readers are open.

A PyAV decoder's frame threads (and swscale's slice-thread pools) do not exist in a forked child.
Using the parent's decoder there, or freeing it (which happens when the child garbage-collects a
reader it never uses), joins threads that are not there: the child hangs (PyAV 15) or crashes.
Two hooks make forking safe:

* **before a fork, in the parent**: while at least one decoder of ours is open,
  ``gc.collect()`` frees the readers that are unreachable but still hold a decoder (a reader
  suspended mid-iteration is a reference cycle through its decode generator), so the child
  never inherits them as garbage it would free;
* **after a fork, in the child**: every decoder open in the parent is parked in
  :data:`INHERITED` (kept alive, never used or freed); a reader used in the child reopens its
  file (:class:`~openh_kin.io.video.VideoReader` checks the process id before every use).

Importing :mod:`openh_kin.io.video` registers nothing: the hooks are registered with
``os.register_at_fork`` the first time a decoder opens (:func:`track`), and both do nothing
while no decoder is open, so a process that never decodes, or that has closed its readers,
forks without a garbage collection. (``os.register_at_fork`` cannot unregister, hence the
check inside the hooks.) Decoders opened by other libraries are not ours to park.
"""

from __future__ import annotations

import gc
import os
import threading
import weakref
from typing import Any, Protocol

__all__ = ["INHERITED", "OPEN_READERS", "hooks_installed", "park", "track", "untrack"]


class _ForkAware(Protocol):
    """What the child hook needs of a reader: a way to set its parent's decoder aside."""

    def _park_inherited(self) -> None: ...


INHERITED: list[Any] = []
"""Decoder state a forked child inherited from its parent: kept, never used or freed."""

OPEN_READERS: weakref.WeakSet[_ForkAware] = weakref.WeakSet()
"""Readers holding an open decoder in this process (garbage ones too, until collected)."""

_installed = False
_lock = threading.Lock()


def hooks_installed() -> bool:
    """Whether this process has registered the at-fork hooks (after its first decoder)."""
    return _installed


def track(reader: _ForkAware) -> None:
    """Record that ``reader`` opened a decoder; registers the at-fork hooks on first use."""
    global _installed
    if not _installed and hasattr(os, "register_at_fork"):
        with _lock:
            if not _installed:
                os.register_at_fork(before=_collect_before_fork, after_in_child=_park_after_fork)
                _installed = True
    OPEN_READERS.add(reader)


def untrack(reader: _ForkAware) -> None:
    """Record that ``reader`` closed its decoder."""
    OPEN_READERS.discard(reader)


def park(state: Any) -> None:
    """Keep decoder state inherited from another process alive forever, untouched."""
    INHERITED.append(state)


def _collect_before_fork() -> None:
    """In the parent, free unreachable readers (and their decoders) before the fork.

    Runs only while a decoder of ours is open: with none open there is nothing of ours for the
    child to free, and the fork costs no collection.
    """
    if len(OPEN_READERS):
        gc.collect()


def _park_after_fork() -> None:
    """In a forked child, park every decoder the parent had open (see the module docstring)."""
    for reader in list(OPEN_READERS):
        reader._park_inherited()
    OPEN_READERS.clear()
