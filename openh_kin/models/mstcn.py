"""The paper's MS-TCN motion segmenter: model, loss, training, persistence (needs torch).

The paper ("Motion segmentation") trains one two-stage MS-TCN with residual logit refinement
per fold on recorded training kinematics and applies it, with identical preprocessing,
normalisation and decoding, to every reconstruction. The reference labels and the classifier's
input features are torch-free and live in :mod:`openh_kin.metrics.classes`; the scores in
:mod:`openh_kin.metrics.segment_scores`. docs/metrics.md states every choice made here.

Conventions:

* Logits are ``(S, B, C, T)`` (stages, batch, classes, frames); masks ``(B, 1, T)`` are 1 on
  real frames; targets ``(B, T)`` int64 with ``-1`` (:data:`~openh_kin.metrics.IGNORE`) for
  padding and unlabelled frames.
* The classifier sees each continuous run of an arm (split at gaps and invalid frames) as its
  own sequence: temporal convolutions never reach across a gap.
"""

from __future__ import annotations

import copy
import hashlib
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from tqdm import tqdm

from openh_kin.episode import ARMS, MOTION_CLASSES
from openh_kin.errors import ArgumentError, DatasetNotFoundError, FormatError, SplitError
from openh_kin.files import Schema, atomic_path, package_version
from openh_kin.metrics._common import FloatArray, IntArray
from openh_kin.metrics.classes import (
    FEATURE_NAMES,
    N_FEATURES,
    MotionThresholds,
    motion_features,
    trajectory_classes,
)
from openh_kin.metrics.segment_scores import IGNORE
from openh_kin.trajectory import Trajectory

__all__ = [
    "MSTCN",
    "SEGMENTER",
    "SEGMENTER_SCHEMA",
    "MSTCNConfig",
    "MotionSegmenter",
    "ms_tcn_loss",
    "train_segmenter",
    "training_keys_hash",
]

SEGMENTER = Schema("openh_kin.motion_segmenter", 2)
"""The classifier file (one ``torch.save`` dictionary); version 1 files have no provenance."""
SEGMENTER_SCHEMA = SEGMENTER.id
SEGMENTER_SCHEMA_VERSION = SEGMENTER.version


@dataclass(frozen=True)
class MSTCNConfig:
    """Architecture and training settings of the motion segmenter.

    Defaults follow MS-TCN (Abu Farha and Gall 2019) with the paper's two stages: 10 dilated
    residual layers per stage (dilation ``2^i``, kernel 3), 64 channels, dropout 0.5, loss
    weight 0.15 and clamp 16 for the smoothing term, Adam. Learning rate 3e-3, batch 32 and 15
    epochs keep training of a 300-episode fold within two minutes on two CPU cores
    (``tools/bench_segmentation.py``); MS-TCN itself used 5e-4, batch 1 and 50 epochs.
    """

    n_stages: int = 2
    n_layers: int = 10
    n_channels: int = 64
    kernel_size: int = 3
    dropout: float = 0.5
    residual_refinement: bool = True
    smooth_weight: float = 0.15
    smooth_clamp: float = 16.0
    learning_rate: float = 3e-3
    epochs: int = 15
    batch_size: int = 32
    seed: int = 0

    def __post_init__(self) -> None:
        if self.n_stages < 1 or self.n_layers < 1 or self.n_channels < 1:
            raise ArgumentError(f"MSTCNConfig needs positive sizes, got {self}")
        if self.kernel_size < 1 or self.kernel_size % 2 == 0:
            raise ArgumentError(f"kernel_size={self.kernel_size} must be odd")
        if self.epochs < 1 or self.batch_size < 1 or not self.learning_rate > 0:
            raise ArgumentError(
                f"MSTCNConfig needs epochs >= 1, batch_size >= 1 and learning_rate > 0, got "
                f"{self.epochs}, {self.batch_size}, {self.learning_rate}"
            )


class _DilatedResidual(nn.Module):
    def __init__(self, dilation: int, channels: int, kernel: int, dropout: float) -> None:
        super().__init__()
        pad = dilation * (kernel - 1) // 2
        self.conv_dilated = nn.Conv1d(channels, channels, kernel, padding=pad, dilation=dilation)
        self.conv_1x1 = nn.Conv1d(channels, channels, 1)
        self.dropout = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        out: torch.Tensor = self.dropout(self.conv_1x1(F.relu(self.conv_dilated(x))))
        return (x + out) * mask


class _Stage(nn.Module):
    def __init__(self, cfg: MSTCNConfig, in_dim: int, n_classes: int) -> None:
        super().__init__()
        self.conv_in = nn.Conv1d(in_dim, cfg.n_channels, 1)
        self.layers = nn.ModuleList(
            _DilatedResidual(2**i, cfg.n_channels, cfg.kernel_size, cfg.dropout)
            for i in range(cfg.n_layers)
        )
        self.conv_out = nn.Conv1d(cfg.n_channels, n_classes, 1)

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        # masking the input projection too makes padded and unpadded sequences agree exactly
        out: torch.Tensor = self.conv_in(x) * mask
        for layer in self.layers:
            out = layer(out, mask)
        logits: torch.Tensor = self.conv_out(out) * mask
        return logits


class MSTCN(nn.Module):
    """Multi-stage temporal convolutional network with residual logit refinement.

    Stage 1 maps features ``(B, D, T)`` to logits ``z_1``; stage ``s > 1`` reads
    ``softmax(z_{s-1})`` and, with ``residual_refinement`` (the paper's reading used here),
    outputs ``z_s = z_{s-1} + f_s(softmax(z_{s-1}))``; without it, ``z_s = f_s(...)`` as in the
    original MS-TCN. ``mask (B, 1, T)`` is 1 on real frames; padded frames never influence real
    ones (every layer's input is zero outside the sequence).
    """

    def __init__(self, cfg: MSTCNConfig, in_dim: int, n_classes: int) -> None:
        super().__init__()
        self.cfg = cfg
        self.stage1 = _Stage(cfg, in_dim, n_classes)
        self.stages = nn.ModuleList(
            _Stage(cfg, n_classes, n_classes) for _ in range(cfg.n_stages - 1)
        )

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """Logits of every stage, ``(S, B, C, T)``."""
        z = self.stage1(x * mask, mask)
        outs = [z]
        for stage in self.stages:
            delta = stage(F.softmax(z, dim=1) * mask, mask)
            z = z + delta if self.cfg.residual_refinement else delta
            outs.append(z)
        return torch.stack(outs)


def ms_tcn_loss(
    logits: torch.Tensor,
    target: torch.Tensor,
    mask: torch.Tensor,
    *,
    smooth_weight: float = 0.15,
    clamp: float = 16.0,
) -> torch.Tensor:
    """MS-TCN loss summed over stages: cross-entropy + weight x truncated MSE smoothing.

    For each stage's logits ``(B, C, T)``: cross-entropy over frames with ``target >= 0``, plus
    ``smooth_weight * mean(clamp((log_softmax(z_t) - log_softmax(z_{t-1}).detach())^2, 0,
    clamp))`` over classes and pairs of real consecutive frames (the mean runs over real pairs
    only, so padding does not dilute it).

    Args:
        logits: ``(S, B, C, T)``.
        target: ``(B, T)`` int64 labels, ``-1`` for padding or unlabelled frames.
        mask: ``(B, 1, T)`` float, 1 on real frames.
        smooth_weight: Weight of the smoothing term (MS-TCN: 0.15).
        clamp: Upper clamp of the squared log-probability differences (MS-TCN: 16).
    """
    total = logits.new_zeros(())
    pair = mask[:, :, 1:] * mask[:, :, :-1]
    n_pair = pair.sum() * logits.shape[2]
    for z in logits:
        total = total + F.cross_entropy(z, target, ignore_index=IGNORE)
        if logits.shape[-1] > 1:
            d = F.log_softmax(z[:, :, 1:], dim=1) - F.log_softmax(z.detach()[:, :, :-1], dim=1)
            sq = torch.clamp(d * d, min=0.0, max=clamp) * pair
            total = total + smooth_weight * sq.sum() / n_pair.clamp_min(1.0)
    return total


def _pad(
    seqs: Sequence[FloatArray], labels: Sequence[IntArray] | None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    t = max(s.shape[0] for s in seqs)
    x = np.zeros((len(seqs), seqs[0].shape[1], t), dtype=np.float32)
    m = np.zeros((len(seqs), 1, t), dtype=np.float32)
    y = np.full((len(seqs), t), IGNORE, dtype=np.int64)
    for i, s in enumerate(seqs):
        x[i, :, : s.shape[0]] = s.T
        m[i, 0, : s.shape[0]] = 1.0
        if labels is not None:
            y[i, : s.shape[0]] = labels[i]
    return torch.from_numpy(x), torch.from_numpy(m), torch.from_numpy(y)


class MotionSegmenter:
    """A trained motion classifier: MS-TCN + input normalisation + the thresholds it learnt.

    Create with :func:`train_segmenter` or :meth:`load`; apply with :meth:`predict`. The same
    instance evaluates every reconstruction with identical preprocessing (:func:`motion_features`),
    normalisation (training mean and standard deviation) and decoding (per-frame argmax of the
    last stage).
    """

    def __init__(
        self,
        model: MSTCN,
        feature_mean: FloatArray,
        feature_std: FloatArray,
        thresholds: MotionThresholds,
        history: Sequence[float] = (),
        provenance: Mapping[str, Any] | None = None,
    ) -> None:
        self.model = model.eval()
        self.provenance: dict[str, Any] = dict(provenance or {})
        self.config = model.cfg
        self.feature_mean = np.asarray(feature_mean, dtype=np.float64)
        self.feature_std = np.asarray(feature_std, dtype=np.float64)
        self.thresholds = thresholds
        self.history = list(history)

    def _normalise(self, f: FloatArray) -> FloatArray:
        return (f - self.feature_mean) / self.feature_std

    @torch.no_grad()
    def predict(
        self, trajectories: Sequence[Trajectory], *, batch_size: int = 64
    ) -> list[list[tuple[IntArray, FloatArray]]]:
        """Per trajectory, per arm: ``(labels (T,), probabilities (T, C))``.

        Frames outside every run (invalid or non-finite) get :data:`IGNORE` and ``nan``.
        """
        self.model.eval()
        n_c = len(MOTION_CLASSES)
        out: list[list[tuple[IntArray, FloatArray]]] = []
        jobs: list[tuple[int, int, int, int, FloatArray]] = []
        for i, tr in enumerate(trajectories):
            out.append(
                [
                    (
                        np.full(tr.n_frames, IGNORE, dtype=np.int64),
                        np.full((tr.n_frames, n_c), np.nan),
                    )
                    for _ in ARMS
                ]
            )
            feats, where = motion_features(tr)
            jobs.extend(
                (i, a, s, e, self._normalise(f)) for f, (a, s, e) in zip(feats, where, strict=True)
            )
        order = sorted(range(len(jobs)), key=lambda k: jobs[k][4].shape[0])
        for b in range(0, len(order), batch_size):
            chunk = [jobs[k] for k in order[b : b + batch_size]]
            x, m, _ = _pad([c[4] for c in chunk], None)
            prob = F.softmax(self.model(x, m)[-1], dim=1).numpy().astype(np.float64)
            for k, (i, a, s, e, _f) in enumerate(chunk):
                p = prob[k, :, : e - s].T
                out[i][a][1][s:e] = p
                out[i][a][0][s:e] = np.argmax(p, axis=1)
        return out

    # -- persistence ----------------------------------------------------------------------
    def save(self, path: str | os.PathLike[str], *, force: bool = False) -> Path:
        """Write the classifier (schema, version, config, thresholds, normalisation, weights).

        Atomic; an existing file is replaced only with ``force``. Load with :meth:`load`.
        """
        payload = {
            "schema": SEGMENTER.id,
            "schema_version": SEGMENTER.version,
            "openh_kin_version": package_version(),
            "classes": list(MOTION_CLASSES),
            "feature_names": list(FEATURE_NAMES),
            "config": asdict(self.config),
            "thresholds": _jsonable(self.thresholds.to_dict()),
            "feature_mean": torch.from_numpy(self.feature_mean.copy()),
            "feature_std": torch.from_numpy(self.feature_std.copy()),
            "history": [float(h) for h in self.history],
            "provenance": _jsonable(dict(self.provenance)),
            "state_dict": self.model.state_dict(),
        }
        with atomic_path(path, force=force) as tmp:
            torch.save(payload, tmp)
        return Path(path)

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> MotionSegmenter:
        """Read a classifier written by :meth:`save`.

        Raises:
            DatasetNotFoundError: No such file.
            FormatError: Not a motion-segmenter file, a newer schema version, or content
                that does not match this openh-kin (classes, features, weights).
        """
        p = Path(path)
        if not p.is_file():
            raise DatasetNotFoundError(f"motion segmenter {p} does not exist")
        try:
            d = torch.load(p, map_location="cpu", weights_only=True)
        except Exception as exc:  # torch raises several unrelated types for a bad file
            raise FormatError(f"{p} is not a readable motion-segmenter file: {exc}") from exc
        if not isinstance(d, dict):
            raise FormatError(f"{p}: not a {SEGMENTER.id} file (no header dictionary)")
        SEGMENTER.check(d.get("schema"), d.get("schema_version"), where=str(p))
        try:
            if tuple(d["classes"]) != MOTION_CLASSES or tuple(d["feature_names"]) != FEATURE_NAMES:
                raise FormatError(f"{p}: classes or features differ from this openh-kin's")
            cfg = MSTCNConfig(**d["config"])
            model = MSTCN(cfg, N_FEATURES, len(MOTION_CLASSES))
            model.load_state_dict(d["state_dict"])
            mean = d["feature_mean"].numpy()
            std = d["feature_std"].numpy()
            thresholds = MotionThresholds.from_dict(d["thresholds"])
        except FormatError:
            raise
        except (KeyError, TypeError, ValueError, RuntimeError, AttributeError) as exc:
            raise FormatError(f"{p}: malformed {SEGMENTER.id} file: {exc!r}") from exc
        return cls(
            model,
            mean,
            std,
            thresholds,
            d.get("history", []),
            d.get("provenance") or {},  # schema version 1 recorded none
        )

    def check_provenance(
        self,
        *,
        cohort: str,
        fold: int,
        splits_checksum: str,
        training_keys: Sequence[str],
        source: str = "the motion segmenter",
    ) -> None:
        """Check that this classifier was trained on exactly this fold's training episodes.

        Compares the recorded ``cohort``, ``fold``, ``splits_checksum`` and
        ``training_keys_sha256`` (:func:`training_keys_hash`) with the given ones.

        Raises:
            SplitError: A value differs, or the classifier records no provenance (written by
                :meth:`save` before schema version 2, or built by hand); the message names
                each mismatch.
        """
        want = {
            "cohort": cohort,
            "fold": int(fold),
            "splits_checksum": splits_checksum,
            "training_keys_sha256": training_keys_hash(training_keys),
        }
        if not self.provenance:
            raise SplitError(
                f"{source} records no cohort, fold or splits checksum, so it cannot be checked "
                "against this fold (its training data may include this fold's test episodes); "
                "retrain it with this version, or pass --allow-foreign-segmenter to use it anyway"
            )
        bad = [
            f"{k} {self.provenance.get(k)!r} (this evaluation: {v!r})"
            for k, v in want.items()
            if self.provenance.get(k) != v
        ]
        if bad:
            raise SplitError(
                f"{source} was trained for a different fold or training set: "
                + "; ".join(bad)
                + ". A classifier trained on another fold may have seen this fold's test "
                "episodes; retrain it for this fold, or pass --allow-foreign-segmenter to use it "
                "anyway"
            )


def training_keys_hash(keys: Sequence[str]) -> str:
    """``sha256:`` hex digest of the sorted, newline-joined episode keys (order-independent)."""
    text = "\n".join(sorted(str(k) for k in keys))
    return "sha256:" + hashlib.sha256(text.encode("utf-8")).hexdigest()


def _jsonable(x: Any) -> Any:
    if isinstance(x, Mapping):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    return x


def train_segmenter(
    trajectories: Sequence[Trajectory],
    thresholds: MotionThresholds,
    config: MSTCNConfig | None = None,
    *,
    log: Callable[[int, float], None] | None = None,
    provenance: Mapping[str, Any] | None = None,
    progress: bool = False,
) -> MotionSegmenter:
    """Train the MS-TCN on recorded training kinematics; deterministic for a given seed.

    Targets are :func:`motion_classes` of the recorded states; inputs
    :func:`motion_features`, normalised by the training mean and standard deviation (floored at
    ``1e-8``). Training runs ``config.epochs`` epochs of Adam on shuffled mini-batches of runs
    with :func:`ms_tcn_loss`, under ``torch.random.fork_rng`` seeded with ``config.seed`` (the
    global RNG state is left as it was).

    Args:
        trajectories: Recorded training trajectories of one fold.
        thresholds: Motion thresholds derived from the same training data.
        config: Architecture and optimisation settings.
        log: Optional ``log(epoch, mean_loss)`` callback.
        provenance: Where the training data came from, saved with the classifier and checked
            by :meth:`MotionSegmenter.check_provenance` (``openh-kin evaluate`` records
            ``cohort``, ``fold``, ``splits_checksum`` and ``training_keys_sha256``).
        progress: Show a progress bar over epochs (with the last loss) when stderr is a
            terminal.

    Raises:
        FormatError: No usable training run.
    """
    cfg = config or MSTCNConfig()
    seqs: list[FloatArray] = []
    labels: list[IntArray] = []
    for tr in trajectories:
        cls = trajectory_classes(tr, thresholds)
        feats, where = motion_features(tr)
        for f, (a, s, e) in zip(feats, where, strict=True):
            seqs.append(f)
            labels.append(cls[a, s:e])
    if not seqs:
        raise FormatError("no usable training run to train the motion segmenter on")
    allf = np.concatenate(seqs)
    mean = allf.mean(axis=0)
    std = np.maximum(allf.std(axis=0), 1e-8)
    normed = [(s - mean) / std for s in seqs]
    rng = np.random.default_rng(cfg.seed)
    history: list[float] = []
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed)
        model = MSTCN(cfg, N_FEATURES, len(MOTION_CLASSES))
        opt = torch.optim.Adam(model.parameters(), lr=cfg.learning_rate)
        model.train()
        bar = tqdm(
            range(cfg.epochs), desc="MS-TCN epochs", disable=None if progress else True, leave=False
        )
        for epoch in bar:
            perm = rng.permutation(len(normed))
            total = 0.0
            for b in range(0, len(perm), cfg.batch_size):
                idx = perm[b : b + cfg.batch_size]
                x, m, y = _pad([normed[i] for i in idx], [labels[i] for i in idx])
                opt.zero_grad()
                loss = ms_tcn_loss(
                    model(x, m), y, m, smooth_weight=cfg.smooth_weight, clamp=cfg.smooth_clamp
                )
                loss.backward()  # type: ignore[no-untyped-call]
                opt.step()
                total += float(loss.item()) * len(idx)
            history.append(total / len(normed))
            bar.set_postfix(loss=f"{history[-1]:.3f}")
            if log is not None:
                log(epoch, history[-1])
    return MotionSegmenter(
        copy.deepcopy(model).eval(), mean, std, thresholds, history, provenance=provenance
    )
