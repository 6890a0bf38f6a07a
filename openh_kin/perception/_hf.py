"""Loading SAM 3 and Depth Anything through ``transformers`` (optional extra ``vision``).

Only this module imports ``transformers``; a missing package (or a version without the model
class) raises :class:`~openh_kin.errors.MissingDependencyError`. Preprocessing settings are read
from the weights' ``preprocessor_config.json`` as plain JSON, so the image processors (which
import ``torchvision``) are not needed.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from openh_kin.errors import DatasetNotFoundError, MissingDependencyError

__all__ = ["load_depth_anything", "load_sam3", "preprocessor_config", "transformers_class"]


def transformers_class(name: str, purpose: str) -> Any:
    """``transformers.<name>``, or :class:`MissingDependencyError` naming the extra."""
    try:
        import transformers
    except ImportError:
        raise MissingDependencyError.for_extra("transformers", "vision", purpose) from None
    cls = getattr(transformers, name, None)
    if cls is None:
        raise MissingDependencyError(
            f"{purpose} needs transformers.{name}, which transformers "
            f"{getattr(transformers, '__version__', '?')} does not have; install a newer "
            "one: pip install -U 'openh-kin[vision]'"
        )
    return cls


def preprocessor_config(weights: str | None) -> dict[str, Any]:
    """``preprocessor_config.json`` of ``weights`` (local folder or hub id), or ``{}``.

    Keys returned when present: ``size`` (an int: the height of a ``{"height", "width"}``
    size, or ``shortest_edge``), ``image_mean``, ``image_std``, ``rescale_factor``,
    ``ensure_multiple_of``, ``keep_aspect_ratio``.
    """
    if weights is None:
        return {}
    local = Path(weights).expanduser()
    path: Path | None = None
    if local.is_dir():
        p = local / "preprocessor_config.json"
        path = p if p.is_file() else None
    else:
        try:
            from transformers.utils.hub import cached_file

            found = cached_file(weights, "preprocessor_config.json")
            path = Path(found) if found else None
        except Exception:  # no network, no file: fall back to the defaults
            path = None
    if path is None:
        return {}
    raw = json.loads(path.read_text(encoding="utf-8"))
    out: dict[str, Any] = {}
    size = raw.get("size")
    if isinstance(size, dict):
        out["size"] = int(size.get("height") or size.get("shortest_edge") or 0) or None
    elif isinstance(size, int):
        out["size"] = size
    for k in ("image_mean", "image_std", "rescale_factor", "ensure_multiple_of"):
        if k in raw:
            out[k] = raw[k]
    if "keep_aspect_ratio" in raw:
        out["keep_aspect_ratio"] = bool(raw["keep_aspect_ratio"])
    return {k: v for k, v in out.items() if v is not None}


def _check_local(weights: str) -> None:
    p = Path(weights).expanduser()
    looks_local = weights.startswith((".", "/", "~")) or p.exists()
    if looks_local and not p.is_dir():
        raise DatasetNotFoundError(f"model weights folder {p} does not exist")


def load_sam3(
    weights: str | None, model: Any, tokenizer: Any, device: str
) -> tuple[Any, Any, dict[str, Any]]:
    """``(Sam3Model, tokenizer, preprocessor settings)`` from ``weights`` or given objects."""
    cls = transformers_class("Sam3Model", "the sam3 segmenter")
    if model is None:
        if weights is None:
            raise DatasetNotFoundError("the sam3 segmenter needs weights (folder or hub id)")
        _check_local(weights)
        model = cls.from_pretrained(weights)
    if tokenizer is None:
        auto = transformers_class("AutoTokenizer", "the sam3 segmenter")
        if weights is None:
            raise DatasetNotFoundError("the sam3 segmenter needs a tokenizer or weights")
        tokenizer = auto.from_pretrained(weights)
    model = model.to(device).eval()
    return model, tokenizer, preprocessor_config(weights)


def load_depth_anything(weights: str | None, model: Any, device: str) -> tuple[Any, dict[str, Any]]:
    """``(DepthAnythingForDepthEstimation, preprocessor settings)``."""
    cls = transformers_class("DepthAnythingForDepthEstimation", "the depth-anything depth source")
    if model is None:
        if weights is None:
            raise DatasetNotFoundError(
                "the depth-anything depth source needs weights (folder or hub id)"
            )
        _check_local(weights)
        model = cls.from_pretrained(weights)
    model = model.to(device).eval()
    return model, preprocessor_config(weights)
