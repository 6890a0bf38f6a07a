"""Training throughput of the reference network next to a 4-block Transformer-encoder baseline.

Both run in the same process, interleaved round-robin (best of N), on the same synthetic batch:
B episodes x 2 arms x T frames x 215 features, one forward, the paper's pointwise losses
(position, sign-invariant quaternion, jaw Huber) and one backward per step; no optimiser step.

* ``reference``: :class:`openh_kin.models.reference.ReferenceNetwork` at paper sizes (WLS
  included);
* ``transformer``: the same input projection, time encoding and 4-block, 4-head encoder (width
  128, feed-forward 512) with a linear head regressing position, quaternion and jaw directly
  (the paper's "Transformer encoder" baseline shape; the baselines registry is later work);
* ``WLS only``: the three ``euclidean_wls`` / ``quaternion_wls`` calls of one step, forward and
  backward, on inputs of the same shapes, to give the WLS share of the reference step.

Usage: ``python tools/bench_network.py [--episodes 4] [--frames 256] [--repeats 3]``
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # measure this checkout

from openh_kin.models.losses import jaw_huber_loss, position_loss, quaternion_loss
from openh_kin.models.reference import (
    ReferenceConfig,
    ReferenceNetwork,
    ReferenceStats,
    sinusoidal_encoding,
)
from openh_kin.reconstruct import euclidean_wls, quaternion_wls


class TransformerBaseline(nn.Module):
    """Direct regression with a 4-block Transformer encoder (no heads, no WLS)."""

    def __init__(self, cfg: ReferenceConfig) -> None:
        super().__init__()
        d = cfg.d_model
        self.cfg = cfg
        self.input_proj = nn.Linear(cfg.in_features, d)
        self.time_proj = nn.Linear(2 * cfg.time_frequencies, d, bias=False)
        layer = nn.TransformerEncoderLayer(
            d, cfg.n_heads, cfg.d_ff, cfg.dropout, batch_first=True, norm_first=True
        )
        self.encoder = nn.TransformerEncoder(
            layer, cfg.n_blocks, norm=nn.LayerNorm(d), enable_nested_tensor=False
        )
        self.head = nn.Linear(d, 8)

    def forward(
        self, x: torch.Tensor, ts: torch.Tensor, pad: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(B, A, T, F)`` -> position ``(B, A, T, 3)``, quaternion ``(..., 4)``, jaw."""
        b, a, t, f = x.shape
        tau = ts[:, None].expand(b, a, t).reshape(b * a, t)
        phi = sinusoidal_encoding(tau - tau[:, :1], self.cfg.time_frequencies, 0.1, 1000.0)
        u = self.input_proj(x.reshape(b * a, t, f)) + self.time_proj(phi)
        fm = pad[:, None].expand(b, a, t).reshape(b * a, t)
        y = self.head(self.encoder(u, src_key_padding_mask=~fm)).reshape(b, a, t, 8)
        return y[..., :3], y[..., 3:7], y[..., 7]


def stats() -> ReferenceStats:
    return ReferenceStats(
        q_anchor=torch.tensor([[0.0, 0.0, 0.0, 1.0], [0.0, 0.6, 0.0, 0.8]]),
        s_q2=torch.tensor([0.3, 0.2]),
        s_dq2=torch.tensor([0.01, 0.02]),
        increment_rms_position=torch.tensor([0.05, 0.06, 0.08]),
        increment_rms_jaw=torch.tensor(0.1),
        position_std_m=torch.tensor([0.02, 0.02, 0.03]),
        displacement_rms_m=torch.tensor(0.001),
    )


def best_of(methods: Sequence[tuple[str, Callable[[], object]]], repeats: int) -> list[float]:
    for _, fn in methods:
        fn()
    best = [math.inf] * len(methods)
    for _ in range(repeats):
        for i, (_, fn) in enumerate(methods):
            t0 = time.perf_counter()
            fn()
            best[i] = min(best[i], time.perf_counter() - t0)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--frames", type=int, default=256)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args()
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    dev = torch.device(args.device)
    b, t = args.episodes, args.frames
    cfg = ReferenceConfig()
    ref = ReferenceNetwork(stats(), cfg).to(dev).train()
    base = TransformerBaseline(cfg).to(dev).train()
    gen = torch.Generator().manual_seed(1)

    def r(*shape: int) -> torch.Tensor:
        return torch.randn(shape, generator=gen).to(dev)

    x, qv, av = r(b, 2, t, 215), r(b, 2, t, 4), r(b, 2, t)
    ts = (torch.arange(t, dtype=torch.float32) / 30.0)[None].expand(b, t).clone().to(dev)
    pm = torch.ones(b, t - 1, dtype=torch.bool, device=dev)
    pm[:, t // 3] = False
    pad = torch.ones(b, t, dtype=torch.bool, device=dev)
    p_t, q_t, a_t = r(b, 2, t, 3), r(b, 2, t, 4), r(b, 2, t)
    fmask = pad[:, None].expand(b, 2, t)
    sync = dev.type == "cuda"

    def done() -> None:
        if sync:
            torch.cuda.synchronize()

    def loss(p: torch.Tensor, q: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return (
            position_loss(p, p_t, fmask)
            + quaternion_loss(q, q_t, fmask)
            + jaw_huber_loss(a, a_t, fmask)
        )

    def step_ref() -> None:
        ref.zero_grad(set_to_none=True)
        o = ref(x, ts, pm, pad, qv, av)
        loss(o.position, o.quat_xyzw, o.jaw).backward()  # type: ignore[no-untyped-call]
        done()

    def step_base() -> None:
        base.zero_grad(set_to_none=True)
        loss(*base(x, ts, pad)).backward()  # type: ignore[no-untyped-call]
        done()

    n = b * 2
    leaves = [
        v.requires_grad_()
        for v in (
            r(n, t, 3),
            r(n, t - 1, 3),
            r(n, t, 1),
            r(n, t - 1, 1),
            r(n, t, 4),
            r(n, t - 1, 4),
        )
    ]
    w = [torch.rand(n, t, device=dev).add_(0.1).requires_grad_() for _ in range(3)]
    v = [torch.rand(n, t - 1, device=dev).requires_grad_() for _ in range(3)]
    pmf = pm[:, None].expand(b, 2, t - 1).reshape(n, t - 1)
    s_dp = torch.tensor([0.05, 0.06, 0.08], device=dev)

    def step_wls() -> None:
        up = euclidean_wls(
            leaves[0], leaves[1], w[0], v[0], lam=1.0, incr_scale=s_dp, pair_mask=pmf
        )
        ua = euclidean_wls(leaves[2], leaves[3], w[1], v[1], lam=1.0, incr_scale=0.1, pair_mask=pmf)
        uq = quaternion_wls(
            leaves[4], leaves[5], w[2], v[2], lam=1.0, s_q=0.5, s_dq=0.1, pair_mask=pmf
        )
        (up.sum() + ua.sum() + uq.sum()).backward()  # type: ignore[no-untyped-call]
        done()

    methods = [("reference", step_ref), ("transformer", step_base), ("WLS only", step_wls)]
    secs = best_of(methods, args.repeats)
    n_ref = sum(p.numel() for p in ref.parameters())
    n_base = sum(p.numel() for p in base.parameters())
    print(
        f"device={dev} torch={torch.__version__} threads={torch.get_num_threads()} "
        f"batch={b} episodes x 2 arms x T={t} frames, float32, best of {args.repeats}"
    )
    print(f"{'model':<12} {'params':>9} {'ms/step':>9} {'episodes/s':>11}")
    for (name, _), s, npar in zip(methods, secs, (n_ref, n_base, 0), strict=True):
        print(f"{name:<12} {npar or '-':>9} {1e3 * s:>9.1f} {b / s:>11.2f}")
    print(
        f"reference / transformer step time: {secs[0] / secs[1]:.2f}x; "
        f"WLS share of the reference step: {100 * secs[2] / secs[0]:.0f}%"
    )


if __name__ == "__main__":
    main()
