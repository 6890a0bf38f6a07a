"""Blocked, nested cross-validated ridge regression from shared block Gram matrices.

The score of a candidate design is how well it predicts the targets out of sample. Frames are
split into ``B`` contiguous blocks in time (never shuffled: neighbouring frames are nearly copies
of each other, and shuffled folds reward overfitting). Each block is held out once (the *outer*
fold); the ridge penalty of that fold is chosen by an *inner* blocked CV on the remaining blocks
(grouped into ``S`` contiguous inner folds), then the model is refitted on all remaining blocks
and scored on the held-out one.

Everything needed is a sum over frames, so it is accumulated once per block: the Gram matrix
``G_b = X_b^T X_b``, the cross products ``C_b = X_b^T Y_b`` and ``s_b = sum(Y_b^2)``. The Gram
of any training set is a sum of block Grams, and the residual sum of squares of any coefficients
on a block is ``s_b - 2 <beta, C_b> + <beta, G_b beta>``; so every fit (all outer and inner folds,
penalties and candidates) is one small solve, and no residual is computed from rows.
:func:`cv_curve` runs the sums, the inner selection and the outer fits as compiled loops
(:mod:`openh_kin.sync._kernels`; the designs have about 8 columns, too few for batched numpy
calls to pay their overhead); :func:`block_stats` and :func:`select_penalties` are the same
arithmetic in numpy, the oracle of those loops. :func:`cv_curve_naive` computes the same
numbers the slow way (a fresh fit per candidate, fold, inner fold, penalty and target, residuals
from the rows); it is the oracle of the tests and the baseline of ``tools/bench_sync.py``.

The penalty added to a training Gram is ``lambda * N * P``, with ``N`` the number of frames of
the whole problem (so removing a block does not change the penalty) and ``P`` the identity
except on the intercept (column 0), which is penalised only by a tiny ``1e-9``.

Targets may be missing per frame (a landmark not detected): targets with the same availability
share Grams, and :func:`merge_masks` lets nearly identical patterns share them too (a merged
group uses the frames where all its members are available).
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "BlockStats",
    "CVResult",
    "block_ids",
    "block_stats",
    "cv_curve",
    "cv_curve_naive",
    "heldout_predictions",
    "inner_folds_of",
    "insample_predictions",
    "mask_groups",
    "merge_masks",
]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

_JITTER = 1e-9
"""Relative ridge on the (otherwise unpenalised) intercept."""
_ABS_JITTER = 1e-12
"""Absolute ridge on every coefficient, so an empty training set is solvable (coefficients 0)."""


def block_ids(n: int, folds: int) -> IntArray:
    """``(n,)`` block of each of ``n`` time-ordered frames (``folds`` contiguous blocks)."""
    return ((np.arange(n, dtype=np.int64) * folds) // max(n, 1)).astype(np.int64)


def inner_folds_of(folds: int, outer: int, inner: int) -> list[IntArray]:
    """The inner folds of outer fold ``outer``.

    The other blocks, in time order, split into ``inner`` contiguous groups (fewer when there
    are fewer blocks).
    """
    rest = np.array([b for b in range(folds) if b != outer], dtype=np.int64)
    return [g for g in np.array_split(rest, min(inner, rest.size)) if g.size]


def mask_groups(mask: BoolArray) -> list[IntArray]:
    """Columns of ``mask`` ``(N, D)`` grouped by identical availability, in first-seen order."""
    groups: dict[bytes, list[int]] = {}
    for d in range(mask.shape[1]):
        groups.setdefault(mask[:, d].tobytes(), []).append(d)
    return [np.asarray(v, dtype=np.int64) for v in groups.values()]


def merge_masks(mask: BoolArray, min_keep: float = 0.9) -> BoolArray:
    """Availability ``(N, D)`` with nearly identical columns merged to their intersection.

    Columns are taken by decreasing availability; a column joins the first group whose
    intersection with it keeps at least ``min_keep`` of both the group's frames and its own,
    else starts a group. Merged columns become the group's intersection, so they share one Gram.
    ``min_keep = 1`` merges only identical columns.
    """
    m = np.asarray(mask, dtype=bool)
    order = np.argsort(-m.sum(axis=0), kind="stable")
    groups: list[tuple[BoolArray, list[int]]] = []
    for d in order:
        col = m[:, d]
        n_col = int(col.sum())
        for gi, (gm, members) in enumerate(groups):
            inter = gm & col
            n_in = int(inter.sum())
            if n_in >= min_keep * int(gm.sum()) and n_in >= min_keep * n_col:
                groups[gi] = (inter, [*members, int(d)])
                break
        else:
            groups.append((col.copy(), [int(d)]))
    out = np.zeros_like(m)
    for gm, members in groups:
        out[:, members] = gm[:, None]
    return out


@dataclass(frozen=True, eq=False)
class BlockStats:
    """Per-block sums of one problem (``K`` candidate designs, shared targets).

    Attributes:
        groups: Target columns of each availability group.
        gram: ``(K, Gn, B, p, p)`` ``X_b^T X_b`` over the group's available frames of block ``b``.
        cross: ``(K, Gn, B, p, Dm)`` ``X_b^T Y_b`` (unused target slots are zero).
        ss: ``(Gn, B, Dm)`` ``sum(Y_b^2)``.
        count: ``(Gn, B)`` frames.
        n_frames: ``N``, frames of the whole problem (the penalty scale).
    """

    groups: list[IntArray]
    gram: FloatArray
    cross: FloatArray
    ss: FloatArray
    count: FloatArray
    n_frames: int

    @property
    def folds(self) -> int:
        """Blocks ``B``."""
        return int(self.count.shape[1])


def block_stats(xk: FloatArray, y: FloatArray, mask: BoolArray, folds: int) -> BlockStats:
    """Accumulate :class:`BlockStats` of designs ``xk`` ``(K, N, p)``, targets ``y`` ``(N, D)``."""
    k, n, p = xk.shape
    blk = block_ids(n, folds)
    groups = mask_groups(mask)
    dm = max((g.size for g in groups), default=0)
    gram = np.zeros((k, len(groups), folds, p, p))
    cross = np.zeros((k, len(groups), folds, p, dm))
    ss = np.zeros((len(groups), folds, dm))
    cnt = np.zeros((len(groups), folds))
    for gi, cols in enumerate(groups):
        m = mask[:, cols[0]]
        for b in range(folds):
            sel = np.flatnonzero(m & (blk == b))
            if sel.size == 0:
                continue
            xs = xk[:, sel]
            xst = xs.transpose(0, 2, 1)
            ys = y[np.ix_(sel, cols)]
            gram[:, gi, b] = np.matmul(xst, xs)
            cross[:, gi, b, :, : cols.size] = np.matmul(xst, ys)
            ss[gi, b, : cols.size] = np.sum(ys * ys, axis=0)
            cnt[gi, b] = sel.size
    return BlockStats(groups, gram, cross, ss, cnt, n)


def _penalty(p: int) -> FloatArray:
    d = np.ones(p)
    d[0] = _JITTER
    return np.diag(d)


def _solve_sse(
    st: BlockStats,
    ks: slice | IntArray,
    train_out: FloatArray,
    test: FloatArray,
    lam: FloatArray,
) -> FloatArray:
    """SSE of fits ``j`` (blocks ``train_out[j] == 1`` left out) on test blocks ``test[j]``.

    Args:
        st: The block sums.
        ks: Candidates.
        train_out: ``(J, B)`` 1 where a block is left out of fit ``j``.
        test: ``(J, B)`` 1 where a block is scored by fit ``j``.
        lam: ``(..., J)`` penalty of each fit, broadcast against the candidates ``(k, J)`` or
            ``(L, J)`` (see callers).

    Returns:
        ``(k, Gn, J, L, Dm)`` SSE per group and target slot (unused slots are 0).
    """
    gram = st.gram[ks]
    cross = st.cross[ks]
    p = gram.shape[-1]
    keep = 1.0 - train_out  # (J, B)
    g_tr = np.einsum("jb,kgbpq->kgjpq", keep, gram)
    c_tr = np.einsum("jb,kgbpd->kgjpd", keep, cross)
    g_te = np.einsum("jb,kgbpq->kgjpq", test, gram)
    c_te = np.einsum("jb,kgbpd->kgjpd", test, cross)
    s_te = np.einsum("jb,gbd->gjd", test, st.ss)  # (Gn, J, Dm)
    reg = _penalty(p) * float(st.n_frames) + 0.0
    # lam: (k, J, L)
    a = g_tr[:, :, :, None] + lam[:, None, :, :, None, None] * reg + _ABS_JITTER * np.eye(p)
    rhs = np.broadcast_to(c_tr[:, :, :, None], (*a.shape[:4], p, c_tr.shape[-1]))
    beta = np.linalg.solve(a, rhs)
    quad = np.sum(beta * np.matmul(g_te[:, :, :, None], beta), axis=-2)
    lin = np.sum(beta * c_te[:, :, :, None], axis=-2)
    return np.asarray(s_te[None, :, :, None] - 2.0 * lin + quad)  # (k, Gn, J, L, Dm)


def _outer_sse(st: BlockStats, ks: IntArray, lam: FloatArray) -> FloatArray:
    """Held-out SSE of the outer fits: ``(k, Gn, B, Dm)``; ``lam`` ``(k, B)`` per outer fold.

    The same as :func:`_solve_sse` with one fit per held-out block, with the training sums
    taken as totals minus the block.
    """
    gram = st.gram[ks]  # (k, Gn, B, p, p)
    cross = st.cross[ks]
    p = gram.shape[-1]
    g_tr = gram.sum(axis=2, keepdims=True) - gram
    c_tr = cross.sum(axis=2, keepdims=True) - cross
    reg = _penalty(p) * float(st.n_frames)
    a = g_tr + lam[:, None, :, None, None] * reg + _ABS_JITTER * np.eye(p)
    beta = np.linalg.solve(a, c_tr)  # (k, Gn, B, p, Dm)
    quad = np.sum(beta * np.matmul(gram, beta), axis=-2)
    lin = np.sum(beta * cross, axis=-2)
    return np.asarray(st.ss[None] - 2.0 * lin + quad)


@functools.lru_cache(maxsize=64)
def _inner_design(folds: int, inner: int) -> tuple[FloatArray, FloatArray, IntArray]:
    """The inner fits of every outer fold (cached, read-only).

    Returns ``(J, B)`` 1 where fit ``j`` leaves a block out, ``(J, B)`` 1 where it scores one,
    and ``(J,)`` the outer fold of each fit.
    """
    outs, tests, owner = [], [], []
    for f in range(folds):
        for g in inner_folds_of(folds, f, inner):
            o = np.zeros(folds)
            o[f] = 1.0
            o[g] = 1.0
            t = np.zeros(folds)
            t[g] = 1.0
            outs.append(o)
            tests.append(t)
            owner.append(f)
    arrays = np.asarray(outs), np.asarray(tests), np.asarray(owner, dtype=np.int64)
    for a in arrays:
        a.flags.writeable = False
    return arrays


def select_penalties(
    st: BlockStats, at: int | slice | IntArray, penalties: Sequence[float], inner: int
) -> IntArray:
    """Penalty index per outer fold by inner blocked CV: ``(k, B)`` for the candidates ``at``."""
    lam = np.asarray(penalties, dtype=np.float64)
    outs, tests, owner = _inner_design(st.folds, inner)
    ks = np.atleast_1d(np.arange(st.gram.shape[0])[at])
    lam_j = np.broadcast_to(lam[None, None, :], (ks.size, outs.shape[0], lam.size))
    sse = _solve_sse(st, ks, outs, tests, lam_j).sum(axis=(1, 4))  # (k, J, L)
    inner_err = np.zeros((ks.size, st.folds, lam.size))
    for e, f in enumerate(owner):
        inner_err[:, f] += sse[:, e]
    return np.asarray(np.argmin(inner_err, axis=2), dtype=np.int64)


def _result(b_sse: FloatArray, b_cnt: IntArray, chosen: IntArray) -> CVResult:
    t_sse = b_sse.sum(axis=2)
    t_cnt = b_cnt.sum(axis=1)
    sse = t_sse.sum(axis=1)
    n_scored = int(t_cnt.sum())
    return CVResult(sse / max(n_scored, 1), sse, chosen, n_scored, t_sse, t_cnt, b_sse, b_cnt)


@dataclass(frozen=True)
class CVResult:
    """Blocked nested-CV error of each candidate design.

    Attributes:
        error: ``(K,)`` mean squared held-out error per scored value (target units squared).
        sse: ``(K,)`` the summed squared errors.
        penalty_index: ``(K, B)`` penalty chosen by the inner CV for each outer fold.
        n_scored: Held-out (frame, target) values summed (the same for every candidate).
        target_sse: ``(K, D)`` held-out sum of squared errors of each target.
        target_count: ``(D,)`` held-out values of each target.
        block_sse: ``(K, D, B)`` the same per held-out block (0 for blocks not scored).
        block_count: ``(D, B)``.
    """

    error: FloatArray
    sse: FloatArray
    penalty_index: IntArray
    n_scored: int
    target_sse: FloatArray
    target_count: IntArray
    block_sse: FloatArray
    block_count: IntArray


def cv_curve(
    xk: FloatArray,
    y: FloatArray,
    mask: BoolArray,
    *,
    folds: int,
    penalties: Sequence[float],
    inner: int = 4,
    select_at: int | None = None,
    score_ends: bool = True,
) -> CVResult:
    """Blocked nested-CV ridge error of each of ``K`` candidate designs.

    Args:
        xk: ``(K, N, p)`` design per candidate, column 0 the intercept; frames in time order,
            the same ``N`` frames for every candidate.
        y: ``(N, D)`` targets (any value where ``mask`` is false).
        mask: ``(N, D)`` availability.
        folds: Contiguous blocks ``B`` (>= 3).
        penalties: Ridge penalties ``lambda`` tried by the inner CV.
        inner: Inner folds per outer fold (contiguous groups of the other blocks, >= 2).
        score_ends: Hold out and score the first and last block too (by default they are
            only training data: predicting them is extrapolation).
        select_at: ``None``: the penalty of each outer fold is chosen by inner CV at every
            candidate (fully nested). An index ``i``: chosen once at candidate ``i`` and used for
            every candidate (the curve then compares candidates at equal penalties).
        chunk: Candidates per batched solve.

    Returns:
        :class:`CVResult`.
    """
    from openh_kin.sync import _kernels

    k_all, n, _ = xk.shape
    yz = np.ascontiguousarray(np.where(mask, y, 0.0), dtype=np.float64)
    groups = mask_groups(mask)
    gcols = np.full((len(groups), max((g.size for g in groups), default=1)), -1, dtype=np.int64)
    gmask = np.zeros((len(groups), n), dtype=np.uint8)
    for gi, cols in enumerate(groups):
        gcols[gi, : cols.size] = cols
        gmask[gi] = mask[:, cols[0]]
    blk = block_ids(n, folds)
    gram, cross, ss, cnt = _kernels.block_sums(
        np.ascontiguousarray(xk, dtype=np.float64), yz, gmask, gcols, blk, folds
    )
    lam = np.asarray(penalties, dtype=np.float64)
    scored = np.ones(folds)
    if not score_ends:
        scored[[0, folds - 1]] = 0.0
    outs, tests, owner = _inner_design(folds, inner)
    sel = (gram, cross, ss, gcols)
    fit = (lam, float(n), _JITTER, _ABS_JITTER)
    if select_at is None:
        chosen = np.stack(
            [_kernels.select(*sel, k, *fit, outs, tests, owner) for k in range(k_all)]
        )
    else:
        fixed = _kernels.select(*sel, int(select_at), *fit, outs, tests, owner)
        chosen = np.ascontiguousarray(np.broadcast_to(fixed, (k_all, folds)))
    b_sse = _kernels.outer_sse(*sel, y.shape[1], lam, chosen, *fit[1:], scored)
    b_cnt = np.zeros((y.shape[1], folds), dtype=np.int64)
    for gi, cols in enumerate(groups):
        b_cnt[cols] = (cnt[gi] * scored).astype(np.int64)[None, :]
    return _result(b_sse, b_cnt, chosen)


def _fit(x: FloatArray, y: FloatArray, lam: float, n_frames: int) -> FloatArray:
    p = x.shape[1]
    a = x.T @ x + lam * n_frames * _penalty(p) + _ABS_JITTER * np.eye(p)
    return np.asarray(np.linalg.solve(a, x.T @ y))


def cv_curve_naive(
    xk: FloatArray,
    y: FloatArray,
    mask: BoolArray,
    *,
    folds: int,
    penalties: Sequence[float],
    inner: int = 4,
    select_at: int | None = None,
    score_ends: bool = True,
) -> CVResult:
    """:func:`cv_curve` the slow way (reference only).

    A fresh ridge fit for every candidate, fold, inner fold, penalty and target, residuals from
    the rows, no shared Gram matrices.
    """
    k_all, n, _ = xk.shape
    blk = block_ids(n, folds)

    def select(x: FloatArray) -> list[int]:
        best = []
        for f in range(folds):
            err = np.zeros(len(penalties))
            for li, lam in enumerate(penalties):
                for g in inner_folds_of(folds, f, inner):
                    for d in range(y.shape[1]):
                        out = np.isin(blk, g) | (blk == f)
                        tr = mask[:, d] & ~out
                        te = mask[:, d] & np.isin(blk, g)
                        beta = _fit(x[tr], y[tr, d], lam, n)
                        err[li] += float(np.sum((y[te, d] - x[te] @ beta) ** 2))
            best.append(int(np.argmin(err)))
        return best

    fixed = None if select_at is None else select(xk[select_at])
    chosen = np.empty((k_all, folds), dtype=np.int64)
    b_sse = np.zeros((k_all, y.shape[1], folds))
    b_cnt = np.zeros((y.shape[1], folds), dtype=np.int64)
    for k in range(k_all):
        x = xk[k]
        best = fixed if fixed is not None else select(x)
        for f in range(folds):
            if not score_ends and f in (0, folds - 1):
                continue
            for d in range(y.shape[1]):
                tr = mask[:, d] & (blk != f)
                te = mask[:, d] & (blk == f)
                beta = _fit(x[tr], y[tr, d], penalties[best[f]], n)
                b_sse[k, d, f] = float(np.sum((y[te, d] - x[te] @ beta) ** 2))
                b_cnt[d, f] = int(te.sum())
        chosen[k] = best
    return _result(b_sse, b_cnt, chosen)


def heldout_predictions(
    x: FloatArray,
    y: FloatArray,
    mask: BoolArray,
    *,
    folds: int,
    penalties: Sequence[float],
    inner: int = 4,
) -> FloatArray:
    """Out-of-fold predictions ``(N, D)`` of one design ``x`` ``(N, p)``.

    Nested as in :func:`cv_curve`: every frame is predicted by the model fitted without its
    block (targets are predicted also where ``mask`` is false).
    """
    n = x.shape[0]
    yz = np.where(mask, y, 0.0)
    st = block_stats(x[None], yz, mask, folds)
    best = select_penalties(st, 0, penalties, inner)[0]
    blk = block_ids(n, folds)
    pred = np.zeros(y.shape)
    for f in range(folds):
        lam = float(np.asarray(penalties)[best[f]])
        te = blk == f
        for cols in st.groups:
            tr = mask[:, cols[0]] & ~te
            beta = _fit(x[tr], yz[np.ix_(tr, cols)], lam, n)
            pred[np.ix_(te, cols)] = x[te] @ beta
    return pred


def insample_predictions(
    x: FloatArray,
    y: FloatArray,
    mask: BoolArray,
    *,
    folds: int,
    penalties: Sequence[float],
    inner: int = 4,
) -> FloatArray:
    """In-sample predictions ``(N, D)`` of one design ``x`` ``(N, p)``: one fit on all frames.

    The penalty is the one the blocked CV over ``folds`` blocks prefers (the least summed
    held-out error over the outer folds); targets are predicted also where ``mask`` is false.
    """
    n = x.shape[0]
    yz = np.where(mask, y, 0.0)
    st = block_stats(x[None], yz, mask, folds)
    lam_all = np.asarray(penalties, dtype=np.float64)
    sse = [float(_outer_sse(st, np.array([0]), np.full((1, folds), lam)).sum()) for lam in lam_all]
    lam = float(lam_all[int(np.argmin(sse))])
    pred = np.zeros(y.shape)
    for cols in st.groups:
        tr = mask[:, cols[0]]
        beta = _fit(x[tr], yz[np.ix_(tr, cols)], lam, n)
        pred[:, cols] = x @ beta
    return pred
