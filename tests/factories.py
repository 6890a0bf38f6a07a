"""Test data factories: tiny synthetic episodes and leaves written with the real LeafWriter.

Import them in any test (``pyproject.toml`` puts ``tests/`` on ``sys.path``)::

    from factories import BuiltLeaf, synthetic_episode, write_leaf

The ``make_leaf`` fixture in ``tests/conftest.py`` wraps :func:`write_leaf`::

    def test_something(make_leaf):
        built = make_leaf(n_episodes=3, version="v3.0", gaps={1: (10,)}, with_video=True)
        reader = LeafReader(built.path)
        built.episodes[1]          # the Episode objects that were written

``write_leaf(path, ...)`` / ``make_leaf(...)`` (the latter into a fresh folder under the test's
``tmp_path``) return a :class:`BuiltLeaf` ``(path, episodes, frames, camera)``. Arguments (all
keyword):

* ``n_episodes`` (3), ``n_frames`` (int or one per episode; default 24, 30, 36, ...),
* ``version`` (``"v2.1"`` or ``"v3.0"``), ``layout`` (``"jhu"`` or ``"hamlyn"``),
* ``gaps``: ``{episode: (t, ...)}``, a recording gap after frame ``t`` (frame index jumps by 4
  and the timestamp with it),
* ``with_video``: write one camera (``observation.images.endoscope.left`` for JHU,
  ``observation.images.color`` for Hamlyn) of ``video_hw`` (32, 48) frames with ``codec``
  (``"mpeg4"``: the cheapest encoder; pass ``"libsvtav1"`` for AV1),
* ``fps`` (30), ``seed`` (0), ``name`` (``"leaf"``, ``make_leaf`` only), any other
  :class:`LeafWriter` keyword (``quat_order``, ``chunks_size``, ``data_path``,
  ``with_modality``...).

``synthetic_episode(n_frames, seed=..., gap_after=...)`` builds one smooth two-arm episode (SI
units, unit ``xyzw`` quaternions) and ``synthetic_frames(n, hw, seed)`` deterministic RGB
frames. ``edit_json``, ``edit_jsonl`` and ``rewrite_parquet`` post-process written files to
inject defects.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from openh_kin.episode import ARMS, ArmStates, Episode, Intervals
from openh_kin.io.lerobot import LeafWriter
from openh_kin.quaternion import from_rotvec

TOOLS = {"psm1": "Large Needle Driver", "psm2": "Debakey Forceps"}


def synthetic_episode(
    n_frames: int,
    *,
    seed: int = 0,
    fps: float = 30.0,
    gap_after: Sequence[int] = (),
    gap_frames: int = 4,
    task: str = "cholecystectomy",
    leaf: str = "leaf",
    index: int = 0,
) -> Episode:
    """A smooth two-arm episode: positions within ~5 cm, slow rotations, jaw in [-0.3, 1.2] rad.

    ``gap_after`` lists frames ``t`` followed by a recording gap: the frame index (and the
    timestamp, ``frame_index / fps``) jumps by ``gap_frames`` instead of 1.
    """
    rng = np.random.default_rng(seed)
    steps = np.ones(max(n_frames - 1, 0), dtype=np.int64)
    for t in gap_after:
        steps[t] = gap_frames
    fi = np.concatenate([[0], np.cumsum(steps)]).astype(np.int64)
    ts = fi / fps
    arms = {}
    for a, arm in enumerate(ARMS):
        t = np.linspace(0.0, 1.0, n_frames)
        phase = rng.uniform(0, 2 * np.pi, size=3)
        pos = 0.05 * np.sin(2 * np.pi * t[:, None] * (a + 1) + phase) + np.array([0.0, 0.01, 0.1])
        rv0 = rng.normal(size=3)
        rv = rv0 + 0.3 * np.sin(2 * np.pi * t[:, None] + phase)
        quat = from_rotvec(rv)
        jaw = 0.45 + 0.75 * np.sin(2 * np.pi * t * 1.5 + phase[0])
        arms[arm] = ArmStates(pos, quat, jaw, np.ones(n_frames, dtype=bool))
    return Episode(
        key=f"{leaf}/episode_{index:06d}",
        leaf=leaf,
        episode_index=index,
        fps=fps,
        timestamp_s=ts,
        frame_index=fi,
        arms=arms,
        intervals=Intervals.from_timestamps(ts, fps, frame_index=fi),
        task=task,
        tools=dict(TOOLS),
    )


def synthetic_frames(n: int, hw: tuple[int, int] = (32, 48), seed: int = 0) -> np.ndarray:
    """``(n, H, W, 3)`` uint8 frames: a moving gradient plus noise, deterministic."""
    rng = np.random.default_rng(seed)
    h, w = hw
    yy, xx = np.mgrid[0:h, 0:w]
    out = np.empty((n, h, w, 3), dtype=np.uint8)
    for i in range(n):
        base = (xx * 4 + yy * 2 + 5 * i) % 256
        out[i, ..., 0] = base
        out[i, ..., 1] = (255 - base) // 2
        out[i, ..., 2] = rng.integers(0, 40, size=(h, w))
    return out


@dataclass
class BuiltLeaf:
    """A leaf written by :func:`make_leaf`: its folder, the Episodes and frames written."""

    path: Path
    episodes: list[Episode]
    frames: dict[int, np.ndarray] = field(default_factory=dict)
    camera: str | None = None


def write_leaf(
    path: Path,
    *,
    n_episodes: int = 3,
    n_frames: int | Sequence[int] | None = None,
    version: str = "v2.1",
    layout: str = "jhu",
    gaps: Mapping[int, Sequence[int]] | None = None,
    with_video: bool = False,
    video_hw: tuple[int, int] = (32, 48),
    codec: str = "mpeg4",
    fps: float = 30.0,
    seed: int = 0,
    tasks: Sequence[str] | None = None,
    **writer_kwargs: Any,
) -> BuiltLeaf:
    """Write a tiny leaf with :class:`LeafWriter` (see the module docstring)."""
    if n_frames is None:
        lengths = [24 + 6 * i for i in range(n_episodes)]
    elif isinstance(n_frames, int):
        lengths = [n_frames] * n_episodes
    else:
        lengths = list(n_frames)
    camera = None
    cameras = None
    if with_video:
        camera = (
            "observation.images.endoscope.left" if layout == "jhu" else "observation.images.color"
        )
        cameras = {camera: video_hw}
    episodes: list[Episode] = []
    frames: dict[int, np.ndarray] = {}
    with LeafWriter(
        path,
        fps=fps,
        version=version,
        layout=layout,
        cameras=cameras,
        codec=codec,
        **writer_kwargs,
    ) as w:
        for i, n in enumerate(lengths):
            task = tasks[i % len(tasks)] if tasks else ("dissection" if i % 2 else "clipping")
            ep = synthetic_episode(
                n,
                seed=seed + i,
                fps=fps,
                gap_after=(gaps or {}).get(i, ()),
                task=task,
                leaf=path.name,
                index=i,
            )
            fr = None
            if camera is not None:
                frames[i] = synthetic_frames(n, video_hw, seed=seed + i)
                fr = {camera: frames[i]}
            w.add_episode(ep, frames=fr)
            episodes.append(ep)
    return BuiltLeaf(path, episodes, frames, camera)


def edit_json(path: Path, fn: Callable[[Any], Any]) -> None:
    """Replace the JSON object in ``path`` by ``fn(obj)`` (``fn`` may edit in place)."""
    obj = json.loads(path.read_text())
    new = fn(obj)
    path.write_text(json.dumps(obj if new is None else new, indent=2))


def edit_jsonl(path: Path, fn: Callable[[list[dict[str, Any]]], list[dict[str, Any]]]) -> None:
    """Replace the rows of a ``.jsonl`` file by ``fn(rows)``."""
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    path.write_text("".join(json.dumps(r) + "\n" for r in fn(rows)))


def rewrite_parquet(
    path: Path, fn: Callable[[pa.Table], pa.Table], *, row_group_size: int | None = None
) -> None:
    """Replace a parquet file's table by ``fn(table)``; keeps one row group per episode
    (v3.0 files) unless ``row_group_size`` says otherwise."""
    pf = pq.ParquetFile(path)
    groups = [pf.read_row_group(i) for i in range(pf.metadata.num_row_groups)]
    pf.close()
    new_groups = [fn(g) for g in groups]
    with pq.ParquetWriter(path, new_groups[0].schema) as w:
        for g in new_groups:
            w.write_table(g, row_group_size=row_group_size or max(g.num_rows, 1))


def write_zero_leaf(
    root: Path,
    rel: str,
    lengths: list[int],
    *,
    camera: str | None = "observation.images.endoscope.left",
    force: bool = False,
) -> Path:
    """A real v2.1 leaf at ``root / rel`` written by LeafWriter: zero states, tiny H.264 videos.

    One episode per entry of ``lengths`` (frames); ``camera=None`` writes no video. For tests that
    need leaves on disk (cohorts, splits) but not meaningful kinematics.
    """
    from openh_kin.episode import ArmStates, Episode, Intervals
    from openh_kin.io.lerobot import LeafWriter

    def episode(t: int) -> Episode:
        arm = ArmStates(np.zeros((t, 3)), np.tile([0, 0, 0, 1.0], (t, 1)), np.zeros(t), np.ones(t))
        return Episode(
            key="k",
            leaf="l",
            episode_index=0,
            fps=30.0,
            timestamp_s=np.arange(t) / 30.0,
            frame_index=np.arange(t),
            arms={"psm1": arm, "psm2": arm},
            intervals=Intervals.single(t),
        )

    cameras = {camera: (16, 16)} if camera else None
    with LeafWriter(root / rel, cameras=cameras, codec="libx264", force=force) as w:
        for t in lengths:
            frames = {camera: [np.zeros((16, 16, 3), np.uint8)] * t} if camera else None
            w.add_episode(episode(t), frames=frames)
    return root / rel
