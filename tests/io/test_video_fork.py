"""openh_kin.io.video.fork: readers across fork (DataLoader workers) and the at-fork hooks."""

from __future__ import annotations

import gc
import os
import pickle
import select
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import av
import pytest
from video_helpers import H, W, frame_id, id_frame

from openh_kin.io.video import (
    VideoReader,
    encode_video,
)


def _run_in_fork(work: Callable[[], object], timeout_s: int = 20, grace_s: float = 10) -> object:
    """Run ``work`` in a forked child and return what it returned (pickled through a pipe).

    A hang can only fail the test, never stall the run. The child unblocks SIGALRM, restores
    its default action and arms an alarm, so a hang inside C code (where a Python-level handler
    installed by another test would never run) kills it. The parent does not rely on that
    alone: it waits at most ``timeout_s + grace_s`` seconds for the child's result, then kills
    the child and fails.
    """
    # openh_kin.io.video collects garbage in the parent before a fork while a decoder is open
    # (its at-fork hook), so a decoder left behind by an earlier test is not freed in the child.
    rfd, wfd = os.pipe()
    pid = os.fork()
    if pid == 0:  # child
        code = 1
        try:
            os.close(rfd)
            signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGALRM})
            signal.signal(signal.SIGALRM, signal.SIG_DFL)
            signal.alarm(timeout_s)
            data = pickle.dumps(work())
            while data:
                data = data[os.write(wfd, data) :]
            code = 0
        finally:
            os._exit(code)
    os.close(wfd)
    deadline = time.monotonic() + timeout_s + grace_s
    chunks: list[bytes] = []
    try:
        while True:
            ready, _, _ = select.select([rfd], [], [], max(deadline - time.monotonic(), 0.0))
            if not ready:
                _kill(pid)
                pytest.fail(f"forked child hung: no result within {timeout_s + grace_s} s; killed")
            chunk = os.read(rfd, 1 << 16)
            if not chunk:
                break
            chunks.append(chunk)
        while True:  # the pipe closed: the child is exiting
            done, status = os.waitpid(pid, os.WNOHANG)
            if done:
                break
            if time.monotonic() > deadline:
                _kill(pid)
                pytest.fail(f"forked child did not exit within {timeout_s + grace_s} s; killed")
            time.sleep(0.01)
    finally:
        os.close(rfd)
    assert os.waitstatus_to_exitcode(status) == 0, f"forked child failed: status {status}"
    return pickle.loads(b"".join(chunks))


def _kill(pid: int) -> None:
    os.kill(pid, signal.SIGKILL)
    os.waitpid(pid, 0)


def test_reader_survives_fork(tmp_path: Path) -> None:
    # A DataLoader worker forks with the parent's reader already decoding; the child must
    # neither hang nor touch the parent's decoder (PyAV's per-thread swscale context and the
    # decoder threads do not survive a fork).
    path = tmp_path / "v.mp4"
    encode_video(path, [id_frame(i) for i in range(20)], fps=30, codec="libsvtav1")
    r = VideoReader(path, fps=30)
    r.read([5])
    av.VideoFrame(W, H, "yuv420p").to_ndarray(format="rgb24")  # PyAV's thread-local sws

    def child() -> list[int]:
        return [frame_id(f) for f in r.read([9, 1])] + [frame_id(f) for f in r][:3]

    assert _run_in_fork(child) == [9, 1, 0, 1, 2]
    assert [frame_id(f) for f in r.read([6])] == [6]


def test_reader_never_used_in_forked_child_is_freed_safely(tmp_path: Path) -> None:
    # A reader the child never uses (here: one suspended mid-iteration) is garbage-collected
    # in the child; freeing the parent's decoder there would join frame threads that do not
    # exist (a hang with PyAV 15). The fork hook parks it instead.

    path = tmp_path / "v.mp4"
    encode_video(path, [id_frame(i) for i in range(20)], fps=30, codec="libsvtav1")
    idle = VideoReader(path, fps=30)
    it = iter(idle)
    assert [frame_id(next(it)), frame_id(next(it))] == [0, 1]
    used = VideoReader(path, fps=30)
    used.read([5])
    holder = [idle, it]
    # free earlier tests' garbage here, so that the child's collection finds only these readers
    # (decoders of other libraries, e.g. torchvision's in the lerobot venvs, have the same
    # problem and are not ours to park)
    gc.collect()

    def child() -> list[int]:
        holder.clear()
        gc.collect()
        return [frame_id(f) for f in used.read([9, 1])]

    del idle, it
    assert _run_in_fork(child) == [9, 1]
    assert [frame_id(f) for f in holder[1]][:2] == [2, 3]  # the parent's iteration goes on


_HOOK_SCRIPT = """
import gc, os, sys
from pathlib import Path

import openh_kin.io.video as v
from openh_kin.io.video import fork


def full_collections_during_fork():
    starts = []

    def count(phase, info):
        if phase == "start" and info.get("generation") == 2:
            starts.append(1)

    gc.disable()  # no automatic collection may be counted
    gc.callbacks.append(count)
    pid = os.fork()
    if pid == 0:
        os._exit(0)
    os.waitpid(pid, 0)
    gc.callbacks.remove(count)
    gc.enable()
    return len(starts)


path = Path(sys.argv[1])
seen = [fork.hooks_installed(), full_collections_during_fork()]
v.probe_video(path)  # opens the file, but no decoder
seen += [fork.hooks_installed(), full_collections_during_fork()]
r = v.VideoReader(path, fps=30)
seen += [fork.hooks_installed(), len(fork.OPEN_READERS), full_collections_during_fork()]
r.close()
seen += [len(fork.OPEN_READERS), full_collections_during_fork()]
r.read([2])  # reopens its decoder
seen += [len(fork.OPEN_READERS), full_collections_during_fork()]
r.close()
print(seen)
"""


def test_fork_hooks_are_installed_and_collect_only_while_a_decoder_is_open(
    tmp_path: Path,
) -> None:
    # A fresh interpreter: this one has opened decoders (and so installed the hooks) already.
    video = tmp_path / "v.mp4"
    encode_video(video, [id_frame(i) for i in range(3)], fps=30, codec="mpeg4")
    out = subprocess.run(
        [sys.executable, "-c", _HOOK_SCRIPT, str(video)],
        cwd=Path(__file__).resolve().parents[2],  # the repository root: this checkout's package
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert out.returncode == 0, out.stderr
    # import: no hook, no collection at fork; probe: still none; an open reader: the hooks,
    # one collection per fork; closed: none; reopened: one again
    assert out.stdout.strip() == str([False, 0, False, 0, True, 1, 1, 0, 0, 1, 1])


def _hang_with_alarm_blocked() -> None:
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGALRM})
    time.sleep(60)


def test_hung_child_fails_instead_of_stalling() -> None:
    # The guard itself: a child that never returns fails the test within its time limit,
    # killed by its alarm, or, when the alarm cannot reach it, by the parent.
    t0 = time.monotonic()
    with pytest.raises(AssertionError, match="forked child failed: status"):
        _run_in_fork(lambda: time.sleep(60), timeout_s=1, grace_s=5)
    assert time.monotonic() - t0 < 5
    t0 = time.monotonic()
    with pytest.raises(pytest.fail.Exception, match="forked child hung: no result within 2 s"):
        _run_in_fork(_hang_with_alarm_blocked, timeout_s=1, grace_s=1)
    assert time.monotonic() - t0 < 5
