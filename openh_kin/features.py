"""Frozen backbone patch features of every video frame, projected to 128 dimensions.

This is the library behind ``openh-kin features`` (the paper's Method, "Global and local
appearance features": frozen DINOv3 ViT-L/16 features and a fixed Gaussian projection to 128
dimensions). For each episode of a cohort the video is decoded once, in order
(:class:`openh_kin.io.video.VideoReader`'s sequential iterator), frames go in batches through a
frozen backbone that returns a patch grid ``(N, h, w, D)``, and the grid is multiplied by the
fixed projection ``P`` (``D x 128``) and stored as float16 ``(T, h, w, 128)`` in a
:class:`~openh_kin.io.array_stores.FeatureStore`.

Backbones (:func:`make_backbone`):

* ``dinov3``: ``transformers.DINOv3ViTModel`` (optional extra ``vision``), frames resized to
  ``image_size`` (a multiple of the patch size, default ``(224, 400)``: 14 x 25 patches of 16
  pixels), rescaled to ``[0, 1]`` and normalised with the ImageNet mean and standard deviation
  (or the weights' ``preprocessor_config.json``); the patch tokens of the last hidden state
  (after the class and register tokens) form the grid. On CUDA the backbone runs in bfloat16.
* ``pixels``: weight-free. Frames are resized to ``image_size`` (default ``(72, 128)``), each
  channel normalised with the same ImageNet statistics, and every ``patch x patch`` block
  (default 8) flattened to a ``3 * patch**2`` vector in (row, column, channel) order, so the
  grid is ``(H / patch, W / patch)`` and ``D = 3 * patch**2``. It makes the whole visual path
  run on CPU and on synthetic data without weights.

The projection is ``P = R / sqrt(128)`` with ``R`` standard normal from
``numpy.random.default_rng(projection_seed)`` of shape ``(D, 128)`` (float64, cast once), so
a seed gives the same projection on every machine and norms are preserved in expectation.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray

from openh_kin.errors import ArgumentError, DatasetNotFoundError, FormatError, OutputExistsError
from openh_kin.io.array_stores import FeatureStore, FeatureStoreWriter, keys_digest

__all__ = [
    "BACKBONES",
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "PROJECTION_DIM",
    "DINOv3Backbone",
    "FrozenBackbone",
    "PixelsBackbone",
    "extract_episode",
    "extract_features",
    "gaussian_projection",
    "make_backbone",
    "merge_feature_stores",
    "parse_shard",
]

BACKBONES: tuple[str, ...] = ("dinov3", "pixels")
"""Backbone names of ``openh-kin features --backbone``."""

PROJECTION_DIM = 128
"""Channels after the fixed Gaussian projection."""

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

DEFAULT_IMAGE_SIZE: dict[str, tuple[int, int]] = {"dinov3": (224, 400), "pixels": (72, 128)}
"""``(H, W)`` pixels fed to each backbone unless ``image_size`` is given."""


def gaussian_projection(dim_in: int, seed: int, dim_out: int = PROJECTION_DIM) -> torch.Tensor:
    """The fixed projection ``(dim_in, dim_out)`` float32: ``N(0, 1) / sqrt(dim_out)``.

    Drawn in float64 by ``numpy.random.default_rng(seed)``, so it is the same everywhere.
    """
    r = np.random.default_rng(int(seed)).standard_normal((int(dim_in), int(dim_out)))
    return torch.from_numpy((r / np.sqrt(dim_out)).astype(np.float32))


class FrozenBackbone(torch.nn.Module):
    """A frozen backbone: ``uint8 frames (N, H0, W0, 3) -> patch grid (N, h, w, D)``.

    Parameters never require gradients and :meth:`forward` runs under ``torch.no_grad``; the
    module stays in ``eval`` mode. Subclasses implement :meth:`grid_features` on preprocessed
    ``(N, 3, H, W)`` float images.

    Attributes:
        name: Backbone name (``BACKBONES``).
        image_size: ``(H, W)`` pixels after resizing.
        patch_size: Pixels per patch side.
        dim: ``D``, channels of the grid.
    """

    name = ""
    mean: torch.Tensor
    std: torch.Tensor

    def __init__(self, image_size: tuple[int, int], patch_size: int, dim: int) -> None:
        super().__init__()
        h, w = (int(v) for v in image_size)
        if h <= 0 or w <= 0 or h % patch_size or w % patch_size:
            raise ArgumentError(
                f"image size {h}x{w} must be positive multiples of the patch size {patch_size} "
                f"(e.g. --image-size {patch_size * max(1, h // patch_size)}x"
                f"{patch_size * max(1, w // patch_size)})"
            )
        self.image_size = (h, w)
        self.patch_size = int(patch_size)
        self.dim = int(dim)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1))

    @property
    def grid(self) -> tuple[int, int]:
        """``(h, w)`` patches."""
        return self.image_size[0] // self.patch_size, self.image_size[1] // self.patch_size

    def freeze(self) -> FrozenBackbone:
        """Stop gradients to every parameter and switch to ``eval``."""
        for p in self.parameters():
            p.requires_grad_(False)
        self.eval()
        return self

    def train(self, mode: bool = True) -> FrozenBackbone:
        """Always ``eval``: a frozen backbone has no training mode (dropout stays off)."""
        return super().train(False)

    def preprocess(self, frames: torch.Tensor) -> torch.Tensor:
        """``uint8 (N, H0, W0, 3)`` -> normalised float ``(N, 3, H, W)`` on the module's device."""
        x = frames.to(self.mean.device).permute(0, 3, 1, 2).float() / 255.0
        if tuple(x.shape[-2:]) != self.image_size:
            x = torch.nn.functional.interpolate(
                x, size=self.image_size, mode="bilinear", antialias=True, align_corners=False
            )
        return (x - self.mean) / self.std

    def grid_features(self, images: torch.Tensor) -> torch.Tensor:
        """Preprocessed ``(N, 3, H, W)`` -> ``(N, h, w, D)``."""
        raise NotImplementedError

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        """``uint8 (N, H0, W0, 3)`` RGB frames -> ``(N, h, w, D)`` float32 patch features."""
        with torch.no_grad():
            return self.grid_features(self.preprocess(frames)).float()

    def parameters_record(self) -> dict[str, Any]:
        """Provenance of the backbone (weights id and hash)."""
        return {"weights_id": None, "weights_hash": None}


class PixelsBackbone(FrozenBackbone):
    """Weight-free backbone: normalised colour patches, ``D = 3 * patch_size**2``."""

    name = "pixels"

    def __init__(self, image_size: tuple[int, int] | None = None, patch_size: int = 8) -> None:
        p = int(patch_size)
        if p < 1:
            raise ArgumentError(f"pixels patch size {patch_size} must be >= 1")
        super().__init__(image_size or DEFAULT_IMAGE_SIZE["pixels"], p, 3 * p * p)

    def grid_features(self, images: torch.Tensor) -> torch.Tensor:
        """Preprocessed ``(N, 3, H, W)`` -> ``(N, h, w, 3 * patch**2)`` flattened patches."""
        n, c, hh, ww = images.shape
        p = self.patch_size
        x = images.reshape(n, c, hh // p, p, ww // p, p)
        # (N, h, w, p_row, p_col, C): row, column, channel order inside a patch
        return x.permute(0, 2, 4, 3, 5, 1).reshape(n, hh // p, ww // p, p * p * c)


def _state_hash(module: torch.nn.Module) -> str:
    h = hashlib.sha256()
    for name, t in sorted(module.state_dict().items()):
        h.update(name.encode() + b"\0" + str(tuple(t.shape)).encode() + str(t.dtype).encode())
        h.update(t.detach().to("cpu").contiguous().view(torch.uint8).numpy().tobytes())
    return "sha256:" + h.hexdigest()


class DINOv3Backbone(FrozenBackbone):
    """``transformers.DINOv3ViTModel`` patch tokens of the last hidden state.

    Args:
        model: A ``DINOv3ViTModel`` (e.g. a randomly initialised tiny config in tests).
        image_size: ``(H, W)``, multiples of the model's patch size.
        weights_id: Name recorded in the store (folder or hub id the model came from).
        mean, std: Normalisation (default ImageNet).
    """

    name = "dinov3"

    def __init__(
        self,
        model: Any,
        image_size: tuple[int, int] | None = None,
        *,
        weights_id: str | None = None,
        mean: Sequence[float] | None = None,
        std: Sequence[float] | None = None,
    ) -> None:
        cfg = model.config
        super().__init__(
            image_size or DEFAULT_IMAGE_SIZE["dinov3"], int(cfg.patch_size), int(cfg.hidden_size)
        )
        self.model = model
        self.skip = 1 + int(getattr(cfg, "num_register_tokens", 0) or 0)
        if mean is not None:
            self.mean.copy_(torch.tensor([float(v) for v in mean]).view(1, 3, 1, 1))
        if std is not None:
            self.std.copy_(torch.tensor([float(v) for v in std]).view(1, 3, 1, 1))
        self.weights_id = weights_id
        self._hash: str | None = None

    def grid_features(self, images: torch.Tensor) -> torch.Tensor:
        """Preprocessed ``(N, 3, H, W)`` -> ``(N, h, w, hidden_size)`` patch tokens."""
        dtype = next(self.model.parameters()).dtype
        out = self.model(pixel_values=images.to(dtype)).last_hidden_state
        h, w = self.grid
        tokens = out[:, self.skip :, :]
        if tokens.shape[1] != h * w:
            raise FormatError(
                f"DINOv3 returned {tokens.shape[1]} patch tokens for a {h}x{w} grid; the "
                "model's register-token count disagrees with its config"
            )
        grid: torch.Tensor = tokens.reshape(images.shape[0], h, w, -1)
        return grid

    def parameters_record(self) -> dict[str, Any]:
        """``weights_id`` and the sha256 of the model's state dict (``weights_hash``)."""
        if self._hash is None:
            self._hash = _state_hash(self.model)
        return {"weights_id": self.weights_id, "weights_hash": self._hash}


def _load_dinov3(
    weights: str | None, device: str, dtype: torch.dtype
) -> tuple[Any, dict[str, Any]]:
    from openh_kin.perception._hf import preprocessor_config, transformers_class

    cls = transformers_class("DINOv3ViTModel", "the dinov3 backbone (openh-kin features)")
    if weights is None:
        raise ArgumentError(
            "the dinov3 backbone needs --weights: a local folder or a hub id such as "
            "facebook/dinov3-vitl16-pretrain-lvd1689m (or --backbone pixels without weights)"
        )
    p = Path(weights).expanduser()
    if (weights.startswith((".", "/", "~")) or p.exists()) and not p.is_dir():
        raise DatasetNotFoundError(f"DINOv3 weights folder {p} does not exist")
    model = cls.from_pretrained(weights, dtype=dtype)
    return model, preprocessor_config(weights)


def make_backbone(
    name: str,
    *,
    weights: str | None = None,
    model: Any = None,
    image_size: tuple[int, int] | None = None,
    patch_size: int = 8,
    device: str = "cpu",
    dtype: torch.dtype | None = None,
) -> FrozenBackbone:
    """A frozen backbone on ``device``.

    Args:
        name: ``"dinov3"`` or ``"pixels"``.
        weights: DINOv3 weights folder or hub id.
        model: A ready ``DINOv3ViTModel`` instead of ``weights`` (tests: tiny random config).
        image_size: ``(H, W)`` fed to the backbone (default per backbone, module docstring).
        patch_size: Patch side of ``pixels``.
        device: Torch device.
        dtype: Compute dtype of ``dinov3`` (default bfloat16 on CUDA, float32 elsewhere).

    Raises:
        ArgumentError: unknown name, bad size, ``dinov3`` without weights or model.
        MissingDependencyError: ``dinov3`` without ``transformers`` (extra ``vision``).
    """
    if name not in BACKBONES:
        raise ArgumentError(f"backbone {name!r} is not one of {list(BACKBONES)}")
    if name == "pixels":
        if weights is not None or model is not None:
            raise ArgumentError("the pixels backbone has no weights; leave --weights out")
        return PixelsBackbone(image_size, patch_size).to(device).freeze()
    if dtype is None:
        dtype = torch.bfloat16 if str(device).startswith("cuda") else torch.float32
    prep: dict[str, Any] = {}
    if model is None:
        model, prep = _load_dinov3(weights, device, dtype)
        wid = weights
    else:
        from openh_kin.perception._hf import transformers_class

        transformers_class("DINOv3ViTModel", "the dinov3 backbone (openh-kin features)")
        wid = weights or f"<{type(model).__name__} object>"
        model = model.to(dtype)
    # the image size is ours (default 224x400 keeps a 16:9 frame's aspect), not the
    # processor's square crop; only its normalisation constants are used
    bb = DINOv3Backbone(
        model, image_size, weights_id=wid, mean=prep.get("image_mean"), std=prep.get("image_std")
    )
    return bb.to(device).freeze()


@dataclass(frozen=True)
class _Episode:
    key: str
    leaf_dir: Path
    episode_index: int
    camera_key: str | None


def parse_shard(text: str | tuple[int, int] | None) -> tuple[int, int] | None:
    """``"i/n"`` or ``(i, n)`` -> ``(i, n)`` with ``0 <= i < n``; ``None`` stays ``None``."""
    if text is None:
        return None
    try:
        if isinstance(text, str):
            a, b = text.split("/")
            i, n = int(a), int(b)
        else:
            i, n = int(text[0]), int(text[1])
    except (ValueError, TypeError, IndexError):
        raise ArgumentError(f"shard {text!r} is not 'i/n' (e.g. --shard 0/4)") from None
    if n < 1 or not 0 <= i < n:
        raise ArgumentError(f"shard {i}/{n}: need 0 <= i < n (e.g. --shard 0/4)")
    return i, n


def _batches(video: Any, n: int, size: int) -> Iterator[NDArray[np.uint8]]:
    it = iter(video)
    for start in range(0, n, size):
        yield np.stack([next(it) for _ in range(min(size, n - start))])


def extract_episode(
    video: Any,
    backbone: FrozenBackbone,
    projection: torch.Tensor,
    *,
    batch_size: int = 16,
) -> NDArray[np.float16]:
    """Projected features ``(T, h, w, 128)`` float16 of one episode's frames.

    Args:
        video: A :class:`~openh_kin.io.video.VideoReader` (decoded once, in order) or any
            sized iterable of ``(H, W, 3)`` uint8 frames.
        backbone: A frozen backbone.
        projection: ``(D, 128)`` (:func:`gaussian_projection`).
        batch_size: Frames per backbone call.
    """
    n = len(video)
    h, w = backbone.grid
    out = np.empty((n, h, w, projection.shape[1]), np.float16)
    proj = projection.to(backbone.mean.device)
    t = 0
    for batch in _batches(video, n, max(1, int(batch_size))):
        grid = backbone(torch.from_numpy(batch))
        with torch.no_grad():
            z = grid @ proj
        out[t : t + len(batch)] = z.to("cpu", torch.float32).numpy().astype(np.float16)
        t += len(batch)
    return out


def _shard_target(out: Path, shard: tuple[int, int] | None) -> Path:
    if shard is None:
        return out
    from openh_kin.perception.pipeline import shard_path

    return shard_path(out, *shard)


def _torchrun_shard() -> tuple[int, int] | None:
    from openh_kin.perception.pipeline import shard_from_env

    return shard_from_env()


def _device_for_rank(device: str) -> str:
    if device == "cuda" and "LOCAL_RANK" in os.environ:
        return f"cuda:{int(os.environ['LOCAL_RANK'])}"
    return device


def extract_features(
    root: str | os.PathLike[str],
    cohort: str,
    out: str | os.PathLike[str],
    *,
    backbone: str = "pixels",
    weights: str | None = None,
    model: Any = None,
    image_size: tuple[int, int] | None = None,
    patch_size: int = 8,
    projection_seed: int = 0,
    batch_size: int = 16,
    device: str = "cpu",
    dtype: torch.dtype | None = None,
    shard: tuple[int, int] | str | None = None,
    force: bool = False,
    resume: bool = True,
    progress: bool = True,
    keys: Sequence[str] | None = None,
) -> Path:
    """Write the feature store of a cohort (or of one shard of it).

    Args:
        root: Open-H root (or a synthetic root).
        cohort: Cohort name in the registry.
        out: Store path; a shard writes ``<stem>.shard-III-of-NNN.h5`` next to it (merge them
            with :func:`merge_feature_stores`).
        backbone: ``"dinov3"`` or ``"pixels"`` (module docstring).
        weights: DINOv3 weights (folder or hub id).
        model: A ready ``DINOv3ViTModel`` instead of ``weights``.
        image_size: ``(H, W)`` pixels fed to the backbone.
        patch_size: Patch side of ``pixels``.
        projection_seed: Seed of the fixed Gaussian projection.
        batch_size: Frames per backbone call.
        device: Torch device (``cuda`` is ``cuda:$LOCAL_RANK`` under ``torchrun``).
        dtype: Backbone compute dtype (default bfloat16 on CUDA, float32 on CPU).
        shard: ``(i, n)`` or ``"i/n"``: episodes ``i, i + n, ...`` of the key-sorted cohort;
            default one shard per rank under ``torchrun``.
        force: Start over.
        resume: Continue an existing store (default): complete episodes are skipped.
        progress: Progress bar on stderr.
        keys: Only these episodes (default the whole cohort).

    Returns:
        The path written.

    Raises:
        ArgumentError, OutputExistsError, MissingDependencyError, DatasetNotFoundError,
        FormatError, VideoError: see the messages (they name the file and episode).
    """
    from tqdm import tqdm

    from openh_kin.io.lerobot import LeafReader
    from openh_kin.perception.pipeline import cohort_episodes

    sh = parse_shard(shard) if shard is not None else _torchrun_shard()
    dev = _device_for_rank(device)
    bb = make_backbone(
        backbone,
        weights=weights,
        model=model,
        image_size=image_size,
        patch_size=patch_size,
        device=dev,
        dtype=dtype,
    )
    proj = gaussian_projection(bb.dim, projection_seed)
    eps, leaf_hashes = cohort_episodes(root, cohort)
    if keys is not None:
        wanted = set(keys)
        unknown = sorted(wanted - {e.key for e in eps})
        if unknown:
            raise ArgumentError(f"episodes {unknown[:3]} are not in cohort {cohort!r} under {root}")
        eps = [e for e in eps if e.key in wanted]
    all_keys = [e.key for e in eps]
    mine = eps[sh[0] :: sh[1]] if sh is not None else eps
    compute_dtype = "float32"
    if isinstance(bb, DINOv3Backbone):
        compute_dtype = str(next(bb.model.parameters()).dtype).replace("torch.", "")
    parameters: dict[str, Any] = {
        "cohort": cohort,
        "backbone": bb.name,
        **bb.parameters_record(),
        "projection_seed": int(projection_seed),
        "projection_dim": PROJECTION_DIM,
        "image_size": list(bb.image_size),
        "patch_size": bb.patch_size,
        "grid": list(bb.grid),
        "backbone_dim": bb.dim,
        "compute_dtype": compute_dtype,
        "shard": list(sh) if sh is not None else None,
    }
    inputs: dict[str, Any] = {
        "leaves": leaf_hashes,
        "episodes": {"n": len(all_keys), "sha256": keys_digest(all_keys)},
        "shard_episodes": {"n": len(mine), "sha256": keys_digest([e.key for e in mine])},
    }
    target = _shard_target(Path(out), sh)
    if target.exists() and not (force or resume):
        raise OutputExistsError(f"{target} already exists; pass --force to overwrite it")
    writer = FeatureStoreWriter(
        target, parameters=parameters, inputs=inputs, force=force, resume=resume and not force
    )
    try:
        todo = [e for e in mine if e.key not in writer.done]
        readers: dict[Path, Any] = {}
        bar = tqdm(todo, desc=f"features {cohort}", unit="ep", disable=None if progress else True)
        for ep in bar:
            if ep.leaf_dir not in readers:
                readers.clear()
                readers[ep.leaf_dir] = LeafReader(ep.leaf_dir)
            video = readers[ep.leaf_dir].open_video(ep.episode_index, ep.camera_key)
            try:
                feats = extract_episode(video, bb, proj, batch_size=batch_size)
                h0, w0 = video.shape[:2]
            finally:
                video.close()
            writer.add_episode(
                ep.key,
                {"features": feats},
                {"camera_key": ep.camera_key or "", "width": int(w0), "height": int(h0)},
            )
    finally:
        writer.close()
    return target


def merge_feature_stores(
    shards: Sequence[str | os.PathLike[str]],
    out: str | os.PathLike[str],
    *,
    force: bool = False,
    progress: bool = True,
) -> Path:
    """Join shard stores into one; they must cover the cohort exactly once.

    Checks: equal parameters apart from ``shard``; one cohort episode list; shards
    ``0..n-1`` of one ``n`` each exactly once; each shard complete (its assigned episodes,
    no more, no fewer).

    Raises:
        FormatError: the shards do not fit together (the message names the shard).
        OutputExistsError: ``out`` exists and ``force`` is false.
    """
    from tqdm import tqdm

    if not shards:
        raise ArgumentError("merge needs at least one shard store")
    stores = [FeatureStore(p) for p in shards]
    ref = stores[0]
    ref_params = {k: v for k, v in ref.parameters.items() if k != "shard"}
    ref_eps = ref.attrs["inputs"].get("episodes")
    by_index: dict[int, FeatureStore] = {}
    count: int | None = None
    owner: dict[str, FeatureStore] = {}
    for s in stores:
        sh = s.parameters.get("shard")
        if not (isinstance(sh, list) and len(sh) == 2):
            raise FormatError(f"{s.path}: not a shard store (parameters.shard is {sh!r})")
        i, n = int(sh[0]), int(sh[1])
        count = n if count is None else count
        if n != count:
            raise FormatError(f"{s.path}: shard {i}/{n} but {ref.path} is of {count} shards")
        if i in by_index:
            raise FormatError(f"{s.path} and {by_index[i].path} are both shard {i}/{n}")
        by_index[i] = s
        if {k: v for k, v in s.parameters.items() if k != "shard"} != ref_params:
            raise FormatError(f"{s.path}: parameters differ from {ref.path}'s; shards must match")
        if s.attrs["inputs"].get("episodes") != ref_eps:
            raise FormatError(f"{s.path}: its cohort episode list differs from {ref.path}'s")
        want = s.attrs["inputs"].get("shard_episodes", {})
        ks = s.keys()
        if len(ks) != want.get("n") or keys_digest(ks) != want.get("sha256"):
            raise FormatError(
                f"{s.path}: shard {i}/{n} holds {len(ks)} complete episodes, expected "
                f"{want.get('n')}; finish it by re-running `openh-kin features --shard {i}/{n}`"
            )
        for k in ks:
            if k in owner:
                raise FormatError(f"episode {k} is in both {owner[k].path} and {s.path}")
            owner[k] = s
    assert count is not None
    absent = sorted(set(range(count)) - set(by_index))
    if absent:
        raise FormatError(f"shards {absent} of {count} are missing (have {sorted(by_index)})")
    all_keys = sorted(owner)
    if ref_eps is None or keys_digest(all_keys) != ref_eps.get("sha256"):
        raise FormatError(
            f"the shards hold {len(all_keys)} episodes but the cohort list has "
            f"{None if ref_eps is None else ref_eps.get('n')}"
        )
    target = Path(out)
    if target.exists() and not force:
        raise OutputExistsError(f"{target} already exists; pass --force to overwrite it")
    inputs = {k: v for k, v in ref.attrs["inputs"].items() if k != "shard_episodes"}
    inputs["shard_episodes"] = {"n": len(all_keys), "sha256": keys_digest(all_keys)}
    with FeatureStoreWriter(
        target, parameters={**ref_params, "shard": None}, inputs=inputs, force=force
    ) as w:
        for k in tqdm(all_keys, desc="merge", unit="ep", disable=None if progress else True):
            s = owner[k]
            attrs = {a: v for a, v in s.episode_attrs(k).items() if a not in ("frames", "complete")}
            w.add_episode(k, s.episode(k), attrs)
    for s in stores:
        s.close()
    return target
