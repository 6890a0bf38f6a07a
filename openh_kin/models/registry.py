"""One registry of the reconstruction models that ``openh-kin train`` / ``predict`` build.

Every model follows one contract: ``forward(x, timestamp_s, pair_mask, pad_mask, quat_v, jaw_v)``
(shapes of :meth:`openh_kin.models.reference.ReferenceNetwork.forward`) returns an object with
``.position`` ``(B, A, T, 3)`` standardised, ``.quat_xyzw`` ``(B, A, T, 4)`` unit and ``.jaw``
``(B, A, T)`` standardised, zeros at padding; the proposed network's output
(:class:`~openh_kin.models.reference.ReferenceOutput`) also carries its heads.

Entries (paper Tables 2 and 3; docs/reference_network.md, "Baselines and ablations"):

* ``"proposed"``: :class:`~openh_kin.models.reference.ReferenceNetwork`, paper defaults;
* ablations, the same network with one :class:`~openh_kin.models.reference.ReferenceConfig`
  flag: ``"uniform_weights"``, ``"no_refinement"``, ``"no_position_refinement"``,
  ``"no_jaw_refinement"``, ``"no_reconstruction"``;
* baselines (:mod:`openh_kin.models.baselines`, direct state loss): ``"direct"``,
  ``"direct_rts"``, ``"transformer"``, ``"gru"``, ``"lstm"``, ``"tcn"``, ``"mstcn"``,
  ``"patchtst"``.

``MODEL_SPECS[name].postprocess`` (also the built model's ``postprocess`` attribute) tells the
trainer what to apply to predictions: ``"rts"`` means constant-velocity RTS smoothing with
parameters selected on the validation groups by :func:`openh_kin.smoothing.select_rts_params`
(the paper's "validation-selected RTS postprocessing" of every regressor but plain direct
regression); ``"none"`` means use the predictions as they are.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any, Literal

from torch import nn

from openh_kin.errors import ArgumentError
from openh_kin.models import baselines as bl
from openh_kin.models.reference import ReferenceConfig, ReferenceNetwork, ReferenceStats

__all__ = ["MODEL_NAMES", "MODEL_SPECS", "ModelSpec", "build_model"]


@dataclass(frozen=True)
class ModelSpec:
    """What one registry entry is.

    Attributes:
        name: Registry name (``--model``).
        kind: ``"proposed"``, ``"ablation"`` (the proposed network with config flags) or
            ``"baseline"`` (direct state regression, :mod:`openh_kin.models.baselines`).
        paper: Row of the paper's tables it reproduces.
        postprocess: ``"rts"`` (validation-selected constant-velocity RTS on the predictions)
            or ``"none"``.
        flags: :class:`ReferenceConfig` fields an ablation sets.
        gap_safe: No output of one recording interval depends on another interval's frames
            (tested); false where attention spans the episode, as in the paper's encoder.
        inference_removal: The paper evaluates it by removing components from the trained
            proposed checkpoint "without refitting" (load the proposed weights into it).
    """

    name: str
    kind: Literal["proposed", "ablation", "baseline"]
    paper: str
    postprocess: Literal["none", "rts"] = "none"
    flags: tuple[tuple[str, bool], ...] = ()
    gap_safe: bool = False
    inference_removal: bool = False


_SPECS = (
    ModelSpec("proposed", "proposed", "Proposed (Tables 2, 3)"),
    ModelSpec(
        "uniform_weights",
        "ablation",
        "Uniform weights (Table 3, training ablation)",
        flags=(("uniform_weights", True),),
    ),
    ModelSpec(
        "no_refinement",
        "ablation",
        "Neither refinement (Table 3, removal at inference)",
        flags=(("position_refinement", False), ("jaw_refinement", False)),
        inference_removal=True,
    ),
    ModelSpec(
        "no_position_refinement",
        "ablation",
        "No position refinement (Table 3, removal at inference)",
        flags=(("position_refinement", False),),
        inference_removal=True,
    ),
    ModelSpec(
        "no_jaw_refinement",
        "ablation",
        "No jaw refinement (Table 3, removal at inference)",
        flags=(("jaw_refinement", False),),
        inference_removal=True,
    ),
    ModelSpec(
        "no_reconstruction",
        "ablation",
        "Without reconstruction (Table 3, removal at inference)",
        flags=(("reconstruction", False),),
        inference_removal=True,
    ),
    ModelSpec("direct", "baseline", "Direct state regression (Tables 2, 3)", gap_safe=True),
    ModelSpec(
        "direct_rts",
        "baseline",
        "Direct regression + RTS (Tables 2, 3)",
        postprocess="rts",
        gap_safe=True,
    ),
    ModelSpec("transformer", "baseline", "Transformer encoder (Tables 2, 3)", postprocess="rts"),
    ModelSpec("gru", "baseline", "GRU, 2 layers (Table 3)", postprocess="rts", gap_safe=True),
    ModelSpec("lstm", "baseline", "LSTM, 2 layers (Table 3)", postprocess="rts", gap_safe=True),
    ModelSpec("tcn", "baseline", "Dilated TCN (Table 3)", postprocess="rts", gap_safe=True),
    ModelSpec("mstcn", "baseline", "MS-TCN (Tables 2, 3)", postprocess="rts", gap_safe=True),
    ModelSpec("patchtst", "baseline", "PatchTST (Tables 2, 3)", postprocess="rts"),
)

MODEL_SPECS: dict[str, ModelSpec] = {s.name: s for s in _SPECS}
"""Registry entries by name."""

MODEL_NAMES: tuple[str, ...] = tuple(MODEL_SPECS)
"""Names ``build_model`` accepts (``--model``)."""

_BASELINES: dict[str, Any] = {
    "direct": bl.DirectRegressor,
    "direct_rts": bl.DirectRegressor,
    "transformer": bl.TransformerRegressor,
    "gru": lambda st, cfg: bl.RecurrentRegressor(st, cfg, "gru"),
    "lstm": lambda st, cfg: bl.RecurrentRegressor(st, cfg, "lstm"),
    "tcn": bl.TCNRegressor,
    "mstcn": bl.MSTCNRegressor,
    "patchtst": bl.PatchTSTRegressor,
}


def _config(cls: Any, name: str, over: dict[str, Any], fixed: dict[str, Any]) -> Any:
    known = {f.name for f in fields(cls)}
    bad = sorted(set(over) - known)
    if bad:
        raise ArgumentError(
            f"model {name!r}: unknown configuration fields {bad}; known: {sorted(known)}"
        )
    clash = sorted(k for k in set(over) & set(fixed) if over[k] != fixed[k])
    if clash:
        raise ArgumentError(
            f"model {name!r} fixes {clash} (that is what the entry is); leave them out of "
            "config_overrides or choose another model"
        )
    kw = {k: tuple(v) if isinstance(v, list) else v for k, v in over.items()}
    return cls(**{**kw, **fixed})


def build_model(
    name: str, stats: ReferenceStats, config_overrides: dict[str, Any] | None = None
) -> nn.Module:
    """The model ``name`` with training statistics ``stats``.

    Args:
        name: One of :data:`MODEL_NAMES`.
        stats: Training statistics.
        config_overrides: Fields to change in the entry's configuration
            (:class:`~openh_kin.models.reference.ReferenceConfig` for the proposed network and
            its ablations, :class:`~openh_kin.models.baselines.BaselineConfig` for the
            baselines), e.g. smaller sizes in tests; lists become tuples (JSON round trips).

    Returns:
        The module, with a ``postprocess`` attribute (``"none"`` or ``"rts"``) and
        ``registry_name``.

    Raises:
        ArgumentError: An unknown name or configuration field, or an override of the flag an
            ablation is defined by.
    """
    spec = MODEL_SPECS.get(name)
    if spec is None:
        raise ArgumentError(f"unknown model {name!r}; choose one of {', '.join(MODEL_NAMES)}")
    over = dict(config_overrides or {})
    model: nn.Module
    if spec.kind == "baseline":
        model = _BASELINES[name](stats, _config(bl.BaselineConfig, name, over, {}))
    else:
        model = ReferenceNetwork(stats, _config(ReferenceConfig, name, over, dict(spec.flags)))
    setattr(model, "postprocess", spec.postprocess)  # noqa: B010 - plain attribute on a Module
    setattr(model, "registry_name", name)  # noqa: B010
    return model
