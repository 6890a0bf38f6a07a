"""The dataset card (``meta/README.md``) of a synthetic leaf, from Open-H's README template.

Open-H's contribution guide requires every leaf to carry ``meta/README.md`` filled from its
dataset README template (v1.0), and its format validator reports a missing card as an error and
warns when the card does not mention ``synchronization``, ``dataset description``, ``collection
procedure``, ``robot`` and ``sensor``. :func:`dataset_card` fills that template's sections (At a
Glance, Dataset Overview, Tasks & Domain, Data Collection Details, Diversity Dimensions,
Equipment & Setup, Action & State Space Representation, Data Synchronization Approach,
Attribution & Contact) from the generator's parameters; :func:`write_dataset_card` writes it
atomically (:mod:`openh_kin.files`).

The card starts with an HTML comment holding the provenance header (schema
``openh_kin.synth.dataset_card``, version, package version, parameters) as sorted JSON, so the
same parameters give byte-identical cards.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from openh_kin.files import Schema, atomic_write_text

__all__ = ["CARD", "card_path", "dataset_card", "read_card_header", "write_dataset_card"]

CARD = Schema("openh_kin.synth.dataset_card", 1)
"""Schema of the provenance header in a synthetic leaf's ``meta/README.md``."""

_HEADER_START = "<!-- openh_kin provenance\n"
_HEADER_END = "\n-->\n"

_JHU_STATE = """observation.state: float32[16], psm1 then psm2, each
  [x, y, z, qx, qy, qz, qw, jaw]
- x, y, z: tool-tip position in the PSM base frame (the camera frame here), metres
- qx, qy, qz, qw: tool orientation as a unit quaternion, scalar last (xyzw)
- jaw: jaw opening angle, radians"""

_HAMLYN_STATE = """observation.state.left_arm_cartesian, observation.state.right_arm_cartesian:
  float32[8] each, [x, y, z, qx, qy, qz, qw, gripper]
- x, y, z: tool-tip position in the arm's base frame, metres
- qx, qy, qz, qw: tool orientation as a unit quaternion, scalar last (xyzw)
- gripper: jaw opening angle, radians (left arm = PSM2, right arm = PSM1)"""


def card_path(leaf_dir: str | os.PathLike[str]) -> Path:
    """Where a leaf's dataset card lives: ``<leaf>/meta/README.md``."""
    return Path(leaf_dir) / "meta" / "README.md"


def _fmt(value: float) -> str:
    return f"{value:g}"


def dataset_card(
    leaf: Mapping[str, Any],
    parameters: Mapping[str, Any],
    *,
    quirks: Sequence[Mapping[str, Any]] = (),
) -> str:
    """The Markdown text of one synthetic leaf's dataset card.

    Args:
        leaf: The leaf's manifest record (``path``, ``stratum``, ``camera_key``, ``layout``,
            ``fps``, ``n_episodes``, ``n_frames``, ``camera`` with ``width``/``height``,
            ``episodes`` with ``tools``, ``task``, ``gaps``, ``offset_frames``).
        parameters: The cohort's :meth:`SynthConfig.to_dict` (seed, codec, gap settings, ...).
        quirks: Manifest quirk records of this leaf (``quirk``, ``detail``).

    Returns:
        The card, starting with the provenance comment and ending with a newline.
    """
    path = str(leaf["path"])
    name = path.rsplit("/", 1)[-1]
    fps = float(leaf["fps"])
    n_eps, n_frames = int(leaf["n_episodes"]), int(leaf["n_frames"])
    cam = leaf.get("camera") or {}
    width, height = int(cam.get("width", 0)), int(cam.get("height", 0))
    episodes: Sequence[Mapping[str, Any]] = leaf.get("episodes") or []
    tasks = sorted({str(e["task"]) for e in episodes})
    tools = sorted({str(t) for e in episodes for t in dict(e.get("tools") or {}).values()})
    n_gap_eps = sum(1 for e in episodes if e.get("gaps"))
    offsets = [float(e["offset_frames"]) for e in episodes]
    hours = n_frames / fps / 3600.0
    layout = str(leaf.get("layout", "jhu"))
    gap_lo, gap_hi = parameters.get("gap_frames") or (0, 0)
    off_lo, off_hi = parameters.get("offset_range") or (0, 0)
    gap_encoding = str(parameters.get("gap_encoding", "timestamp"))
    header = CARD.header(
        parameters={**dict(parameters), "leaf": path},
        inputs={},
    )
    gap_text = (
        "a recording gap shows only as a `timestamp` jump; `frame_index` is always 0..T-1 "
        "(as Open-H's dVRK converter writes)"
        if gap_encoding == "timestamp"
        else "a recording gap shows as a jump of both `frame_index` and `timestamp`"
    )
    lines = [
        _HEADER_START + json.dumps(header, sort_keys=True, indent=1) + _HEADER_END,
        f"# {name} (synthetic) - README",
        "",
        "---",
        "",
        "## 📋 At a Glance",
        "",
        f"Synthetic, rendered dVRK-style demonstrations standing in for the Open-H leaf `{path}` "
        f"(stratum `{leaf.get('stratum', '')}`), made by openh-kin's generator "
        f"(seed {parameters.get('seed')}); not recorded data.",
        "",
        "---",
        "",
        "## 📖 Dataset Overview",
        "",
        "### Dataset description",
        "",
        f"{n_eps} episode{'s' if n_eps != 1 else ''} of two simulated instruments (PSM1, PSM2) "
        f"in a rendered scene, with ground truth for every frame (landmarks, part labels, "
        f"instrument depth, the video-to-kinematics offset) in `synth/ground_truth.h5` beside "
        f"this leaf. Built for testing kinematics and synchronisation methods, not for "
        f"training policies.",
        "",
        "| | |",
        "| :--- | :--- |",
        f"| **Total Trajectories** | {n_eps} |",
        f"| **Total Hours** | {hours:.4f} |",
        "| **Data Type** | `[x] Digital Simulation` |",
        "| **License** | CC BY 4.0 |",
        f"| **Version** | LeRobot {parameters.get('version', 'v2.1')}, openh-kin "
        f"{header['openh_kin_version']} |",
        "",
        "---",
        "",
        "## 🎯 Tasks & Domain",
        "",
        "### Domain",
        "",
        "- [x] **Surgical Robotics**",
        "",
        "### Demonstrated Skills",
        "",
        *[f"- {t}" for t in tasks],
        "",
        "---",
        "",
        "## 🔬 Data Collection Details",
        "",
        "### Collection Method",
        "",
        "- [x] **Programmatic/State-Machine**",
        "",
        "### Collection procedure",
        "",
        "Each episode is cut from a longer simulated trajectory (motion classes: idle, "
        "approach, manipulation, retraction, gripper-only) and rendered frame by frame. "
        f"Episode lengths and tools are drawn per episode; {n_gap_eps} of {n_eps} episodes "
        f"have recording gaps of {gap_lo} to {gap_hi} dropped frames ({gap_text}).",
        "",
        "### Operator Details",
        "",
        "| | Description |",
        "| :--- | :--- |",
        "| **Operator Count** | 0 (generated) |",
        "| **Operator Skill Level** | `[x] N/A` |",
        "| **Collection Period** | N/A (generated) |",
        "",
        "### Recovery Demonstrations",
        "",
        "- [x] **No**",
        "",
        "---",
        "",
        "## 💡 Diversity Dimensions",
        "",
        "- [x] **Spatial Layout** (instrument paths and remote centres of motion per episode "
        "or source block)",
        "- [x] **Task Execution** (motion classes and their durations drawn per episode)",
        "",
        "---",
        "",
        "## 🛠️ Equipment & Setup",
        "",
        "### Robotic Platform(s)",
        "",
        "- **Robot 1:** simulated dVRK PSM1 and PSM2 (`robot_type` `dvrk`)",
        "",
        "### Sensors & Cameras",
        "",
        "| Type | Model/Details |",
        "| :--- | :--- |",
        f"| **Primary Camera** | rendered pinhole camera `{leaf.get('camera_key', '')}`, "
        f"{width}x{height} @ {_fmt(fps)} fps, {parameters.get('codec', '')} |",
        f"| **Other** | tools: {', '.join(tools) if tools else 'none'} |",
        "",
        "---",
        "",
        "## 🎯 Action & State Space Representation",
        "",
        "### Action Space Representation",
        "",
        "- [x] **Absolute Cartesian** (setpoints, leading the measured state by 1-3 frames)",
        "- [x] **Quaternions** (x, y, z, w)",
        "- [x] **Robot Base Frame**",
        "",
        "### State Space Representation",
        "",
        "- [x] **End-Effector Pose** (Cartesian position/orientation)",
        "- [x] **Gripper State**",
        "",
        "```",
        _HAMLYN_STATE if layout == "hamlyn" else _JHU_STATE,
        "```",
        "",
        "---",
        "",
        "## ⏱️ Data Synchronization Approach",
        "",
        "Synchronization is synthetic and known: video frame `t` shows the state recorded "
        "`offset_frames` frame periods later on the recording clock, with `offset_frames` drawn "
        f"per episode from {off_lo} to {off_hi}"
        + (f" (here {_fmt(min(offsets))} to {_fmt(max(offsets))})" if offsets else "")
        + "; the offsets are in `synth/ground_truth.h5` and the cohort manifest.",
        "",
    ]
    if quirks:
        lines += [
            "### Injected defects",
            "",
            *[f"- `{q['quirk']}`: {q.get('detail', '')}" for q in quirks],
            "",
        ]
    lines += [
        "---",
        "",
        "## 👥 Attribution & Contact",
        "",
        "| | |",
        "| :--- | :--- |",
        "| **Dataset Lead** | generated by openh-kin (`openh-kin synth`) |",
        "| **Institution** | N/A |",
        "| **Contact Email** | N/A |",
        "",
    ]
    return "\n".join(lines)


def write_dataset_card(
    leaf_dir: str | os.PathLike[str],
    leaf: Mapping[str, Any],
    parameters: Mapping[str, Any],
    *,
    quirks: Sequence[Mapping[str, Any]] = (),
    force: bool = False,
) -> Path:
    """Write :func:`dataset_card` to ``<leaf_dir>/meta/README.md`` atomically; returns the path.

    Raises:
        OutputExistsError: the card exists and ``force`` is false.
    """
    return atomic_write_text(
        card_path(leaf_dir), dataset_card(leaf, parameters, quirks=quirks), force=force
    )


def read_card_header(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The provenance header of a card written by :func:`write_dataset_card` (schema checked).

    Raises:
        FormatError: no header, a header that is not JSON, or another schema or version.
    """
    from openh_kin.errors import FormatError
    from openh_kin.user_files import read_user_text

    text = read_user_text(Path(path), what="dataset card")
    if not text.startswith(_HEADER_START) or _HEADER_END not in text:
        raise FormatError(f"{path}: no openh_kin provenance comment at the top of the card")
    body = text[len(_HEADER_START) : text.index(_HEADER_END)]
    try:
        header = json.loads(body)
    except json.JSONDecodeError as exc:
        raise FormatError(f"{path}: provenance comment is not JSON ({exc})") from None
    if not isinstance(header, dict):
        raise FormatError(f"{path}: provenance comment is not a JSON object")
    CARD.check(header.get("schema"), header.get("schema_version"), where=str(path))
    return header
