"""Write synthetic Open-H cohorts: leaves, ground-truth sidecars, quirks and a manifest.

Conventions (stated once here, tested in ``tests/synth/test_generate.py``):

* Offsets follow DESIGN.md: ``offset_frames = k`` means video frame ``t`` shows the state
  recorded at row ``t + k``. Every episode is cut from a longer underlying trajectory sampled at
  the leaf's frame rate (``margin`` samples before and after), so the state shown by a video frame
  is defined even when ``t + k`` falls outside the episode.
* Recording gaps drop a run of rows *and* the matching video frames, and row ``i`` still pairs
  with video frame ``i``, as in the Open-H converters. Rows sit on a *recording clock*
  ``c[t]`` (frame periods since the first row, jumping by ``n + 1`` over a gap of ``n`` dropped
  frames) and ``timestamp = c / fps``. ``gap_encoding="timestamp"`` (the default, as Open-H's
  dVRK converter writes) stores ``frame_index = 0..T-1``, so a gap shows only as a timestamp
  jump; ``gap_encoding="frame_index"`` stores ``frame_index = c`` (both jump). The ground truth
  stores, per video frame, the recording-clock index of the state it shows (``c[t] + k``).
* Randomness: every episode draws from generators seeded by
  ``SeedSequence(seed, spawn_key=(crc32(cohort), crc32(leaf path), episode, stream))``, so
  changing ``episodes`` never changes the episodes that both runs write, and ``workers`` never
  changes any output. Which episodes have gaps follows a seeded golden-ratio sequence, so the
  share holds for any ``episodes``.
"""

from __future__ import annotations

import math
import os
import zlib
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, StrictInt, StrictStr
from pydantic_core import PydanticCustomError

from openh_kin import quaternion as quat
from openh_kin.episode import ARMS, ArmStates, Episode, Intervals
from openh_kin.errors import FormatError, OutputExistsError
from openh_kin.files import Schema, package_version, validate_model
from openh_kin.synth.camera import PinholeCamera
from openh_kin.synth.card import write_dataset_card
from openh_kin.synth.ground_truth import (
    EpisodeGroundTruth,
    GroundTruthWriter,
    compress_frames,
    landmark_visibility,
    landmarks_3d,
)
from openh_kin.synth.kinematics import (
    ArmTrajectory,
    InstrumentModel,
    base_transform,
    simulate_arm,
)
from openh_kin.synth.presets import CohortPreset, LeafPreset, cohort_preset
from openh_kin.synth.progress import CohortProgress, ProgressArg
from openh_kin.synth.quirks import apply_quirks, check_quirks, quirk_names
from openh_kin.synth.render import ArmPose, Renderer

if TYPE_CHECKING:
    from openh_kin.io.leaf_videos import EncodedVideo, VideoSpec

__all__ = [
    "GAP_ENCODINGS",
    "GENERATOR_VERSION",
    "MANIFEST",
    "MANIFEST_SCHEMA",
    "MANIFEST_SCHEMA_VERSION",
    "QUIRKS",
    "EpisodePlan",
    "Manifest",
    "ManifestModel",
    "SynthConfig",
    "SynthEpisode",
    "load_manifest",
    "make_cohort",
    "manifest_path",
    "plan_leaf",
    "synthesize_episode",
]

GENERATOR_VERSION = "1.2"
"""Bumped whenever the output for a given seed and configuration changes."""
MANIFEST = Schema("openh_kin.synth.manifest", 1)
"""Schema of the cohort manifest ``<out>/synth/<cohort>.manifest.json``."""
MANIFEST_SCHEMA = MANIFEST.id
MANIFEST_SCHEMA_VERSION = MANIFEST.version
QUIRKS: tuple[str, ...] = quirk_names()
"""Built-in defects of real Open-H leaves (OPENH_FORMAT.md, "Known problems") that can be
injected (:mod:`openh_kin.synth.quirks` holds the registry)."""

GAP_ENCODINGS: tuple[str, ...] = ("timestamp", "frame_index")
"""How a recording gap shows in a leaf: only as a ``timestamp`` jump (Open-H's dVRK converter,
the default) or as a jump of ``frame_index`` and ``timestamp`` (generator 1.1 and earlier)."""

_GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0
_STREAM_PLAN, _STREAM_SCENE, _STREAM_ARM0 = 0, 1, 2


@dataclass(frozen=True)
class SynthConfig:
    """Everything that decides a synthetic cohort's bytes.

    Attributes:
        cohort: ``"main"``, ``"cao"`` or ``"hamlyn"``.
        episodes: Total episodes, spread over the leaves in proportion to the paper's counts
            (at least one per leaf); ``None`` with ``scale="paper"``.
        scale: ``"paper"`` for the paper's episode counts, else ``None``.
        seed: Cohort seed (non-negative integer).
        resolution: ``(width, height)`` of the video.
        fps: Frame rate of every leaf; ``None`` keeps each preset's (30, Hamlyn tissue_lifting 15).
        version: LeRobot format, ``"v2.1"`` or ``"v3.0"``.
        codec: Video encoder (``libsvtav1``: AV1 as lerobot 0.3.3 writes; ``libx264`` works).
        gap_share: Share of episodes with recording gaps, in ``[0, 1]``.
        gap_frames: ``(lo, hi)`` frames dropped per gap.
        gap_encoding: ``"timestamp"`` (``frame_index`` always ``0..T-1``, a gap is only a
            timestamp jump, as Open-H's converter writes) or ``"frame_index"`` (both jump).
        offset_range: ``(lo, hi)`` inclusive range of the video-to-kinematics offset ``k``.
        quirks: Defects to inject after writing (:data:`QUIRKS`).
        episode_frames: Override of every leaf's ``(lo, hi)`` episode length (quick runs, tests).
        workers: Worker processes rendering episodes (1: in this process).
    """

    cohort: str
    episodes: int | None = None
    scale: str | None = None
    seed: int = 0
    resolution: tuple[int, int] = (320, 180)
    fps: float | None = None
    version: str = "v2.1"
    codec: str = "libsvtav1"
    gap_share: float = 0.2
    gap_frames: tuple[int, int] = (2, 15)
    offset_range: tuple[int, int] = (-10, 10)
    quirks: tuple[str, ...] = ()
    episode_frames: tuple[int, int] | None = None
    workers: int = 1
    gap_encoding: str = "timestamp"

    def validate(self) -> None:
        """Raise :class:`ValueError` (``FormatError``) naming the first invalid setting."""
        if (self.episodes is None) == (self.scale is None):
            raise FormatError("give exactly one of episodes=N and scale='paper'")
        if self.scale is not None and self.scale != "paper":
            raise FormatError(f"scale={self.scale!r}: the only scale is 'paper'")
        if self.episodes is not None and self.episodes < 1:
            raise FormatError(f"episodes={self.episodes} must be >= 1")
        if self.seed < 0:
            raise FormatError(f"seed={self.seed} must be a non-negative integer")
        w, h = self.resolution
        if w < 16 or h < 9 or w % 2 or h % 2:
            raise FormatError(
                f"resolution {w}x{h}: width and height must be even and at least 16x9 "
                "(yuv420p video needs even sizes)"
            )
        if self.fps is not None and not (math.isfinite(self.fps) and self.fps > 0):
            raise FormatError(f"fps={self.fps} must be finite and > 0")
        if self.version not in ("v2.1", "v3.0"):
            raise FormatError(f"version={self.version!r}: expected 'v2.1' or 'v3.0'")
        if not 0.0 <= self.gap_share <= 1.0:
            raise FormatError(f"gap_share={self.gap_share} must lie in [0, 1]")
        lo, hi = self.offset_range
        if lo > hi:
            raise FormatError(f"offset_range=({lo}, {hi}): lo must not exceed hi")
        g0, g1 = self.gap_frames
        if not 1 <= g0 <= g1:
            raise FormatError(f"gap_frames=({g0}, {g1}) must satisfy 1 <= lo <= hi")
        if self.gap_encoding not in GAP_ENCODINGS:
            raise FormatError(
                f"gap_encoding={self.gap_encoding!r}: expected one of {', '.join(GAP_ENCODINGS)}"
            )
        check_quirks(self.quirks, self.version)
        if self.episode_frames is not None:
            f0, f1 = self.episode_frames
            if not 8 <= f0 <= f1:
                raise FormatError(f"episode_frames=({f0}, {f1}) must satisfy 8 <= lo <= hi")
        if self.workers < 1:
            raise FormatError(f"workers={self.workers} must be >= 1")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready parameters (written to the manifest)."""
        return {
            "cohort": self.cohort,
            "episodes": self.episodes,
            "scale": self.scale,
            "seed": self.seed,
            "resolution": list(self.resolution),
            "fps": self.fps,
            "version": self.version,
            "codec": self.codec,
            "gap_share": self.gap_share,
            "gap_frames": list(self.gap_frames),
            "gap_encoding": self.gap_encoding,
            "offset_range": list(self.offset_range),
            "quirks": list(self.quirks),
            "episode_frames": list(self.episode_frames) if self.episode_frames else None,
        }


@dataclass(frozen=True)
class EpisodePlan:
    """What is decided about an episode before any motion is simulated.

    Attributes:
        cohort: Cohort name.
        leaf: Leaf path relative to the output root.
        leaf_seed_key: ``crc32`` of the leaf path (part of every spawn key).
        episode_index: Index in the leaf.
        n_frames: Rows (and video frames) written.
        offset_frames: ``k`` (see the module docstring).
        gaps: ``(after_row, n_dropped)`` pairs: rows ``after_row`` and ``after_row + 1`` of the
            written episode are ``n_dropped + 1`` frame indices apart.
        lag_frames: How many frames the setpoints (``action``) lead the measured state.
        tools: ``(psm1, psm2)`` tool names.
        task: Task string.
        source_block: Source block index (episodes sharing scene and setup), or ``None``.
        scene_key: Spawn-key tail of the scene stream (the episode, or its source block).
        gap_encoding: How gaps show in the written ``frame_index`` (:data:`GAP_ENCODINGS`).
    """

    cohort: str
    leaf: str
    leaf_seed_key: int
    episode_index: int
    n_frames: int
    offset_frames: int
    gaps: tuple[tuple[int, int], ...]
    lag_frames: int
    tools: tuple[str, str]
    task: str
    source_block: int | None
    scene_key: tuple[int, ...]
    gap_encoding: str = "timestamp"

    @property
    def n_dropped(self) -> int:
        """Frames dropped by all gaps."""
        return sum(n for _, n in self.gaps)

    @property
    def clock_index(self) -> NDArray[np.int64]:
        """``(T,)`` recording-clock index of the written rows (``timestamp = clock / fps``).

        Frame periods since row 0; jumps by ``n + 1`` over a gap of ``n`` dropped frames.
        """
        c = np.arange(self.n_frames, dtype=np.int64)
        for after, n in self.gaps:
            c[after + 1 :] += n
        return c

    @property
    def frame_index(self) -> NDArray[np.int64]:
        """``(T,)`` ``frame_index`` column as written.

        ``0..T-1`` under the ``"timestamp"`` encoding, :attr:`clock_index` under ``"frame_index"``.
        """
        if self.gap_encoding == "frame_index":
            return self.clock_index
        return np.arange(self.n_frames, dtype=np.int64)

    def gap_records(self, fps: float) -> list[dict[str, Any]]:
        """The gaps as manifest records.

        ``frame_index_*`` hold the written column, ``clock_index_*`` the recording clock (which
        jumps under both encodings).
        """
        fi, c = self.frame_index, self.clock_index
        return [
            {
                "after_row": after,
                "dropped_frames": n,
                "frame_index_before": int(fi[after]),
                "frame_index_after": int(fi[after + 1]),
                "clock_index_before": int(c[after]),
                "clock_index_after": int(c[after + 1]),
                "timestamp_jump_s": (n + 1) / fps,
            }
            for after, n in self.gaps
        ]


@dataclass(frozen=True)
class _LeafContext:
    cohort: str
    leaf: str
    camera_key: str
    preset: LeafPreset
    camera: PinholeCamera
    fps: float
    seed: int
    margin: int
    instrument: InstrumentModel = field(default_factory=InstrumentModel)


@dataclass(frozen=True, eq=False)
class SynthEpisode:
    """One generated episode, ready for :class:`~openh_kin.io.lerobot.LeafWriter`.

    Attributes:
        plan: The plan it was made from.
        episode: States, timestamps and frame indices of the written rows.
        action: ``(T, 16)`` setpoints in the JHU layout.
        frames: ``(T, H, W, 3)`` uint8 RGB video frames (``None`` once encoded by a worker).
        ground_truth: Landmarks, classes and geometry.
        label_chunks: Compressed labels, one chunk per frame (:func:`compress_frames`).
        depth_chunks: Compressed float16 instrument depth (0 off instruments), per frame.
        labels: ``(T, H, W)`` uint8 part labels (``None`` unless ``keep_maps``).
        instrument_depth_m: ``(T, H, W)`` float16 instrument depth (``None`` unless
            ``keep_maps``).
    """

    plan: EpisodePlan
    episode: Episode
    action: NDArray[np.float64]
    frames: NDArray[np.uint8] | None
    ground_truth: EpisodeGroundTruth
    label_chunks: tuple[bytes, ...]
    depth_chunks: tuple[bytes, ...]
    labels: NDArray[np.uint8] | None = None
    instrument_depth_m: NDArray[np.float16] | None = None


def _crc(text: str) -> int:
    return zlib.crc32(text.encode("utf-8")) & 0xFFFFFFFF


def _rng(seed: int, *key: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=tuple(key)))


def _allocate(total: int, weights: Sequence[int]) -> list[int]:
    """Largest-remainder split of ``total`` in proportion to ``weights``, at least 1 each."""
    n = len(weights)
    if total < n:
        raise FormatError(
            f"episodes={total} is fewer than the cohort's {n} leaves; give at least {n}"
        )
    w = np.asarray(weights, dtype=np.float64)
    share = (total - n) * w / w.sum()
    base = np.floor(share).astype(int)
    rest = total - n - int(base.sum())
    order = np.argsort(-(share - base), kind="stable")
    base[order[:rest]] += 1
    return [int(b) + 1 for b in base]


def plan_leaf(
    config: SynthConfig, leaf: str, preset: LeafPreset, n_episodes: int, fps: float
) -> list[EpisodePlan]:
    """Plans of the first ``n_episodes`` episodes of one leaf (independent of ``n_episodes``)."""
    lk = _crc(leaf)
    ck = _crc(config.cohort)
    lo_f, hi_f = config.episode_frames or preset.frames
    u0 = float(_rng(config.seed, ck, lk, 0xFFFF).random())
    plans = []
    for e in range(n_episodes):
        rng = _rng(config.seed, ck, lk, e, _STREAM_PLAN)
        n = int(rng.integers(lo_f, hi_f + 1))
        k = int(rng.integers(config.offset_range[0], config.offset_range[1] + 1))
        lag = int(rng.integers(1, 4))
        block = e // preset.block_size if preset.block_size else None
        src = rng if block is None else _rng(config.seed, ck, lk, 0x10000 + block, _STREAM_PLAN)
        tools = (str(src.choice(preset.tools[0])), str(src.choice(preset.tools[1])))
        task = str(src.choice(preset.tasks))
        gaps: list[tuple[int, int]] = []
        has_gap = ((u0 + e * _GOLDEN) % 1.0) < config.gap_share
        if has_gap and n >= 24:
            n_gaps = 1 if n < 200 else int(rng.integers(1, 3))
            cuts = sorted(int(c) for c in rng.choice(np.arange(8, n - 9), n_gaps, replace=False))
            g0, g1 = config.gap_frames
            gaps = [(c, int(rng.integers(g0, g1 + 1))) for c in cuts]
        scene_key = (e,) if block is None else (0x10000 + block,)
        plans.append(
            EpisodePlan(
                cohort=config.cohort,
                leaf=leaf,
                leaf_seed_key=lk,
                episode_index=e,
                n_frames=n,
                offset_frames=k,
                gaps=tuple(gaps),
                lag_frames=lag,
                tools=tools,
                task=task,
                source_block=block,
                scene_key=scene_key,
                gap_encoding=config.gap_encoding,
            )
        )
    return plans


def _poses(traj: Sequence[ArmTrajectory], u: int) -> list[ArmPose | None]:
    return [
        ArmPose(tr.rcm_m, tr.wrist_m[u], tr.hinge_m[u], tr.jaw_bases_m[u], tr.jaw_tips_m[u])
        for tr in traj
    ]


def _to_base(
    tr: ArmTrajectory, idx: NDArray[np.int64], cam_to_base: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    rot, t = cam_to_base[:3, :3], cam_to_base[:3, 3]
    pos = tr.tip_m[idx] @ rot.T + t
    q_rot = quat.from_matrix(rot)
    q = quat.multiply(np.broadcast_to(q_rot, (idx.size, 4)), tr.quat_xyzw[idx])
    return pos, np.asarray(quat.align_hemisphere(q))


def synthesize_episode(
    ctx: _LeafContext, plan: EpisodePlan, *, keep_maps: bool = False
) -> SynthEpisode:
    """Simulate, render and annotate one episode (deterministic in ``ctx.seed`` and ``plan``).

    Labels and depth are returned compressed (cheap to send between processes); ``keep_maps``
    also returns them as arrays.
    """
    cam, preset, fps = ctx.camera, ctx.preset, ctx.fps
    ck = _crc(ctx.cohort)
    lk = plan.leaf_seed_key
    e = plan.episode_index
    m = ctx.margin
    clock = plan.clock_index
    n_rows_total = int(clock[-1]) + 1
    n_samples = n_rows_total + 2 * m
    scene_rng = _rng(ctx.seed, ck, lk, *plan.scene_key, _STREAM_SCENE)
    # the setup (RCMs, base frames) belongs to the scene: shared by a source block
    rcms = [
        np.asarray(preset.workspace.rcm_m[a], dtype=np.float64)
        + scene_rng.normal(0.0, preset.workspace.rcm_jitter_m, 3)
        for a in range(2)
    ]
    if preset.external_camera:
        cam_to_base = np.stack(
            [base_transform(scene_rng, max_angle_rad=0.6, max_shift_m=0.1) for _ in range(2)]
        )
    else:
        cam_to_base = np.stack([np.eye(4), np.eye(4)])
    renderer = Renderer(cam, preset.style, scene_rng, ctx.instrument, fps=fps)
    traj = [
        simulate_arm(
            _rng(ctx.seed, ck, lk, e, _STREAM_ARM0 + a),
            n_samples,
            fps,
            arm=a,
            camera=cam,
            workspace=preset.workspace,
            stats=preset.stats,
            instrument=ctx.instrument,
            rcm_m=rcms[a],
        )
        for a in range(2)
    ]
    plan_rng = _rng(ctx.seed, ck, lk, e, _STREAM_PLAN + 100)
    u_rows = m + clock
    u_vid = u_rows + plan.offset_frames
    u_act = u_rows + plan.lag_frames
    arms: dict[str, ArmStates] = {}
    action = np.empty((plan.n_frames, 16))
    video_state = np.empty((plan.n_frames, 2, 8))
    for a, arm in enumerate(ARMS):
        tr = traj[a]
        pos, q = _to_base(tr, u_rows, cam_to_base[a])
        arms[arm] = ArmStates(pos, q, tr.jaw_rad[u_rows], np.ones(plan.n_frames, dtype=bool))
        pos_sp, q_sp = _to_base(tr, u_act, cam_to_base[a])
        q_sp = np.asarray(quat.align_hemisphere(q_sp, q))
        pos_sp = pos_sp + plan_rng.normal(0.0, 2e-5, pos_sp.shape)
        jaw_sp = tr.jaw_rad[u_act] + plan_rng.normal(0.0, 0.004, plan.n_frames)
        action[:, 8 * a : 8 * a + 3] = pos_sp
        action[:, 8 * a + 3 : 8 * a + 7] = q_sp
        action[:, 8 * a + 7] = jaw_sp
        pv, qv = _to_base(tr, u_vid, cam_to_base[a])
        video_state[:, a] = np.concatenate([pv, qv, tr.jaw_rad[u_vid][:, None]], axis=1)
    ts = clock.astype(np.float64) / fps
    fi = plan.frame_index
    key = f"{plan.leaf}/episode_{e:06d}"
    episode = Episode(
        key=key,
        leaf=plan.leaf,
        episode_index=e,
        fps=fps,
        timestamp_s=ts,
        frame_index=fi,
        arms=arms,
        intervals=Intervals.from_timestamps(ts, fps, frame_index=fi),
        task=plan.task,
        tools={"psm1": plan.tools[0], "psm2": plan.tools[1]},
        cohort=plan.cohort,
        provenance={"generator": "openh_kin.synth", "generator_version": GENERATOR_VERSION},
    )
    # landmarks of what each video frame shows (vectorised), then render frame by frame
    lm = np.empty((plan.n_frames, 2, 6, 3))
    inview = np.empty((plan.n_frames, 2, 6), dtype=bool)
    for a, tr in enumerate(traj):
        lm[:, a], inview[:, a] = landmarks_3d(
            cam,
            tr.rcm_m,
            tr.wrist_m[u_vid],
            tr.hinge_m[u_vid],
            tr.jaw_bases_m[u_vid],
            tr.jaw_tips_m[u_vid],
        )
    h, w = cam.height, cam.width
    frames = np.empty((plan.n_frames, h, w, 3), dtype=np.uint8)
    labels = np.empty((plan.n_frames, h, w), dtype=np.uint8)
    depth = np.empty((plan.n_frames, h, w), dtype=np.float16)
    visible = np.empty_like(inview)
    for t in range(plan.n_frames):
        u = int(u_vid[t])
        rgb, lab, dep = renderer.render(_poses(traj, u), t_s=u / fps, frame_number=t)
        frames[t], labels[t], depth[t] = rgb, lab, dep
        for a in range(2):
            visible[t, a] = landmark_visibility(
                cam, a, lm[t, a], inview[t, a], lab, dep, renderer.scene_depth_m
            )
    px = cam.project(lm).astype(np.float32)
    gt = EpisodeGroundTruth(
        episode_index=e,
        offset_frames=plan.offset_frames,
        video_frame_index=(clock + plan.offset_frames).astype(np.int64),
        landmarks_px=px,
        landmarks_cam_m=lm,
        in_view=inview,
        visible=visible,
        motion_class=np.stack([tr.motion_class[u_rows] for tr in traj], axis=1),
        video_motion_class=np.stack([tr.motion_class[u_vid] for tr in traj], axis=1),
        video_state=video_state,
        rcm_cam_m=np.stack([tr.rcm_m for tr in traj]),
        wrist_cam_m=np.stack([tr.wrist_m[u_vid] for tr in traj], axis=1),
        hinge_cam_m=np.stack([tr.hinge_m[u_vid] for tr in traj], axis=1),
        jaw_bases_cam_m=np.stack([tr.jaw_bases_m[u_vid] for tr in traj], axis=1),
        jaw_tips_cam_m=np.stack([tr.jaw_tips_m[u_vid] for tr in traj], axis=1),
        camera_to_base=cam_to_base,
        scene_depth_m=renderer.scene_depth_m.astype(np.float32),
        gaps=tuple(plan.gap_records(fps)),
        attrs={
            "key": key,
            "lag_frames": plan.lag_frames,
            "tools": list(plan.tools),
            "task": plan.task,
            "source_block": -1 if plan.source_block is None else plan.source_block,
        },
    )
    return SynthEpisode(
        plan,
        episode,
        action,
        frames,
        gt,
        tuple(compress_frames(labels)),
        tuple(compress_frames(depth)),
        labels if keep_maps else None,
        depth if keep_maps else None,
    )


@dataclass(frozen=True)
class Manifest:
    """The ground-truth manifest of one synthetic cohort (``<out>/synth/<cohort>.manifest.json``).

    Attributes:
        path: Where it was written.
        data: The JSON object (see ``docs/synthetic.md`` for the schema).
    """

    path: Path
    data: dict[str, Any]

    @property
    def leaves(self) -> list[dict[str, Any]]:
        """Per-leaf records."""
        return list(self.data["leaves"])

    def offsets(self) -> dict[str, int]:
        """``{episode_key: offset_frames}`` over the cohort."""
        return {ep["key"]: ep["offset_frames"] for lf in self.leaves for ep in lf["episodes"]}

    def gaps(self) -> dict[str, list[dict[str, Any]]]:
        """``{episode_key: gap records}`` for episodes with gaps."""
        return {ep["key"]: ep["gaps"] for lf in self.leaves for ep in lf["episodes"] if ep["gaps"]}


def manifest_path(out: str | os.PathLike[str], cohort: str) -> Path:
    """Where :func:`make_cohort` writes the manifest of ``cohort`` under ``out``."""
    return Path(out) / "synth" / f"{cohort}.manifest.json"


def _number(value: Any) -> Any:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise PydanticCustomError("number", "{value} is not a number", {"value": repr(value)})
    return value


_Number = Annotated[float | int, BeforeValidator(_number)]


class _EpisodeRecord(BaseModel):
    """One entry of a leaf's ``episodes`` (fields the readers of a manifest rely on)."""

    model_config = ConfigDict(extra="allow")
    episode_index: StrictInt = Field(ge=0)
    key: StrictStr
    n_frames: StrictInt = Field(ge=1)
    offset_frames: _Number
    gaps: list[dict[str, Any]]


class _LeafRecord(BaseModel):
    """One entry of ``leaves``."""

    model_config = ConfigDict(extra="allow")
    path: StrictStr
    stratum: StrictStr
    camera_key: StrictStr
    fps: _Number = Field(gt=0)
    n_episodes: StrictInt = Field(ge=0)
    n_frames: StrictInt = Field(ge=0)
    ground_truth: StrictStr
    episodes: list[_EpisodeRecord]


class ManifestModel(BaseModel):
    """A synthetic cohort manifest, validated (see ``docs/synthetic.md``)."""

    model_config = ConfigDict(extra="allow", populate_by_name=True)
    schema_id: StrictStr = Field(alias="schema")
    schema_version: StrictInt
    generator_version: StrictStr
    cohort: StrictStr
    seed: StrictInt
    leaves: list[_LeafRecord]
    quirks: list[dict[str, Any]]
    totals: dict[str, StrictInt]


def load_manifest(path: str | os.PathLike[str]) -> Manifest:
    """Read a manifest written by :func:`make_cohort`.

    Raises:
        DatasetNotFoundError: no such file.
        FormatError: not JSON, another schema, a newer version (upgrade openh-kin), or a
            field missing or of the wrong type (named with its value).
    """
    data = MANIFEST.read_json(path)
    validate_model(ManifestModel, data, where=f"synthetic manifest {path}")
    return Manifest(Path(path), data)


def _render_and_encode(
    ctx: _LeafContext, plan: EpisodePlan, spec: VideoSpec, path: Path, threads: int | None
) -> tuple[SynthEpisode, EncodedVideo]:
    """Synthesise one episode and encode its video (runs in a worker process).

    Returns the episode without its frames (they stay in this process) and the encoded video
    with its image statistics, for ``LeafWriter.add_episode(videos=...)``.
    """
    res = synthesize_episode(ctx, plan)
    assert res.frames is not None  # synthesize_episode always returns frames
    enc = spec.encode(path, res.frames, n_frames=plan.n_frames, threads=threads)
    return replace(res, frames=None), enc


def _results(
    ctx: _LeafContext,
    plans: Sequence[EpisodePlan],
    workers: int,
    spec: VideoSpec,
    paths: Sequence[Path],
) -> Iterator[tuple[SynthEpisode, EncodedVideo]]:
    """Synthesised and encoded episodes in plan order, made by up to ``workers`` processes.

    With several workers each encodes single-threaded (the workers fill the cores); alone,
    SVT-AV1 picks its thread count (its output does not depend on it); other encoders always
    use one thread so that ``workers`` never changes a byte.
    """
    threads = 1 if workers > 1 or spec.codec not in ("libsvtav1", "av1") else None
    jobs = list(zip(plans, paths, strict=True))
    if workers <= 1 or len(plans) <= 1:
        for p, path in jobs:
            yield _render_and_encode(ctx, p, spec, path, threads)
        return
    import multiprocessing as mp

    method = "fork" if "fork" in mp.get_all_start_methods() else "spawn"
    window = 2 * workers
    with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context(method)) as pool:
        pending: list[Future[tuple[SynthEpisode, EncodedVideo]]] = []
        it = iter(jobs)
        for p, path in it:
            pending.append(pool.submit(_render_and_encode, ctx, p, spec, path, threads))
            if len(pending) >= window:
                break
        while pending:
            res = pending.pop(0).result()
            nxt = next(it, None)
            if nxt is not None:
                pending.append(pool.submit(_render_and_encode, ctx, nxt[0], spec, nxt[1], threads))
            yield res


def _gt_path(leaf_dir: Path) -> Path:
    return leaf_dir / "synth" / "ground_truth.h5"


def make_cohort(
    out: str | os.PathLike[str],
    cohort: str,
    *,
    episodes: int | None = None,
    scale: str | None = None,
    seed: int = 0,
    resolution: tuple[int, int] = (320, 180),
    fps: float | None = None,
    version: str = "v2.1",
    codec: str = "libsvtav1",
    gap_share: float = 0.2,
    gap_frames: tuple[int, int] = (2, 15),
    offset_range: tuple[int, int] = (-10, 10),
    quirks: Sequence[str] = (),
    episode_frames: tuple[int, int] | None = None,
    workers: int = 1,
    gap_encoding: str = "timestamp",
    force: bool = False,
    on_episode: Callable[[str], None] | None = None,
    progress: ProgressArg = None,
) -> Manifest:
    """Write a synthetic cohort under ``out`` (an Open-H root) and return its manifest.

    Leaves go to their registry paths (``out/Surgical/jhu/lcsr/arcade/cholecystectomy``, ...),
    each with ``synth/ground_truth.h5``; the manifest goes to
    ``out/synth/<cohort>.manifest.json``. Parameters are those of :class:`SynthConfig`;
    ``on_episode`` is called with each episode key once it is written. ``progress=True`` shows
    a bar on stderr when it is a terminal, else a log line at every tenth of the cohort; a
    callable is called as ``fn(done, total, key)`` (:mod:`openh_kin.synth.progress`).

    Raises:
        FormatError: an invalid parameter (the message names it).
        OutputExistsError: a leaf, sidecar or the manifest exists and ``force`` is false
            (checked before anything is written).
    """
    from openh_kin.io.lerobot import LeafWriter

    config = SynthConfig(
        cohort=cohort,
        episodes=episodes,
        scale=scale,
        seed=seed,
        resolution=(int(resolution[0]), int(resolution[1])),
        fps=fps,
        version=version,
        codec=codec,
        gap_share=gap_share,
        gap_frames=(int(gap_frames[0]), int(gap_frames[1])),
        offset_range=(int(offset_range[0]), int(offset_range[1])),
        quirks=tuple(dict.fromkeys(quirks)),
        episode_frames=episode_frames,
        workers=workers,
        gap_encoding=gap_encoding,
    )
    config.validate()
    preset: CohortPreset = cohort_preset(cohort)
    root = Path(out).expanduser()
    counts = (
        [p.paper_episodes for _, _, p in preset.leaves]
        if config.scale == "paper"
        else _allocate(int(config.episodes or 0), [p.paper_episodes for _, _, p in preset.leaves])
    )
    mpath = manifest_path(root, cohort)
    targets = [mpath] + [root / path for path, _, _ in preset.leaves]
    if not force:
        for t in targets:
            if t.exists():
                raise OutputExistsError(
                    f"{t} already exists; pass --force (force=True) to overwrite it"
                )
    width, height = config.resolution
    margin = max(16, max(abs(v) for v in config.offset_range) + 4)
    leaf_records: list[dict[str, Any]] = []
    tracker = CohortProgress(progress, sum(counts), f"synth {cohort}")
    for (path, camera_key, lp), n_eps in zip(preset.leaves, counts, strict=True):
        leaf_fps = float(config.fps if config.fps is not None else lp.fps)
        camera = PinholeCamera.from_fov(width, height, lp.hfov_deg)
        ctx = _LeafContext(
            cohort=cohort,
            leaf=path,
            camera_key=camera_key,
            preset=lp,
            camera=camera,
            fps=leaf_fps,
            seed=config.seed,
            margin=margin,
        )
        plans = plan_leaf(config, path, lp, n_eps, leaf_fps)
        leaf_dir = root / path
        partial = leaf_dir.parent / f".{leaf_dir.name}.ground_truth.h5.partial"
        records = []
        gtw = GroundTruthWriter(
            partial,
            camera=camera,
            leaf=path,
            fps=leaf_fps,
            attrs={
                "generator_version": GENERATOR_VERSION,
                "seed": config.seed,
                "cohort": cohort,
                "camera_key": camera_key,
                "instrument": _instrument_dict(ctx.instrument),
            },
            force=True,
        )
        try:
            with LeafWriter(
                leaf_dir,
                fps=leaf_fps,
                version=config.version,
                robot_type="dvrk",
                layout=lp.layout,
                cameras={camera_key: (height, width)},
                codec=config.codec,
                force=force,
            ) as writer:
                spec = writer.video_spec(camera_key)
                paths = [writer.incoming_path(camera_key, p.episode_index) for p in plans]
                for res, video in _results(ctx, plans, config.workers, spec, paths):
                    idx = writer.add_episode(
                        res.episode, videos={camera_key: video}, action=res.action
                    )
                    if idx != res.plan.episode_index:
                        raise FormatError(
                            f"{leaf_dir}: LeafWriter assigned index {idx} to episode "
                            f"{res.plan.episode_index}"
                        )
                    gtw.add_episode(
                        res.ground_truth,
                        label_chunks=res.label_chunks,
                        depth_chunks=res.depth_chunks,
                    )
                    records.append(_episode_record(res, leaf_fps))
                    if on_episode is not None:
                        on_episode(res.episode.key)
                    tracker(res.episode.key)
            gtw.close()
        except BaseException:
            gtw.abort()
            tracker.close()
            raise
        gt_file = _gt_path(leaf_dir)
        gt_file.parent.mkdir(parents=True, exist_ok=True)
        os.replace(partial, gt_file)
        leaf_records.append(
            {
                "path": path,
                "stratum": lp.stratum,
                "camera_key": camera_key,
                "layout": lp.layout,
                "fps": leaf_fps,
                "n_episodes": n_eps,
                "n_frames": int(sum(r["n_frames"] for r in records)),
                "camera": camera.to_dict(),
                "ground_truth": str(gt_file.relative_to(root).as_posix()),
                "block_size": lp.block_size,
                "external_camera": lp.external_camera,
                "episodes": records,
            }
        )
    tracker.close()
    quirk_records = apply_quirks(root, leaf_records, quirks=config.quirks, seed=config.seed)
    for lr in leaf_records:
        write_dataset_card(
            root / lr["path"],
            lr,
            config.to_dict(),
            quirks=[q for q in quirk_records if q["leaf"] == lr["path"]],
            force=True,
        )
    payload = {
        "generator": "openh_kin.synth",
        "generator_version": GENERATOR_VERSION,
        "cohort": cohort,
        "seed": config.seed,
        "offset_convention": (
            "video frame t shows the state recorded offset_frames frame periods later on the "
            "recording clock, at clock index c[t] + offset_frames with c = round(timestamp * "
            "fps) (row t + offset_frames when no recording gap lies between)"
        ),
        "leaves": leaf_records,
        "quirks": quirk_records,
        "totals": {
            "episodes": int(sum(lr["n_episodes"] for lr in leaf_records)),
            "frames": int(sum(lr["n_frames"] for lr in leaf_records)),
        },
    }
    MANIFEST.write_json(
        mpath,
        payload,
        parameters=config.to_dict(),
        inputs={"openh_kin_version": package_version()},
        force=True,
    )
    return load_manifest(mpath)


def _instrument_dict(ins: InstrumentModel) -> dict[str, float]:
    return {k: float(getattr(ins, k)) for k in ins.__dataclass_fields__}


def _episode_record(res: SynthEpisode, fps: float) -> dict[str, Any]:
    p = res.plan
    return {
        "episode_index": p.episode_index,
        "key": res.episode.key,
        "n_frames": p.n_frames,
        "offset_frames": p.offset_frames,
        "lag_frames": p.lag_frames,
        "gaps": p.gap_records(fps),
        "source_block": p.source_block,
        "tools": {"psm1": p.tools[0], "psm2": p.tools[1]},
        "task": p.task,
        "seed_spawn_key": [_crc(p.cohort), p.leaf_seed_key, p.episode_index],
        "motion_class_frames": np.bincount(
            res.ground_truth.motion_class.reshape(-1), minlength=5
        ).tolist(),
    }
