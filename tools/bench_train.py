"""Training throughput of the staged objectives (``openh_kin.train``) at paper sizes, CPU or GPU.

One training step = :func:`~openh_kin.train.objectives.prepare_batch`, forward,
:func:`~openh_kin.train.objectives.stage_loss` (every term of the stage, the motion losses at
full weight), backward, AdamW step: exactly the step of
:func:`~openh_kin.train.staged.fit_stage`. Side by side in one run, interleaved round-robin
(best of N), on the same synthetic batch of B episodes x 2 arms x T frames x 215 features with
a recording gap:

* ``proposed s2`` / ``s3`` / ``s4``: :class:`~openh_kin.models.reference.ReferenceNetwork`
  (paper sizes) in stages 2, 3 and 4 (each stage's own parameters trained, the rest frozen);
* ``encoder+obs``: the plain Transformer encoder baseline, the same network's input
  projection, time and state encoding, 4-block encoder and observation head regressing the
  states directly (no motion heads, no TCNs, no WLS), trained by the same stage-2 objective
  for models without heads;
* ``transformer``: the registry's Transformer-encoder baseline
  (:func:`openh_kin.models.registry.build_model` ``("transformer")``, Tables 2 and 3), trained
  by the same stage-2 objective: the model ``openh-kin train --model transformer`` trains.

The WLS share: every ``euclidean_wls`` / ``quaternion_wls`` call of one stage-2 step (the
network's three and the stage reconstruction's one) is recorded with its inputs and replayed
alone, forward and backward; its time over the step time is the share. ``torch.profiler``
gives the same share for the forward calls (``record_function`` scopes) as a cross-check.

Wall-clock and process CPU time (all threads) are both printed; CPU time does not depend on
machine load as much as wall-clock time does.

Usage: ``python tools/bench_train.py [--episodes 4] [--frames 256] [--repeats 3] [--device cpu]``
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # measure this checkout

import openh_kin.models.reference as reference_mod
import openh_kin.train.objectives as objectives_mod
from openh_kin.models.reference import ReferenceConfig, ReferenceNetwork, ReferenceStats
from openh_kin.models.registry import build_model
from openh_kin.quaternion import normalize
from openh_kin.train.objectives import model_inputs, prepare_batch, stage_loss
from openh_kin.train.staged import set_trainable, zero_init

STATS = SimpleNamespace(
    q_anchor_xyzw=np.array([[0.0, 0.0, 0.0, 1.0], [0.0, 0.6, 0.0, 0.8]]),
    s_q2=np.array([0.3, 0.2]),
    s_dq2=np.array([0.01, 0.02]),
    increment_rms_position=np.array([0.05, 0.06, 0.08]),
    increment_rms_jaw=0.1,
    position_std_m=np.array([0.02, 0.02, 0.03]),
    displacement_rms_m=0.001,
    jaw_mean_rad=0.3,
    jaw_std_rad=0.2,
)


class EncoderObservation(nn.Module):
    """The plain Transformer encoder baseline: a reference network's encoder + observation head."""

    def __init__(self, net: ReferenceNetwork) -> None:
        super().__init__()
        self.input_proj = net.input_proj
        self.time_proj = net.time_proj
        self.state_proj = net.state_proj
        self.encoder = net.encoder
        self.obs_head = net.obs_head
        self.config = net.config
        self._net = [net]  # for encode(); not a submodule

    def forward(
        self,
        x: torch.Tensor,
        timestamp_s: torch.Tensor,
        pair_mask: torch.Tensor,
        pad_mask: torch.Tensor,
        quat_v: torch.Tensor,
        jaw_v: torch.Tensor,
    ) -> SimpleNamespace:
        """The registry contract: ``.position``, ``.quat_xyzw``, ``.jaw`` (``(B, A, T, ...)``)."""
        b, a, t, f = x.shape
        n = b * a
        fm = pad_mask[:, None].expand(b, a, t).reshape(n, t)
        tau = timestamp_s.to(x.dtype)[:, None].expand(b, a, t).reshape(n, t)
        qv = normalize(quat_v.reshape(n, t, 4))
        av = jaw_v.reshape(n, t)
        _, h = self._net[0].encode(x.reshape(n, t, f), tau, qv, av, fm)
        y = self.obs_head(h)
        return SimpleNamespace(
            position=y[..., :3].reshape(b, a, t, 3),
            quat_xyzw=normalize(qv + y[..., 4:8]).reshape(b, a, t, 4),
            jaw=(av + y[..., 3]).reshape(b, a, t),
        )


def make_batch(b: int, t: int, seed: int = 1) -> dict[str, torch.Tensor]:
    """A collated batch with the fields the objectives read (one gap per episode)."""
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(b, 2, t, 4, generator=g)
    pair = torch.ones(b, t - 1, dtype=torch.bool)
    pair[:, t // 3] = False
    ts = (torch.arange(t, dtype=torch.float64) / 30.0)[None].expand(b, t).clone()
    return {
        "x": torch.randn(b, 2, t, 215, generator=g),
        "q_v": q + 0.1 * torch.randn(b, 2, t, 4, generator=g),
        "a_v": 0.3 + 0.2 * torch.randn(b, 2, t, generator=g),
        "timestamp_s": ts,
        "pair_mask": pair,
        "pad_mask": torch.ones(b, t, dtype=torch.bool),
        "position_norm": torch.cumsum(0.05 * torch.randn(b, 2, t, 3, generator=g), dim=2),
        "quat_xyzw": q / q.norm(dim=-1, keepdim=True),
        "jaw_norm": torch.randn(b, 2, t, generator=g),
        "state_valid": torch.ones(b, 2, t, dtype=torch.bool),
        "calibration_mask": ts < 1.0,
        "scoring_mask": ts >= 1.0,
    }


def best_of(
    methods: Sequence[tuple[str, Callable[[], object]]], repeats: int
) -> list[tuple[float, float]]:
    """``(best wall s, best CPU s)`` per method, timed round-robin after one warm-up each."""
    for _, fn in methods:
        fn()
    best = [(math.inf, math.inf)] * len(methods)
    for _ in range(repeats):
        for i, (_, fn) in enumerate(methods):
            w0, c0 = time.perf_counter(), time.process_time()
            fn()
            w, c = time.perf_counter() - w0, time.process_time() - c0
            best[i] = (min(best[i][0], w), min(best[i][1], c))
    return best


class Recorder:
    """Wraps the WLS functions the network and the objectives call; records their inputs."""

    def __init__(self) -> None:
        self.calls: list[tuple[Callable[..., torch.Tensor], tuple[Any, ...], dict[str, Any]]] = []
        self.recording = False
        self.saved: dict[tuple[Any, str], Any] = {}

    def wrap(self, module: Any, name: str) -> None:
        """Replace ``module.name`` by a recording, profiler-scoped wrapper."""
        fn = getattr(module, name)
        self.saved[(module, name)] = fn

        def wrapped(*args: Any, **kw: Any) -> torch.Tensor:
            if self.recording:

                def leaf(v: Any) -> Any:
                    if isinstance(v, torch.Tensor) and v.is_floating_point():
                        return v.detach().clone().requires_grad_()
                    return v

                self.calls.append(
                    (fn, tuple(leaf(a) for a in args), {k: leaf(v) for k, v in kw.items()})
                )
            with torch.profiler.record_function("wls"):
                out: torch.Tensor = fn(*args, **kw)
            return out

        setattr(module, name, wrapped)

    def replay(self) -> None:
        """Run the recorded calls again, forward and backward."""
        total = None
        for fn, args, kw in self.calls:
            for v in (*args, *kw.values()):
                if isinstance(v, torch.Tensor) and v.grad is not None:
                    v.grad = None
            s = fn(*args, **kw).sum()
            total = s if total is None else total + s
        if total is not None:
            total.backward()  # type: ignore[no-untyped-call]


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
    dev = args.device
    sync = dev.startswith("cuda")
    rec = Recorder()
    for mod in (reference_mod, objectives_mod):
        rec.wrap(mod, "euclidean_wls")
    rec.wrap(reference_mod, "quaternion_wls")

    torch.manual_seed(0)
    stats = ReferenceStats.from_norm_stats(STATS)
    nets = {}
    for stage in (2, 3, 4):
        net = ReferenceNetwork(stats, ReferenceConfig()).to(dev)
        zero_init(net)
        nets[stage] = net
    base_net = ReferenceNetwork(stats, ReferenceConfig()).to(dev)
    base = EncoderObservation(base_net).to(dev)
    torch.manual_seed(0)
    registry_tf = build_model("transformer", stats).to(dev)
    raw = make_batch(args.episodes, args.frames)

    def stepper(model: nn.Module, stage: int, train_stage: int) -> Callable[[], None]:
        params = set_trainable(model, train_stage)
        opt = torch.optim.AdamW(params, lr=1e-4)

        def step() -> None:
            model.train()
            b = prepare_batch(raw, STATS, dev)
            out = model(*model_inputs(b))
            loss, _ = stage_loss(stage, model, out, b, STATS, ramp=1.0)
            opt.zero_grad(set_to_none=True)
            loss.backward()  # type: ignore[no-untyped-call]
            opt.step()
            if sync:
                torch.cuda.synchronize()

        return step

    methods = [
        ("proposed s2", stepper(nets[2], 2, 2)),
        ("proposed s3", stepper(nets[3], 3, 3)),
        ("proposed s4", stepper(nets[4], 4, 4)),
        ("encoder+obs", stepper(base, 2, 2)),
        ("transformer", stepper(registry_tf, 2, 2)),
    ]
    # record the WLS calls of one stage-2 step, then time their replay with the others
    rec.recording = True
    methods[0][1]()
    rec.recording = False

    def replay() -> None:
        rec.replay()
        if sync:
            torch.cuda.synchronize()

    secs = best_of([*methods, ("WLS replay", replay)], args.repeats)

    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        methods[0][1]()
    events = prof.key_averages()
    wls_fwd = sum(e.cpu_time_total for e in events if e.key == "wls")
    total_prof = sum(e.self_cpu_time_total for e in events)

    b = args.episodes
    n_ref = sum(p.numel() for p in nets[2].parameters())
    n_base = sum(p.numel() for p in base.parameters())
    n_tf = sum(p.numel() for p in registry_tf.parameters())
    print(
        f"device={dev} torch={torch.__version__} threads={torch.get_num_threads()} "
        f"batch={b} episodes x 2 arms x T={args.frames} frames, float32, best of {args.repeats}"
    )
    print(f"{'step':<12} {'params':>9} {'ms/step':>9} {'cpu ms':>9} {'episodes/s':>11}")
    for (name, _), (w, c) in zip([*methods, ("WLS replay", replay)], secs, strict=True):
        npar = {"encoder+obs": n_base, "transformer": n_tf, "WLS replay": 0}.get(name, n_ref)
        print(f"{name:<12} {npar or '-':>9} {1e3 * w:>9.1f} {1e3 * c:>9.1f} {b / w:>11.2f}")
    print(
        f"proposed s2 / encoder+obs step time: {secs[0][0] / secs[3][0]:.2f}x wall, "
        f"{secs[0][1] / secs[3][1]:.2f}x cpu; WLS share of the stage-2 step "
        f"({len(rec.calls)} calls, fwd+bwd replay): {100 * secs[5][0] / secs[0][0]:.1f}% wall, "
        f"{100 * secs[5][1] / secs[0][1]:.1f}% cpu; profiler, WLS forward scopes: "
        f"{100 * wls_fwd / max(total_prof, 1):.1f}% of the profiled step's CPU time"
    )
    w_tf, c_tf = secs[4]
    print(
        f"training throughput, proposed (stage 2) vs the registry's transformer baseline: "
        f"{b / secs[0][0]:.2f} vs {b / w_tf:.2f} episodes/s wall, "
        f"{b / secs[0][1]:.2f} vs {b / c_tf:.2f} episodes/s of CPU time"
    )


if __name__ == "__main__":
    main()
