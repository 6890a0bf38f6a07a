"""Synthetic cohort presets: which leaves a cohort writes and how each one looks and moves.

Leaf paths, strata and camera keys come from the cohort registry (:mod:`openh_kin.cohorts`), so
synthetic leaves always sit where a cohort looks for them; this module adds what only the
generator needs: paper-scale episode counts, episode lengths, frame rate, scene appearance,
motion statistics, workspace, tools and tasks. The numbers are plausible choices, not
measurements of the real leaves (see ``docs/synthetic.md``).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

from openh_kin.errors import FormatError
from openh_kin.synth.kinematics import MotionStats, Workspace
from openh_kin.synth.render import SceneStyle

__all__ = ["COHORT_NAMES", "CohortPreset", "LeafPreset", "cohort_preset"]

COHORT_NAMES: tuple[str, ...] = ("main", "cao", "hamlyn")


@dataclass(frozen=True)
class LeafPreset:
    """How one synthetic leaf is generated.

    Attributes:
        stratum: The leaf's stratum in the cohort registry (setting or task).
        paper_episodes: Episodes written with ``scale="paper"``.
        frames: ``(lo, hi)`` range of episode lengths in frames (uniform, inclusive).
        fps: Frame rate.
        layout: ``"jhu"`` or ``"hamlyn"`` (:class:`openh_kin.io.lerobot.LeafWriter`).
        hfov_deg: Horizontal field of view of the camera.
        style: Scene appearance.
        stats: Motion statistics.
        workspace: Where the instruments move.
        tools: ``(psm1 choices, psm2 choices)`` tool names.
        tasks: Task strings (``instruction.text``) to draw from.
        block_size: Episodes per source block (consecutive episodes share scene, RCMs, tools
            and task), or ``None`` for independent episodes.
        external_camera: States are reported in per-arm base frames, not the camera frame.
    """

    stratum: str
    paper_episodes: int
    frames: tuple[int, int]
    fps: float = 30.0
    layout: str = "jhu"
    hfov_deg: float = 60.0
    style: SceneStyle = field(default_factory=SceneStyle)
    stats: MotionStats = field(default_factory=MotionStats)
    workspace: Workspace = field(default_factory=Workspace)
    tools: tuple[tuple[str, ...], tuple[str, ...]] = (
        ("Large Needle Driver",),
        ("Debakey Forceps",),
    )
    tasks: tuple[str, ...] = ("manipulate tissue",)
    block_size: int | None = None
    external_camera: bool = False


@dataclass(frozen=True)
class CohortPreset:
    """A synthetic cohort: registry name plus ``(path, camera_key, preset)`` per leaf."""

    name: str
    leaves: tuple[tuple[str, str, LeafPreset], ...]

    @property
    def paper_episodes(self) -> int:
        """Episodes of the paper-scale cohort."""
        return sum(p.paper_episodes for _, _, p in self.leaves)


_GRIPPERS_JHU = (
    ("Large Needle Driver", "Maryland Bipolar Forceps", "Cadiere Forceps"),
    ("Debakey Forceps", "Fenestrated Bipolar Forceps", "Prograsp Forceps"),
)

_MAIN: dict[str, LeafPreset] = {
    # 744 + 163 + 23 = 930 episodes, about 134 frames each (124,839 frames in the paper)
    "cholecystectomy_training": LeafPreset(
        stratum="cholecystectomy_training",
        paper_episodes=744,
        frames=(90, 178),
        style=SceneStyle(
            tissue_dark=(120.0, 55.0, 40.0),
            tissue_light=(225.0, 150.0, 110.0),
            vessel=(110.0, 25.0, 30.0),
            n_vessels=5,
        ),
        stats=MotionStats(speed_cm_s=(0.5, 2.5)),
        tools=_GRIPPERS_JHU,
        tasks=(
            "dissect the gallbladder from the liver bed",
            "retract the gallbladder fundus",
            "expose the cystic duct",
        ),
    ),
    "porcine_cholecystectomy": LeafPreset(
        stratum="porcine_cholecystectomy",
        paper_episodes=163,
        frames=(90, 178),
        style=SceneStyle(
            tissue_dark=(85.0, 18.0, 25.0),
            tissue_light=(190.0, 75.0, 80.0),
            vessel=(60.0, 5.0, 15.0),
            n_vessels=9,
            specular=0.7,
        ),
        stats=MotionStats(speed_cm_s=(0.7, 3.0), idle_s=(0.3, 1.0), p_exit=0.08),
        tools=_GRIPPERS_JHU,
        tasks=("porcine cholecystectomy", "grasp and retract the gallbladder"),
    ),
    "cautery": LeafPreset(
        stratum="cautery",
        paper_episodes=23,
        frames=(90, 178),
        style=SceneStyle(
            tissue_dark=(130.0, 60.0, 60.0),
            tissue_light=(235.0, 170.0, 160.0),
            vessel=(120.0, 40.0, 45.0),
            n_vessels=3,
            char_spots=7,
            specular=0.4,
        ),
        stats=MotionStats(
            speed_cm_s=(0.5, 1.8),
            idle_s=(0.5, 2.0),
            after_motion=(0.5, 0.3, 0.2),
            p_exit=0.03,
        ),
        tools=(("Maryland Bipolar Forceps",), ("Fenestrated Bipolar Forceps",)),
        tasks=("cauterise tissue at the marked settings",),
    ),
}

_CAO = LeafPreset(
    # 783 episodes of about 67 frames (52,748 frames in the paper), in blocks of 20
    stratum="cao_resection",
    paper_episodes=783,
    frames=(45, 90),
    hfov_deg=70.0,
    style=SceneStyle(
        tissue_dark=(150.0, 70.0, 75.0),
        tissue_light=(240.0, 175.0, 170.0),
        vessel=(150.0, 45.0, 55.0),
        n_vessels=4,
        pattern="rings",
        char_spots=3,
        scene_depth_m=(0.13, 0.19),
    ),
    stats=MotionStats(speed_cm_s=(0.5, 2.0), motion_s=(0.5, 1.5), idle_s=(0.3, 1.0)),
    workspace=Workspace(depth_m=(0.05, 0.11)),
    tools=(("Maryland Bipolar Forceps", "Large Needle Driver"), ("Cadiere Forceps",)),
    tasks=("resect the airway obstruction",),
    block_size=20,
)

_HAMLYN_WS = Workspace(
    depth_m=(0.24, 0.34),
    u_range=((-0.2, 0.75), (-0.75, 0.2)),
    v_range=(-0.55, 0.7),
    exit_uv=((0.6, -1.6), (-0.6, -1.6)),
    rcm_m=((0.11, -0.2, 0.18), (-0.11, -0.2, 0.18)),
    rcm_jitter_m=0.01,
)


def _hamlyn(stratum: str, n: int, task: str, *, fps: float = 30.0) -> LeafPreset:
    # 1,019 episodes of about 540 frames (552,753 frames in the paper)
    return LeafPreset(
        stratum=stratum,
        paper_episodes=n,
        frames=(360, 720),
        fps=fps,
        layout="hamlyn",
        hfov_deg=69.0,
        style=SceneStyle(
            tissue_dark=(150.0, 120.0, 115.0),
            tissue_light=(225.0, 200.0, 190.0),
            vessel=(170.0, 80.0, 80.0),
            n_vessels=2,
            pattern="pad",
            specular=0.15,
            scene_depth_m=(0.38, 0.46),
            light_drift=0.04,
            vignette=1.4,
            shaft_rgb=(45.0, 45.0, 50.0),
        ),
        stats=MotionStats(speed_cm_s=(0.8, 3.0), motion_s=(0.8, 3.0), p_exit=0.04),
        workspace=_HAMLYN_WS,
        tools=(("Large Needle Driver",), ("Large Needle Driver", "Prograsp Forceps")),
        tasks=(task,),
        external_camera=True,
    )


_HAMLYN: dict[str, LeafPreset] = {
    "knot_tying": _hamlyn("knot_tying", 146, "tie a surgical knot"),
    "needle_grasp_and_handover": _hamlyn(
        "needle_grasp_and_handover", 146, "grasp the needle and hand it over"
    ),
    "peg_transfer": _hamlyn("peg_transfer", 146, "transfer the pegs"),
    "suturing_1": _hamlyn("suturing_1", 146, "suture the pad"),
    "suturing_2": _hamlyn("suturing_2", 145, "suture the pad"),
    "tissue_lifting": _hamlyn("tissue_lifting", 145, "lift the tissue", fps=15.0),
    "tissue_retraction": _hamlyn("tissue_retraction", 145, "retract the tissue"),
}

_PRESETS: dict[str, dict[str, LeafPreset]] = {
    "main": _MAIN,
    "cao": {"cao_resection": _CAO},
    "hamlyn": _HAMLYN,
}


def cohort_preset(name: str) -> CohortPreset:
    """The synthetic preset of cohort ``name``, with leaf paths from the cohort registry.

    Raises:
        FormatError: ``name`` is not one of :data:`COHORT_NAMES`, or the registry's leaves do
            not match the presets (a stratum without a preset).
    """
    from openh_kin.cohorts import get_cohort

    if name not in _PRESETS:
        raise FormatError(
            f"cohort {name!r} has no synthetic preset; choose one of {', '.join(COHORT_NAMES)}"
        )
    cohort = get_cohort(name)
    presets = _PRESETS[name]
    leaves = []
    for spec in cohort.leaves:
        preset = presets.get(spec.stratum)
        if preset is None:
            raise FormatError(
                f"cohort {name!r} leaf {spec.path} has stratum {spec.stratum!r} without a "
                f"synthetic preset (known: {sorted(presets)})"
            )
        key = spec.camera_key or cohort.camera_key
        if key is None:
            raise FormatError(f"cohort {name!r} leaf {spec.path} names no camera key")
        if cohort.block_size is not None:  # the registry's grouping wins
            preset = replace(preset, block_size=cohort.block_size)
        leaves.append((spec.path, key, preset))
    return CohortPreset(name, tuple(leaves))
