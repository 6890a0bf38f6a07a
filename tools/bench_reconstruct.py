"""Benchmark the batched SPD tridiagonal solver behind the WLS reconstruction.

Systems are those of ``eq:normal`` for B episodes x 2 arms x 4 coordinates (position and jaw),
with a few recording gaps. Side by side in one run, for each T:

* ``scipy loop``: ``scipy.linalg.solveh_banded`` called once per system (the baseline; banded
  storage prebuilt outside the timer);
* ``ours fwd`` / ``ours fwd+bwd``: :func:`openh_kin.reconstruct.solve_tridiagonal` with the
  device's default kernel (CPU: one joined LAPACK ``?pttrf/?pttrs`` call), and forward plus
  backward to ``diag``, ``off`` and ``rhs``;
* the other kernels (``ldl``, ``pcr``) on the same device, forward only;
* ``euclidean_wls fwd+bwd``: the whole position+jaw reconstruction from predictions (four
  coordinates with distinct increment scales ``s_k``, so the same 512 systems as above);
* ``raw solve fwd+bwd (q systems)`` and ``quaternion_wls fwd+bwd``: one shared matrix with four
  right-hand sides per episode and arm (the orientation systems), raw and through the whole
  orientation reconstruction;
* ``dense``: ``torch.linalg.solve`` on the dense matrices (for large T measured on a subset of
  systems and scaled linearly to the full batch, marked ``*``).

With ``--device cuda`` (default when CUDA is available) the kernels run on the GPU and the
table adds the CPU path's time for comparison. After each T a line gives the ratio of each whole
WLS forward+backward to the raw ``solve_tridiagonal`` forward+backward on the same systems (the
target of issue 15: at most 2x). Times are best-of-N wall clock in milliseconds,
with all methods of one T timed round-robin so that changing machine load affects them alike.

Usage: ``python tools/bench_reconstruct.py [--device cpu|cuda] [--dtype float64|float32]
[--episodes B] [--sizes T ...] [--threads N] [--wls-only]``. ``CPU ms`` is the best process CPU
time of the same calls (all threads), the figure to compare across machine loads.
"""

from __future__ import annotations

import argparse
import functools
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import scipy.linalg as sla
import torch

# Measure this checkout's package, not whichever openh_kin the environment has installed.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import openh_kin.reconstruct as rec
from openh_kin import quaternion as quat
from openh_kin.reconstruct import (
    Kernel,
    euclidean_wls,
    quaternion_wls,
    solve_tridiagonal,
)

ARMS, COORDS = 2, 4


def run_once(fn: Callable[[], object], sync: bool) -> tuple[float, float]:
    """Wall-clock and process CPU seconds of one call."""
    t0, c0 = time.perf_counter(), time.process_time()
    fn()
    if sync:
        torch.cuda.synchronize()
    return time.perf_counter() - t0, time.process_time() - c0


CPU_MS: dict[str, float] = {}
"""Best process CPU milliseconds per method of the last :func:`timeit_interleaved` call."""


def timeit_interleaved(
    methods: list[tuple[str, Callable[[], object]]], repeats: int, sync: bool
) -> list[tuple[str, float]]:
    """Best-of-``repeats`` milliseconds per method.

    The methods are timed round-robin (one call each per round), so that a change in machine
    load affects them alike.
    """
    for _, fn in methods:
        run_once(fn, sync)  # warm-up
    best = [float("inf")] * len(methods)
    best_cpu = [float("inf")] * len(methods)
    for _ in range(repeats):
        for i, (_, fn) in enumerate(methods):
            wall, cpu = run_once(fn, sync)
            best[i] = min(best[i], wall)
            best_cpu[i] = min(best_cpu[i], cpu)
    CPU_MS.clear()
    CPU_MS.update({name: 1e3 * c for (name, _), c in zip(methods, best_cpu, strict=True)})
    return [(name, 1e3 * b) for (name, _), b in zip(methods, best, strict=True)]


def systems(
    b: int, t: int, dtype: torch.dtype, seed: int = 0
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    n = b * ARMS * COORDS
    w = 0.1 + torch.rand(n, t, generator=gen, dtype=dtype)
    v = torch.rand(n, t - 1, generator=gen, dtype=dtype)
    v[:, t // 3] = 0.0  # a recording gap
    z = torch.zeros(n, 1, dtype=dtype)
    diag = w + torch.cat([z, v], 1) + torch.cat([v, z], 1)
    off = -v
    rhs = torch.randn(n, t, generator=gen, dtype=dtype)
    return diag, off, rhs


def wls_inputs(b: int, t: int, dtype: torch.dtype, device: str) -> list[torch.Tensor]:
    gen = torch.Generator().manual_seed(1)
    shape = (b, ARMS, t)
    obs = torch.randn((*shape, COORDS), generator=gen, dtype=dtype)
    incr = torch.randn((b, ARMS, t - 1, COORDS), generator=gen, dtype=dtype)
    w = 0.1 + torch.rand(shape, generator=gen, dtype=dtype)
    v = torch.rand((b, ARMS, t - 1), generator=gen, dtype=dtype)
    pm = torch.ones((b, ARMS, t - 1), dtype=torch.bool)
    pm[..., t // 3] = False
    return [x.to(device) for x in (obs, incr, w, v)] + [pm.to(device)]


def bench_size(
    t: int, b: int, dtype: torch.dtype, dev: str, repeats: int, dense_max: float, wls_only: bool
) -> tuple[float, list[tuple[str, float]], dict[str, float]]:
    sync = dev.startswith("cuda")
    n = b * ARMS * COORDS
    diag, off, rhs = systems(b, t, dtype)
    ab = [np.stack([np.r_[0.0, off[i].numpy()], diag[i].numpy()]) for i in range(n)]
    rn = rhs.numpy()
    d, e, r = (x.to(dev) for x in (diag, off, rhs))
    g = torch.randn_like(r)
    dg, eg, rg = (x.clone().requires_grad_() for x in (d, e, r))

    def scipy_loop() -> None:
        for i in range(n):
            sla.solveh_banded(ab[i], rn[i], check_finite=False)

    def fwd_bwd() -> None:  # upstream gradient g given directly: the solver's own cost
        x = solve_tridiagonal(dg, eg, rg)
        torch.autograd.grad(x, (dg, eg, rg), grad_outputs=g)

    methods: list[tuple[str, Callable[[], object]]] = [
        ("scipy loop (baseline)", scipy_loop),
        ("ours fwd", lambda: solve_tridiagonal(d, e, r)),
        ("ours fwd+bwd", fwd_bwd),
    ]
    kernels: tuple[Kernel, ...] = ("ldl", "pcr") if sync else ("lapack", "ldl", "pcr")
    for k in () if wls_only else kernels:
        methods.append((f"kernel={k} fwd", functools.partial(solve_tridiagonal, d, e, r, kernel=k)))
    if sync and not wls_only:
        dc, ec, rc = (x.clone().requires_grad_() for x in (diag, off, rhs))
        gc = g.cpu()

        def cpu_fb() -> None:
            x = solve_tridiagonal(dc, ec, rc)
            torch.autograd.grad(x, (dc, ec, rc), grad_outputs=gc)

        methods.append(("CPU path fwd", lambda: solve_tridiagonal(diag, off, rhs)))
        methods.append(("CPU path fwd+bwd", cpu_fb))
    obs, incr, w, v, pm = wls_inputs(b, t, dtype, dev)
    leaves = [x.clone().requires_grad_() for x in (obs, incr, w, v)]
    scale = torch.tensor([0.5, 1.0, 2.0, 1.5], dtype=dtype, device=dev)
    gu = torch.randn_like(obs)

    def wls_fb() -> None:
        u = euclidean_wls(*leaves, lam=1.0, incr_scale=scale, pair_mask=pm)
        torch.autograd.grad(u, leaves, grad_outputs=gu)

    methods.append(("euclidean_wls fwd+bwd", wls_fb))
    # Orientation: B x ARMS systems, one matrix and four right-hand sides each.
    ident = torch.zeros(4, dtype=dtype, device=dev)
    ident[3] = 1.0
    q_leaves = [
        x.clone().requires_grad_()
        for x in (quat.normalize(obs), quat.normalize(ident + 0.05 * incr), w, v)
    ]
    nq = b * ARMS
    dq, eq = d[::COORDS][:nq].clone(), e[::COORDS][:nq].clone()
    rq = torch.randn((nq, t, 4), dtype=dtype, device=dev)
    dq, eq, rq = (x.requires_grad_() for x in (dq, eq, rq))
    gq = torch.randn_like(rq)

    def raw_q_fb() -> None:
        x = solve_tridiagonal(dq, eq, rq)
        torch.autograd.grad(x, (dq, eq, rq), grad_outputs=gq)

    def q_fb() -> None:
        u = quaternion_wls(*q_leaves, lam=1.0, s_q=0.3, s_dq=0.05, pair_mask=pm)
        torch.autograd.grad(u, q_leaves, grad_outputs=gq.view(b, ARMS, t, 4))

    methods.append(("raw solve fwd+bwd (q sys)", raw_q_fb))
    methods.append(("quaternion_wls fwd+bwd", q_fb))
    rows = timeit_interleaved(methods, repeats, sync)
    cpu_ms = dict(CPU_MS)
    if wls_only:
        return rows[0][1], rows, cpu_ms
    itemsize = torch.finfo(dtype).bits // 8
    m = int(min(n, max(1, dense_max // (t * t * itemsize))))
    a = torch.diag_embed(d[:m]) + torch.diag_embed(e[:m], 1) + torch.diag_embed(e[:m], -1)
    rm = r[:m, :, None]
    dense_rep = 1 if t >= 1024 else 3
    dense = timeit_interleaved([("dense", lambda: torch.linalg.solve(a, rm))], dense_rep, sync)
    rows.append((f"dense torch.linalg.solve{'*' if m < n else ''}", dense[0][1] * n / m))
    return rows[0][1], rows, cpu_ms


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--dtype", default="float64", choices=["float64", "float32"])
    ap.add_argument("--episodes", type=int, default=64)
    ap.add_argument("--sizes", type=int, nargs="+", default=[128, 512, 2048])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--dense-max-bytes", type=float, default=2e9)
    ap.add_argument(
        "--wls-only",
        action="store_true",
        help="time only the scipy loop, the raw solves and the two whole WLS (no other kernels)",
    )
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    args = ap.parse_args()
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    dtype = getattr(torch, args.dtype)
    dev = args.device
    sync = dev.startswith("cuda")
    b = args.episodes
    n = b * ARMS * COORDS
    print(
        f"device={dev} dtype={args.dtype} systems={b}x{ARMS}x{COORDS}={n} "
        f"torch={torch.__version__} threads={torch.get_num_threads()}"
        + (f" gpu={torch.cuda.get_device_name()}" if sync else "")
        + f" compiled_cpu_wls={rec._compiled_kernels() is not None and not sync}"
    )
    header = f"{'T':>5} {'method':<26} {'ms':>10} {'x scipy':>8} {'ns/frame':>9} {'CPU ms':>9}"
    print(header)
    print("-" * len(header))
    for t in args.sizes:
        base, rows, cpu_ms = bench_size(
            t, b, dtype, dev, args.repeats, args.dense_max_bytes, args.wls_only
        )
        for name, ms in rows:
            cpu = f"{cpu_ms[name]:>9.2f}" if name in cpu_ms else f"{'-':>9}"
            print(
                f"{t:>5} {name:<26} {ms:>10.2f} {ms / base:>8.2f} {ms * 1e6 / (n * t):>9.1f} {cpu}"
            )
        for label, of in (("wall", dict(rows)), ("CPU", cpu_ms)):
            eu = of["euclidean_wls fwd+bwd"] / of["ours fwd+bwd"]
            qu = of["quaternion_wls fwd+bwd"] / of["raw solve fwd+bwd (q sys)"]
            print(
                f"{t:>5} whole WLS / raw solve fwd+bwd, same systems ({label} time): "
                f"euclidean {eu:.2f}x, quaternion {qu:.2f}x (target <= 2)"
            )
        print()
    print("* measured on a subset of systems and scaled linearly to the full batch")
    print("ns/frame: time per frame of one system (constant across T = linear in T)")
    print("CPU ms: best process CPU time (all threads; independent of other processes' load)")


if __name__ == "__main__":
    main()
