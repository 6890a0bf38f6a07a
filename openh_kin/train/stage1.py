"""Stage 1: train the visual feature network on recorded states, then write the visual store.

The paper's protocol (Method, "Global and local appearance features"; Data, "Training and
evaluation splits"): the network (:class:`~openh_kin.models.visual.VisualFeatureNet`) is fitted
frame by frame on the fold's training groups, the training duration (epochs) is selected on its
validation groups, and the network is refitted from the same seed on training + validation for
the selected duration. Then it is frozen and its per-frame outputs (``x^app``, ``q^v``, ``a^v``
and the centred position estimate) are written for every episode of the cohort to a
:class:`~openh_kin.io.array_stores.VisualStore` (schema ``openh_kin.stores.visual`` v1).

Targets come from :class:`~openh_kin.dataset.OpenHKinematics` (released pairing or given
offsets): ``position_norm`` (positions centred within each episode and divided by the training
standard deviation), ``quat_xyzw`` and ``jaw_norm``, on frames whose state is valid. The loss per
arm and frame is ``||p - p_hat||^2 + min(||q - q_hat||^2, ||q + q_hat||^2) +
huber(a - a_hat)`` (normalised squared position, sign-invariant quaternion, jaw Huber, the
paper's "Training objectives"), averaged over valid arm-frames.

Deterministic on CPU for a seed: the initial weights, the frame order of every epoch and the
refit all come from ``seed``.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray

from openh_kin.errors import ArgumentError, FormatError
from openh_kin.io.array_stores import FeatureStore, VisualStoreWriter, keys_digest
from openh_kin.models.visual import VisualConfig, VisualFeatureNet

__all__ = [
    "CHECKPOINT_SCHEMA",
    "FrameSet",
    "Stage1Config",
    "Stage1Result",
    "fit_visual",
    "frame_set",
    "load_checkpoint",
    "predict_episode",
    "stage1_loss",
    "train_stage1",
    "write_visual_store",
]

LR_SCHEDULES = ("constant", "cosine")
"""Learning-rate schedules of :class:`Stage1Config`."""

CHECKPOINT_SCHEMA = "openh_kin.checkpoints.visual"
CHECKPOINT_VERSION = 1


@dataclass(frozen=True)
class Stage1Config:
    """Optimisation settings of stage 1.

    Attributes:
        max_epochs: Epochs tried on the training groups (the duration is selected among
            ``1..max_epochs`` by validation loss).
        batch_size: Frames per step.
        lr: AdamW learning rate.
        weight_decay: AdamW weight decay.
        jaw_delta: Huber threshold of the jaw loss (standardised units).
        seed: Seed of the weights and the frame order.
        network: Sizes of the network.
        group_frames: A batch is made of groups of up to this many frames drawn at random
            from one episode (an episode's frames are split into near-equal groups each
            epoch); the position loss is centred within each group. Validation centres
            within whole episodes.
        center_loss: Centre predicted and target positions within groups in the loss
            (:func:`stage1_loss`); ``False`` gives the per-frame loss on episode-centred
            targets (kept for comparison; it learns no position, see the docs).
        frames_per_episode: Each epoch draws at most this many frames (at random, anew every
            epoch) of each training episode (default 48); ``None`` uses every frame.
            Neighbouring frames are nearly equal, so a subset makes an epoch cheaper at
            little loss.
        orientation_weight: Weight of the sign-invariant quaternion term in the loss (the
            paper names the three terms, not their weights; default 8). The quaternion term is
            ``2 - 2|<q, q^>|``, about ``theta^2 / 4`` for an error of ``theta`` radians, so at
            weight 1 a 60-degree error costs 0.27 next to a position term of order 1 per
            frame; the network then learns orientation last and slowly (docs/features.md).
        position_weight: Weight of the centred position term.
        jaw_weight: Weight of the jaw Huber term.
        scene_swap: During training, the probability that a group's stored grid has its
            episode's mean grid replaced by that of another training episode drawn at random
            (``F + mean(F_other) - mean(F_own)``, means over the episode's frames per cell
            and channel): the part of the grid that is constant within an episode (the
            scene: most of the variance of the ``pixels`` grid) then tells nothing about the
            state, the part that moves with the instruments is kept. A data augmentation
            against memorising the training scenes; 0 = off, default 1 (every group).
        lr_schedule: ``"constant"`` or ``"cosine"`` (the rate falls from ``lr`` as
            ``0.5 (1 + cos(pi s))`` with ``s`` the fraction of ``max_epochs`` done, per step).
            The schedule is over ``max_epochs`` in the selection run and in the refit alike,
            so the refit for the selected duration repeats the selection run's rates.
    """

    max_epochs: int = 30
    batch_size: int = 128
    lr: float = 1e-3
    weight_decay: float = 1e-4
    jaw_delta: float = 1.0
    seed: int = 0
    network: VisualConfig = field(default_factory=VisualConfig)
    group_frames: int = 4
    center_loss: bool = True
    frames_per_episode: int | None = 48
    orientation_weight: float = 8.0
    position_weight: float = 1.0
    jaw_weight: float = 1.0
    scene_swap: float = 1.0
    lr_schedule: str = "constant"

    def to_dict(self) -> dict[str, Any]:
        """Plain values (checkpoints)."""
        d = asdict(self)
        d["network"] = self.network.to_dict()
        return d


@dataclass
class FrameSet:
    """Training frames of several episodes, concatenated (``N`` frames).

    Attributes:
        features: ``(N, h, w, 128)`` float16 grid.
        landmarks: ``(N, 2, 6, 2)`` float32 (NaN where unavailable).
        available: ``(N, 2, 6)`` bool.
        position: ``(N, 2, 3)`` float32 centred, standardised positions.
        quat: ``(N, 2, 4)`` float32 recorded quaternions.
        jaw: ``(N, 2)`` float32 standardised jaw.
        valid: ``(N, 2)`` bool recorded state valid.
        episode: ``(N,)`` int64 index of each frame's episode (``frame_set``: the dataset's
            sample index). The position loss is centred within episodes; ``None`` treats
            every frame as an episode of its own for batching and compares positions
            uncentred (the targets as given).
    """

    features: torch.Tensor
    landmarks: torch.Tensor
    available: torch.Tensor
    position: torch.Tensor
    quat: torch.Tensor
    jaw: torch.Tensor
    valid: torch.Tensor
    episode: torch.Tensor | None = None

    def __len__(self) -> int:
        return int(self.features.shape[0])


def frame_set(ds: Any, features: FeatureStore, *, progress: bool = False) -> FrameSet:
    """The frames of every sample of ``ds`` (an ``OpenHKinematics`` with the landmark store).

    Raises:
        FormatError: an episode the feature store lacks, or one of another length.
        ArgumentError: ``ds`` has no landmark store or no statistics.
    """
    from tqdm import tqdm

    if ds.stats is None:
        raise ArgumentError("stage 1 needs normalised targets: build the dataset with normalize")
    parts: dict[str, list[NDArray[Any]]] = {
        k: []
        for k in ("features", "landmarks", "available", "position", "quat", "jaw", "valid", "ep")
    }
    for i in tqdm(range(len(ds)), desc="frames", disable=None if progress else True):
        s = ds[i]
        if "landmarks" not in s:
            raise ArgumentError("stage 1 needs the landmark store in the dataset's stores")
        key = s["key"]
        if key not in features:
            raise FormatError(
                f"{features.path}: no features for episode {key}; run `openh-kin features` on "
                "the whole cohort"
            )
        rows = s["video_frame"].numpy()
        f = features.episode(key)["features"]
        if rows.size and rows.max() >= f.shape[0]:
            raise FormatError(
                f"{features.path}: episode {key} has {f.shape[0]} frames, the leaf more; the "
                "store was made from another copy of the leaf (rebuild it with --force)"
            )
        parts["features"].append(f[rows])
        parts["landmarks"].append(np.moveaxis(s["landmarks"].numpy(), 0, 1))
        parts["available"].append(np.moveaxis(s["landmarks_available"].numpy(), 0, 1))
        parts["position"].append(np.moveaxis(s["position_norm"].numpy(), 0, 1))
        parts["quat"].append(np.moveaxis(s["quat_xyzw"].numpy(), 0, 1))
        parts["jaw"].append(np.moveaxis(s["jaw_norm"].numpy(), 0, 1))
        parts["valid"].append(np.moveaxis(s["state_valid"].numpy(), 0, 1))
        parts["ep"].append(np.full(rows.shape[0], i, np.int64))
    cat = {k: np.concatenate(v) for k, v in parts.items()}
    valid = cat["valid"] & np.isfinite(cat["position"]).all(-1) & np.isfinite(cat["quat"]).all(-1)
    valid &= np.isfinite(cat["jaw"])
    return FrameSet(
        features=torch.from_numpy(cat["features"]),
        landmarks=torch.from_numpy(cat["landmarks"].astype(np.float32)),
        available=torch.from_numpy(cat["available"]),
        position=torch.from_numpy(np.nan_to_num(cat["position"]).astype(np.float32)),
        quat=torch.from_numpy(np.nan_to_num(cat["quat"]).astype(np.float32)),
        jaw=torch.from_numpy(np.nan_to_num(cat["jaw"]).astype(np.float32)),
        valid=torch.from_numpy(valid),
        episode=torch.from_numpy(cat["ep"]),
    )


def center_by_group(values: torch.Tensor, group: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """``values`` minus their mean over the valid frames of the same group, per arm.

    Args:
        values: ``(*B, A, D)``.
        group: ``(*B)`` integer group ids (e.g. the episode of each frame).
        valid: ``(*B, A)`` bool; invalid frames neither enter the means nor are changed
            meaningfully (their rows are centred with the group mean too).

    Returns:
        ``(*B, A, D)``; a group with no valid frame for an arm keeps its values.
    """
    lead = group.shape
    a, d = values.shape[-2:]
    v = values.reshape(-1, a, d)
    _, inv = torch.unique(group.reshape(-1), return_inverse=True)
    n_groups = int(inv.max()) + 1 if inv.numel() else 0
    w = valid.reshape(-1, a).to(v.dtype)
    sums = torch.zeros((n_groups, a, d), dtype=v.dtype, device=v.device)
    sums = sums.index_add(0, inv, v * w[..., None])
    counts = torch.zeros((n_groups, a), dtype=v.dtype, device=v.device).index_add(0, inv, w)
    means = sums / counts.clamp_min(1.0)[..., None]
    return (v - means[inv]).reshape(*lead, a, d)


def stage1_loss(
    out: Any,
    position: torch.Tensor,
    quat: torch.Tensor,
    jaw: torch.Tensor,
    valid: torch.Tensor,
    jaw_delta: float = 1.0,
    group: torch.Tensor | None = None,
    weights: tuple[float, float, float] = (1.0, 1.0, 1.0),
) -> torch.Tensor:
    """Mean over valid arm-frames of position MSE + sign-invariant quaternion + jaw Huber.

    ``out`` is a :class:`~openh_kin.models.visual.VisualOutput` (or anything with its
    ``position``, ``quat_xyzw`` and ``jaw``); targets ``(*B, 2, ...)``.

    ``group`` ``(*B)`` (integer ids, e.g. the episode of each frame): the predicted and the
    target positions are both centred within each group (per arm, over valid frames) before
    the squared error, so the loss compares the motion within an episode and not its
    unknown offset. Without it the predictions are compared with the targets as given. The
    centring matters: the targets are centred within *episodes*, which no single frame shows,
    so a per-frame loss on them is least for a prediction near zero (the episode mean is
    almost the frame's own position).

    ``weights`` ``(position, orientation, jaw)`` multiply the three terms
    (:class:`Stage1Config`'s ``*_weight``).
    """
    if group is not None:
        pred_p = center_by_group(out.position, group, valid)
        true_p = center_by_group(position, group, valid)
    else:
        pred_p, true_p = out.position, position
    lp = (pred_p - true_p).square().sum(-1)
    lq = torch.minimum(
        (out.quat_xyzw - quat).square().sum(-1), (out.quat_xyzw + quat).square().sum(-1)
    )
    lj = torch.nn.functional.huber_loss(out.jaw, jaw, reduction="none", delta=jaw_delta)
    w = valid.to(lp.dtype)
    wp, wq, wj = (float(x) for x in weights)
    loss: torch.Tensor = ((wp * lp + wq * lq + wj * lj) * w).sum() / w.sum().clamp_min(1.0)
    return loss


def _weights(cfg: Stage1Config) -> tuple[float, float, float]:
    return (cfg.position_weight, cfg.orientation_weight, cfg.jaw_weight)


def _batches(n: int, size: int, gen: torch.Generator | None) -> list[torch.Tensor]:
    order = torch.randperm(n, generator=gen) if gen is not None else torch.arange(n)
    return list(torch.split(order, size))


def group_batches(
    episode: torch.Tensor,
    size: int,
    group_frames: int,
    gen: torch.Generator,
    per_episode: int | None = None,
) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """One epoch of batches ``(frame indices, group ids)`` of about ``size`` frames.

    Each episode's frames are shuffled and split into ``ceil(n / group_frames)`` near-equal
    groups; the groups are shuffled and packed into batches (a batch closes once it holds
    ``size`` frames or more). ``episode`` ``(N,)`` holds each frame's episode index;
    ``per_episode`` keeps at most that many (random) frames of each episode. Deterministic
    in ``gen``.
    """
    n = int(episode.shape[0])
    order = torch.randperm(n, generator=gen)
    ep = episode[order]
    groups: list[torch.Tensor] = []
    for e in torch.unique(ep):
        members = order[ep == e]
        if per_episode is not None:
            members = members[: max(1, per_episode)]
        k = -(-int(members.numel()) // max(1, group_frames))
        groups.extend(torch.tensor_split(members, k))
    batches: list[tuple[torch.Tensor, torch.Tensor]] = []
    cur: list[torch.Tensor] = []
    filled = 0
    for gi in torch.randperm(len(groups), generator=gen).tolist():
        cur.append(groups[gi])
        filled += int(groups[gi].numel())
        if filled >= size:
            batches.append(_pack(cur))
            cur, filled = [], 0
    if cur:
        batches.append(_pack(cur))
    return batches


def _pack(groups: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    ids = [torch.full((int(g.numel()),), i, dtype=torch.int64) for i, g in enumerate(groups)]
    return torch.cat(groups), torch.cat(ids)


def _run(
    net: VisualFeatureNet,
    fs: FrameSet,
    idx: torch.Tensor,
    device: str,
    shift: torch.Tensor | None = None,
) -> Any:
    f = fs.features[idx].to(device, torch.float32)
    if shift is not None:
        f = f + shift.to(device)
    return net(f, fs.landmarks[idx].to(device), fs.available[idx].to(device))


def episode_means(features: torch.Tensor, episode: torch.Tensor) -> torch.Tensor:
    """``(E, h, w, C)`` float32 mean grid of each episode id ``0..E-1`` (``features (N, h, w, C)``).

    Ids without frames get zeros.
    """
    n_ep = int(episode.max()) + 1 if episode.numel() else 0
    sums = torch.zeros((n_ep, *features.shape[1:]), dtype=torch.float32)
    for s in range(0, int(features.shape[0]), 4096):
        sums.index_add_(0, episode[s : s + 4096], features[s : s + 4096].float())
    counts = torch.bincount(episode, minlength=n_ep).clamp_min(1).to(torch.float32)
    return sums / counts[:, None, None, None]


def _scene_shift(
    means: torch.Tensor,
    episode: torch.Tensor,
    group: torch.Tensor,
    p: float,
    gen: torch.Generator,
) -> torch.Tensor:
    """``(n, h, w, C)`` per-frame shifts ``mean(other) - mean(own)`` (``Stage1Config.scene_swap``).

    One draw per group: with probability ``p`` another episode (uniform over the ids with
    a mean, itself excluded where there is another), else no shift.
    """
    _, inv = torch.unique(group, return_inverse=True)
    n_groups = int(inv.max()) + 1
    swap = torch.rand(n_groups, generator=gen) < p
    n_ep = int(means.shape[0])
    other = torch.randint(0, max(1, n_ep - 1), (n_groups,), generator=gen)
    own = torch.zeros(n_groups, dtype=torch.int64).index_copy(0, inv, episode)
    other = torch.where((other >= own) & (n_ep > 1), other + 1, other)  # skip its own
    delta = means[other] - means[own]
    delta = delta * swap[:, None, None, None].to(delta.dtype)
    return delta[inv]


def evaluate_loss(
    net: VisualFeatureNet, fs: FrameSet, cfg: Stage1Config, device: str = "cpu"
) -> float:
    """Mean loss of ``net`` over the valid arm-frames of ``fs``.

    With ``cfg.center_loss`` and episode ids the positions are centred within whole episodes.
    """
    net.eval()
    pos, quat, jaw = [], [], []
    with torch.no_grad():
        for idx in _batches(len(fs), 512, None):
            out = _run(net, fs, idx, device)
            pos.append(out.position)
            quat.append(out.quat_xyzw)
            jaw.append(out.jaw)
        if not pos:
            return float("nan")
        out_all = SimpleNamespace(
            position=torch.cat(pos), quat_xyzw=torch.cat(quat), jaw=torch.cat(jaw)
        )
        group = fs.episode.to(device) if (cfg.center_loss and fs.episode is not None) else None
        loss = stage1_loss(
            out_all,
            fs.position.to(device),
            fs.quat.to(device),
            fs.jaw.to(device),
            fs.valid.to(device),
            cfg.jaw_delta,
            group=group,
            weights=_weights(cfg),
        )
    return float(loss) if bool(fs.valid.any()) else float("nan")


def fit_visual(
    train: FrameSet,
    cfg: Stage1Config,
    *,
    epochs: int | None = None,
    val: FrameSet | None = None,
    device: str = "cpu",
    progress: bool = False,
) -> tuple[VisualFeatureNet, list[float], list[float]]:
    """Fit a fresh network (seeded by ``cfg.seed``) for ``epochs`` (default ``max_epochs``).

    Returns:
        ``(network, training loss per epoch, validation loss per epoch or [])``.
    """
    from tqdm import tqdm

    n_epochs = int(cfg.max_epochs if epochs is None else epochs)
    if n_epochs < 1:
        raise ArgumentError(f"epochs={n_epochs} must be >= 1")
    if len(train) == 0 or not bool(train.valid.any()):
        raise ArgumentError("stage 1 has no valid training frames")
    if not 0.0 <= cfg.scene_swap <= 1.0:
        raise ArgumentError(f"scene_swap={cfg.scene_swap} must be a probability in [0, 1]")
    if cfg.lr_schedule not in LR_SCHEDULES:
        raise ArgumentError(f"lr_schedule={cfg.lr_schedule!r}: use one of {LR_SCHEDULES}")
    weights = _weights(cfg)
    if min(weights) < 0 or max(weights) <= 0:
        raise ArgumentError(
            f"loss weights (position, orientation, jaw)={weights} must be >= 0, one positive"
        )
    torch.manual_seed(cfg.seed)
    net = VisualFeatureNet(cfg.network).to(device)
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    gen = torch.Generator().manual_seed(cfg.seed)
    ep_means = (
        episode_means(train.features, train.episode)
        if cfg.scene_swap > 0 and train.episode is not None
        else None
    )
    train_curve: list[float] = []
    val_curve: list[float] = []
    for epoch in tqdm(
        range(n_epochs), desc="stage 1", unit="epoch", disable=None if progress else True
    ):
        net.train()
        total, weight = 0.0, 0.0
        if train.episode is None:
            batches = [(i, i) for i in _batches(len(train), cfg.batch_size, gen)]
        else:
            batches = group_batches(
                train.episode, cfg.batch_size, cfg.group_frames, gen, cfg.frames_per_episode
            )
        for step, (idx, grp) in enumerate(batches):
            if cfg.lr_schedule == "cosine":
                done = (epoch + step / max(1, len(batches))) / max(1, cfg.max_epochs)
                for pg in opt.param_groups:
                    pg["lr"] = cfg.lr * 0.5 * (1.0 + math.cos(math.pi * min(1.0, done)))
            v = train.valid[idx].to(device)
            if not bool(v.any()):
                continue
            shift = None
            if ep_means is not None and train.episode is not None:
                shift = _scene_shift(ep_means, train.episode[idx], grp, cfg.scene_swap, gen)
            out = _run(net, train, idx, device, shift)
            loss = stage1_loss(
                out,
                train.position[idx].to(device),
                train.quat[idx].to(device),
                train.jaw[idx].to(device),
                v,
                cfg.jaw_delta,
                group=grp.to(device) if (cfg.center_loss and train.episode is not None) else None,
                weights=_weights(cfg),
            )
            opt.zero_grad()
            loss.backward()  # type: ignore[no-untyped-call]
            opt.step()
            w = float(v.sum())
            total += float(loss.detach()) * w
            weight += w
        train_curve.append(total / max(weight, 1.0))
        if val is not None:
            val_curve.append(evaluate_loss(net, val, cfg, device))
    net.eval()
    return net, train_curve, val_curve


def predict_episode(
    net: VisualFeatureNet,
    features: NDArray[Any],
    landmarks: NDArray[Any],
    available: NDArray[Any],
    stats: Any,
    *,
    device: str = "cpu",
    batch_size: int = 512,
) -> dict[str, NDArray[np.float32]]:
    """The visual store arrays of one episode (every video frame).

    Args:
        features: ``(T, h, w, 128)`` feature store grid.
        landmarks: ``(T, 2, 6, 2)`` landmark store coordinates (NaN where unavailable).
        available: ``(T, 2, 6)``.
        net: The trained network.
        stats: The :class:`~openh_kin.dataset.NormStats` the network was trained with.
        device: Torch device of ``net``.
        batch_size: Frames per forward pass.

    Returns:
        ``x_app (T, 2, 128)``, ``quat_xyzw (T, 2, 4)``, ``jaw_rad (T, 2)`` and
        ``position_centered_m (T, 2, 3)`` (metres, minus its mean over the ``T`` frames: the
        centred loss fixes positions only up to a translation per episode), float32.
    """
    net.eval()
    outs: dict[str, list[NDArray[Any]]] = {"x_app": [], "quat_xyzw": [], "jaw": [], "pos": []}
    t = int(features.shape[0])
    with torch.no_grad():
        for s in range(0, t, batch_size):
            o = net(
                torch.from_numpy(np.asarray(features[s : s + batch_size])).to(
                    device, torch.float32
                ),
                torch.from_numpy(np.asarray(landmarks[s : s + batch_size], np.float32)).to(device),
                torch.from_numpy(np.asarray(available[s : s + batch_size], bool)).to(device),
            )
            outs["x_app"].append(o.x_app.cpu().numpy())
            outs["quat_xyzw"].append(o.quat_xyzw.cpu().numpy())
            outs["jaw"].append(o.jaw.cpu().numpy())
            outs["pos"].append(o.position.cpu().numpy())
    cat = {k: np.concatenate(v) if v else np.zeros((0,)) for k, v in outs.items()}
    std = np.asarray(stats.position_std_m, np.float64)
    pos = cat["pos"].reshape(t, 2, 3).astype(np.float64)
    if t:  # the network's positions are defined up to a translation per episode
        pos = pos - pos.mean(axis=0, keepdims=True)
    return {
        "x_app": cat["x_app"].astype(np.float32).reshape(t, 2, -1),
        "quat_xyzw": cat["quat_xyzw"].astype(np.float32).reshape(t, 2, 4),
        "jaw_rad": np.asarray(stats.denormalize_jaw(cat["jaw"].reshape(t, 2)), np.float32),
        "position_centered_m": (pos * std).astype(np.float32),
    }


@dataclass
class Stage1Result:
    """What :func:`train_stage1` did.

    Attributes:
        checkpoint: The checkpoint file.
        store: The visual store.
        selected_epochs: Duration chosen on validation.
        train_curve: Training loss per epoch of the selection run.
        val_curve: Validation loss per epoch of the selection run.
        refit_curve: Training loss per epoch of the train+val refit.
        network: The refitted, frozen network.
        stats: Statistics of the refit (train+val).
        cpu_s: Process CPU seconds (``time.process_time``, all threads) of each phase:
            ``frames`` (reading the train and val frames), ``select`` (the selection
            run, validation included), ``refit_frames``, ``refit`` and ``store``.
    """

    checkpoint: Path
    store: Path
    selected_epochs: int
    train_curve: list[float]
    val_curve: list[float]
    refit_curve: list[float]
    network: VisualFeatureNet
    stats: Any
    cpu_s: dict[str, float] = field(default_factory=dict)


def _save_checkpoint(path: Path, payload: Mapping[str, Any], force: bool) -> None:
    from openh_kin.files import atomic_path

    with atomic_path(path, force=force) as tmp:
        torch.save(dict(payload), tmp)


def load_checkpoint(
    path: str | os.PathLike[str], device: str = "cpu"
) -> tuple[VisualFeatureNet, dict[str, Any]]:
    """``(frozen network, checkpoint dict)`` from a stage-1 checkpoint.

    Raises:
        FormatError: not a stage-1 checkpoint of this version.
    """
    ck = torch.load(Path(path), map_location=device, weights_only=False)
    if not isinstance(ck, dict) or ck.get("schema") != CHECKPOINT_SCHEMA:
        raise FormatError(f"{path}: not an {CHECKPOINT_SCHEMA} checkpoint")
    if int(ck.get("schema_version", -1)) != CHECKPOINT_VERSION:
        raise FormatError(
            f"{path}: checkpoint version {ck.get('schema_version')}, this openh-kin reads "
            f"{CHECKPOINT_VERSION}"
        )
    net_cfg = dict(ck["config"]["network"])
    # checkpoints written before these options behave as they did
    net_cfg.setdefault("orientation_head", "quaternion")
    net_cfg.setdefault("coord_scale", 1.0)
    net = VisualFeatureNet(VisualConfig(**net_cfg)).to(device)
    net.load_state_dict(ck["state_dict"])
    for p in net.parameters():
        p.requires_grad_(False)
    return net.eval(), ck


def write_visual_store(
    net: VisualFeatureNet,
    stats: Any,
    features: FeatureStore,
    landmarks: Any,
    out: str | os.PathLike[str],
    *,
    parameters: Mapping[str, Any],
    inputs: Mapping[str, Any],
    keys: Sequence[str] | None = None,
    device: str = "cpu",
    force: bool = False,
    progress: bool = True,
) -> Path:
    """Write x^app, q^v, a^v and the centred position of every episode (all video frames).

    ``landmarks`` is a :class:`~openh_kin.io.stores.LandmarkStore`; ``keys`` default to every
    episode of the feature store.
    """
    from tqdm import tqdm

    ks = list(keys) if keys is not None else features.keys()
    missing = [k for k in ks if k not in landmarks]
    if missing:
        raise FormatError(
            f"{landmarks.path}: no landmarks for {len(missing)} episodes (e.g. {missing[0]}); "
            "run `openh-kin landmarks` on the whole cohort"
        )
    with VisualStoreWriter(out, parameters=parameters, inputs=inputs, force=force) as w:
        for k in tqdm(ks, desc="visual store", unit="ep", disable=None if progress else True):
            f = features.episode(k)["features"]
            lm = landmarks.episode(k)
            if lm["landmarks"].shape[0] != f.shape[0]:
                raise FormatError(
                    f"episode {k}: {f.shape[0]} feature frames but "
                    f"{lm['landmarks'].shape[0]} landmark frames; the stores come from "
                    "different copies of the leaf"
                )
            w.add_episode(
                k, predict_episode(net, f, lm["landmarks"], lm["available"], stats, device=device)
            )
    return Path(out)


def train_stage1(
    root: str | os.PathLike[str],
    cohort: str,
    fold: int,
    *,
    features: str | os.PathLike[str],
    landmarks: str | os.PathLike[str],
    out_dir: str | os.PathLike[str],
    config: Stage1Config | None = None,
    splits: Any = None,
    offsets: Any = None,
    retained: Any = None,
    device: str = "cpu",
    force: bool = False,
    progress: bool = True,
) -> Stage1Result:
    """Stage 1 of the paper's protocol for one fold; writes ``visual.pt`` and ``visual.h5``.

    1. Fit on the fold's training groups for ``max_epochs``, recording the validation loss
       after each epoch; the selected duration is the epoch of least validation loss.
    2. Refit from the same seed on training + validation (statistics of train + val) for that
       duration.
    3. Save the checkpoint (config, fold, cohort, splits checksum, statistics, curves, store
       provenance) to ``out_dir/visual.pt`` and write ``out_dir/visual.h5`` for every episode
       of the cohort.

    Raises:
        ArgumentError, FormatError, SplitError, OutputExistsError: see the messages.
    """
    from openh_kin.dataset import OpenHKinematics
    from openh_kin.files import hash_file
    from openh_kin.io.stores import LandmarkStore

    cfg = config or Stage1Config()
    out = Path(out_dir)
    ck_path, store_path = out / "visual.pt", out / "visual.h5"
    for p in (ck_path, store_path):
        if p.exists() and not force:
            from openh_kin.errors import OutputExistsError

            raise OutputExistsError(f"{p} already exists; pass force=True to overwrite it")
    fstore = FeatureStore(features)
    lstore = LandmarkStore(landmarks)
    common: dict[str, Any] = {
        "splits": splits,
        "offsets": offsets,
        "retained": retained,
        "stores": [lstore],
        "stats_cache": False,
        "progress": progress,
    }
    cpu_s: dict[str, float] = {}
    clock = time.process_time()

    def lap(name: str) -> None:
        nonlocal clock
        now = time.process_time()
        cpu_s[name] = now - clock
        clock = now

    train_ds = OpenHKinematics(root, cohort, fold, "train", **common)
    val_ds = OpenHKinematics(root, cohort, fold, "val", stats=train_ds.stats, **common)
    train_fs = frame_set(train_ds, fstore, progress=progress)
    val_fs = frame_set(val_ds, fstore, progress=progress)
    lap("frames")
    _, train_curve, val_curve = fit_visual(
        train_fs, cfg, val=val_fs, device=device, progress=progress
    )
    lap("select")
    selected = int(np.argmin(val_curve)) + 1
    del train_fs, val_fs
    tv_ds = OpenHKinematics(root, cohort, fold, "trainval", **common)
    tv_fs = frame_set(tv_ds, fstore, progress=progress)
    lap("refit_frames")
    net, refit_curve, _ = fit_visual(tv_fs, cfg, epochs=selected, device=device, progress=progress)
    lap("refit")
    del tv_fs
    for param in net.parameters():
        param.requires_grad_(False)
    stats = tv_ds.stats
    assert stats is not None
    provenance = {
        "features": {
            "path": fstore.path.name,
            "parameters": fstore.parameters,
            "size": fstore.path.stat().st_size,
        },
        "landmarks": {"path": lstore.path.name, "sha256": hash_file(lstore.path)},
        "splits_checksum": train_ds.splits_checksum,
    }
    payload = {
        "schema": CHECKPOINT_SCHEMA,
        "schema_version": CHECKPOINT_VERSION,
        "config": cfg.to_dict(),
        "cohort": train_ds.cohort.name,
        "fold": int(fold),
        "splits_checksum": train_ds.splits_checksum,
        "stats": stats.to_dict(),
        "selected_epochs": selected,
        "train_curve": train_curve,
        "val_curve": val_curve,
        "refit_curve": refit_curve,
        "train_keys": {"n": len(tv_ds.keys), "sha256": keys_digest(tv_ds.keys)},
        "inputs": provenance,
        "state_dict": {k: v.detach().cpu() for k, v in net.state_dict().items()},
    }
    out.mkdir(parents=True, exist_ok=True)
    _save_checkpoint(ck_path, payload, force)
    from openh_kin.files import hash_file as _hash

    write_visual_store(
        net,
        stats,
        fstore,
        lstore,
        store_path,
        parameters={
            "cohort": train_ds.cohort.name,
            "fold": int(fold),
            "selected_epochs": selected,
            "config": cfg.to_dict(),
            "splits_checksum": train_ds.splits_checksum,
        },
        inputs={**provenance, "checkpoint_sha256": _hash(ck_path)},
        device=device,
        force=force,
        progress=progress,
    )
    lap("store")
    return Stage1Result(
        checkpoint=ck_path,
        store=store_path,
        selected_epochs=selected,
        train_curve=train_curve,
        val_curve=val_curve,
        refit_curve=refit_curve,
        network=net,
        stats=stats,
        cpu_s=cpu_s,
    )
