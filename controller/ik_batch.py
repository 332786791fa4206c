"""Many IK targets at once: the numerical solver of ``controller.ik`` vectorised over targets.

``controller.ik.solve_many`` (and ``Solver.solve_many``) is the entry point: it checks the arguments
here (``parse``) and runs ``solve_batch`` with the chain's batched kernel and lookup table.

The same method as ``ik.solve`` (errors and Jacobian rows of ``controller.residuals``, a damped
least-squares step with damping ``MU`` times the squared error, the step clamped to the largest joint
motion, coordinates it would carry past a limit pinned there and the step solved again for the others,
the step halved while the error grows, restarts from the chain's lookup table nearest to each target
first, then random ones), run for all targets still searching in one batch per iteration: the chain's
generated forward-kinematics-and-Jacobian kernel (``Chain.source``) is evaluated once over arrays of
configurations instead of once per target over floats, and the damped systems of all targets are
solved together (``_damped_step``: in closed form, by a Cholesky factorisation over arrays of targets,
or by one batched LAPACK solve). The last few targets still searching go to ``ik.solve`` one by one.

Chains with ball joints (whose rotation-vector terms branch per value) are solved target by target
with ``ik.solve`` instead (by ``controller.ik.Solver.solve_many``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from armctl.controller import seeds
from armctl.controller.descent import ACTIVE_ROUNDS, HALVINGS, LAMBDA0, MU, NEAR, SLOW, SLOW_RUN, STATIONARY
from armctl.controller.chain_model import JointKind
from armctl.controller.kinematics import Chain

__all__ = ["BatchResult", "Finish", "Kernel", "TAIL", "compile_kernel", "parse", "solve_batch"]

_CHUNK = 16384  # targets per batch (bounds the memory of one iteration: about 1 kB per target)
# When this few targets are left searching, a batched iteration costs about as much as it does for
# thousands (numpy's fixed cost per call), and the last few hard targets would take hundreds of such
# iterations: they are handed to ``finish`` (the solver target by target) instead.
TAIL = 24
_FREE_HINGE = math.pi  # random restarts of an unlimited hinge within +-this [rad] ...
_FREE_SLIDE = 1.0  # ... and of an unlimited slide [m] (as ``Chain.random``)


@dataclass(frozen=True)
class BatchResult:
    """Outcome of ``solve_many``, one row per target.

    q: solutions or the closest configurations found, shape (M, n), within the limits; success (M,);
    position_error [m] and orientation_error [rad] (0 in mode "position", the tool-axis angle in mode
    "axis"), shape (M,); iterations and restarts per target, shape (M,).
    """

    q: NDArray[np.float64]
    success: NDArray[np.bool_]
    position_error: NDArray[np.float64]
    orientation_error: NDArray[np.float64]
    iterations: NDArray[np.int64]
    restarts: NDArray[np.int64]


Kernel = Callable[[list[NDArray[np.float64]]], tuple]


def compile_kernel(chain: Chain) -> Kernel:
    """The chain's ``fkjac`` kernel compiled over numpy arrays: q as n arrays of shape (m,)
    (a ``controller.ik.Solver`` compiles it once and keeps it)."""
    return chain.array_kernel("fkjac")


def _evaluate(kernel: Kernel, tip: int, q: NDArray[np.float64]) -> tuple[NDArray, NDArray]:
    """The tip pose (12, m) (R_BE row-major, then p_BE: one contiguous row per entry) and the Jacobian
    (m, 6, n) of configurations q (m, n)."""
    m, n = q.shape
    P, J = kernel(list(q.T))[tip]
    pose = np.empty((12, m))
    for k, v in enumerate(P):  # the kernel's constant entries are floats: assignment broadcasts them
        pose[k] = v
    jac = np.empty((m, 6, n))
    for r, row in enumerate(J):
        for k, v in enumerate(row):
            jac[:, r, k] = v
    return pose, jac


def _log_rotation(pose: NDArray[np.float64], G: NDArray[np.float64]) -> tuple[NDArray, NDArray]:
    """Rotation vectors (m, 3) [rad] and angles (m,) of R_BT R_BE^T (``residuals.log_rotation``), from the
    tip poses ``pose`` (12, m) (``_evaluate``) and the target rotations G (3, 3, m), entry by entry over
    all targets (no 3 x 3 products per target)."""
    r = pose[:9]

    def M(i: int, j: int) -> NDArray:  # (R_BT R_BE^T)_ij = sum_k G_ik R_jk
        return G[i, 0] * r[3 * j] + G[i, 1] * r[3 * j + 1] + G[i, 2] * r[3 * j + 2]

    v = np.stack([M(2, 1) - M(1, 2), M(0, 2) - M(2, 0), M(1, 0) - M(0, 1)], axis=1)
    s = 0.5 * np.sqrt(np.einsum("mi,mi->m", v, v))
    c = 0.5 * (M(0, 0) + M(1, 1) + M(2, 2) - 1.0)
    angle = np.arctan2(s, c)
    k = np.where(s < 1e-6, 0.5 + angle * angle / 12.0, 0.5 * angle / np.where(s < 1e-6, 1.0, s))
    w = v * k[:, None]
    near_pi = ~((s > 1e-4) | (c > 0.0))
    for i in np.flatnonzero(near_pi):  # rare: the axis from the symmetric part, as the scalar version does
        from armctl.controller.residuals import log_rotation

        Mi = G[:, :, i] @ r[:, i].reshape(3, 3).T
        wx, wy, wz, a = log_rotation(*Mi.reshape(-1).tolist())
        w[i], angle[i] = (wx, wy, wz), a
    return w, angle


def _errors(mode: str, pose: NDArray, jac: NDArray, goal_p: NDArray, goal_r: NDArray | None,
            tool: NDArray) -> tuple[NDArray, NDArray, NDArray, NDArray]:  # fmt: skip
    """Errors (m, k), rows (m, k, n), position error (m,) [m] and angle (m,) [rad] per target (``residuals``),
    of the tip poses ``pose`` (12, m); ``goal_r``: the target rotations (3, 3, m) (pose) or directions
    (m, 3) (axis)."""
    ep = goal_p - pose[9:].T
    pe = np.sqrt(np.einsum("mi,mi->m", ep, ep))
    if mode == "position":
        return ep, jac[:, :3], pe, np.zeros(len(ep))
    if mode == "pose":
        w, angle = _log_rotation(pose, goal_r)  # type: ignore[arg-type]  # R_BT R_BE^T, B-aligned
        return np.concatenate([ep, w], axis=1), jac, pe, angle
    # axis: the angle from the tool axis a to the direction d along u (a x d), and 0 along v = a x u
    r = pose[:9]
    a = np.stack([r[3 * i] * tool[0] + r[3 * i + 1] * tool[1] + r[3 * i + 2] * tool[2] for i in range(3)], axis=1)
    d = goal_r
    cross = np.cross(a, d)
    s = np.linalg.norm(cross, axis=1)
    angle = np.arctan2(s, np.einsum("mi,mi->m", a, d))
    fallback = np.cross(a, np.where(np.abs(a[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]]))
    u = np.where(s[:, None] > 1e-12, cross / np.where(s > 1e-12, s, 1.0)[:, None], fallback)
    u /= np.linalg.norm(u, axis=1)[:, None]
    v = np.cross(a, u)
    Jw = jac[:, 3:]
    rows = np.concatenate([jac[:, :3], np.einsum("mi,min->mn", u, Jw)[:, None], np.einsum("mi,min->mn", v, Jw)[:, None]],
                          axis=1)  # fmt: skip
    e = np.concatenate([ep, angle[:, None], np.zeros((len(ep), 1))], axis=1)
    return e, rows, pe, angle


# The closed-form 3 x 3 solve of ``_damped_step`` is used where its determinant is at least this fraction of
# the product of the diagonal (Hadamard: at most 1); below it, cancellation eats the digits.
CLOSED_FORM_MIN = 1e-8
# From this many targets on, the other damped systems are solved by a Cholesky factorisation written over
# arrays of targets (``_cholesky_step``): 2x faster than the batched LAPACK solve at 1000 targets and 3.5-4.4x
# at 10,000 (6 x 5 to 6 x 7 Jacobians, one BLAS thread), but slower below a few hundred, where numpy's cost
# per call is most of it.
CHOLESKY_MIN = 300
# A pivot of the Cholesky factorisation under this fraction of its diagonal entry (round-off on a system
# that is singular but for a tiny damping) sends the target's system to LAPACK.
PIVOT_MIN = 1e-12


def _damped_step(rows: NDArray, e: NDArray, lam: NDArray) -> NDArray:
    """Damped least-squares steps (m, n): (J^T J + lam I) dq = J^T e, per target.

    Where J has fewer rows k than joints n, the same step is J^T (J J^T + lam I)^-1 e (the push-through
    identity), a k x k system. With 3 rows (position) that system is solved in closed form (its
    adjugate) over all targets at once: a batched LAPACK solve of the n x n system was a third of
    ``solve_many``'s time. Where the determinant is lost to cancellation (J J^T of rank 1 or 2 with
    almost no damping: under ``CLOSED_FORM_MIN`` of the diagonal's product), those targets' systems go
    to LAPACK. Other shapes: ``_cholesky_step`` for ``CHOLESKY_MIN`` targets or more, LAPACK below."""
    m, k, n = rows.shape
    if k == 3 and n > 3:
        S = np.einsum("mik,mjk->mij", rows, rows)
        S[:, [0, 1, 2], [0, 1, 2]] += lam[:, None]
        a, b, c = S[:, 0, 0], S[:, 0, 1], S[:, 0, 2]
        d, f, g = S[:, 1, 1], S[:, 1, 2], S[:, 2, 2]
        c11, c12, c13 = d * g - f * f, c * f - b * g, b * f - c * d
        c22, c23, c33 = a * g - c * c, b * c - a * f, a * d - b * b
        det = a * c11 + b * c12 + c * c13
        bad = ~(np.abs(det) > CLOSED_FORM_MIN * np.abs(a * d * g))  # nan included
        e0, e1, e2 = e[:, 0], e[:, 1], e[:, 2]
        x = np.stack([c11 * e0 + c12 * e1 + c13 * e2, c12 * e0 + c22 * e1 + c23 * e2,
                      c13 * e0 + c23 * e1 + c33 * e2], axis=1) / np.where(bad, 1.0, det)[:, None]  # fmt: skip
        if bad.any():
            x[bad] = np.linalg.solve(S[bad], e[bad][:, :, None])[:, :, 0]
        return np.einsum("mkn,mk->mn", rows, x)
    if m >= CHOLESKY_MIN:
        return _cholesky_step(rows, e, lam)
    return _lapack_step(rows, e, lam)


def _lapack_step(rows: NDArray, e: NDArray, lam: NDArray) -> NDArray:
    """``_damped_step`` by one batched LAPACK solve of the s x s systems (s = min(k, n), as
    ``_cholesky_step``: with fewer rows than joints the n x n system is singular but for the damping)."""
    k, n = rows.shape[1], rows.shape[2]
    rt = rows.transpose(0, 2, 1)
    if k < n:
        S = rows @ rt
        S[:, np.arange(k), np.arange(k)] += lam[:, None]
        return (rt @ np.linalg.solve(S, e[:, :, None]))[:, :, 0]
    A = rt @ rows
    A[:, np.arange(n), np.arange(n)] += lam[:, None]
    return np.linalg.solve(A, rt @ e[:, :, None])[:, :, 0]


def _cholesky_step(rows: NDArray, e: NDArray, lam: NDArray) -> NDArray:
    """``_damped_step`` by a Cholesky factorisation of the s x s system (s = min(k, n): J^T J + lam I, or
    J J^T + lam I where J has fewer rows than joints) written entry by entry over arrays of all targets:
    every entry of the factor is one contiguous array of m values, so each of its few hundred operations
    is one numpy call for all targets. A target whose pivot falls under ``PIVOT_MIN`` of its diagonal
    entry is solved by LAPACK instead."""
    m, k, n = rows.shape
    R = np.ascontiguousarray(rows.transpose(1, 2, 0))  # (k, n, m): R[r, c] is row r, column c over targets
    E = np.ascontiguousarray(e.T)  # (k, m)
    push = k < n
    s = k if push else n
    S: list[list[NDArray]] = [[] for _ in range(s)]  # the lower triangle, S[i][j] for j <= i
    for i in range(s):
        for j in range(i + 1):
            S[i].append(np.einsum("cm,cm->m", R[i], R[j]) if push else np.einsum("rm,rm->m", R[:, i], R[:, j]))
        S[i][i] = S[i][i] + lam
    b = list(E) if push else list(np.einsum("rim,rm->im", R, E))
    L: list[list[NDArray]] = [[] for _ in range(s)]
    inv: list[NDArray] = []  # 1 / L[j][j]
    bad = np.zeros(m, bool)
    for j in range(s):
        d = S[j][j]
        for p in range(j):
            d = d - L[j][p] * L[j][p]
        bad |= ~(d > PIVOT_MIN * S[j][j])  # nan included
        inv.append(1.0 / np.sqrt(np.where(bad, 1.0, d)))
        for i in range(j, s):
            if i == j:
                L[j].append(1.0 / inv[j])
                continue
            v = S[i][j]
            for p in range(j):
                v = v - L[i][p] * L[j][p]
            L[i].append(v * inv[j])
    y: list[NDArray] = []
    for i in range(s):
        v = b[i]
        for p in range(i):
            v = v - L[i][p] * y[p]
        y.append(v * inv[i])
    x: list[NDArray] = [y[0]] * s
    for i in reversed(range(s)):
        v = y[i]
        for p in range(i + 1, s):
            v = v - L[p][i] * x[p]
        x[i] = v * inv[i]
    X = np.stack(x)  # (s, m)
    dq = np.einsum("cnm,cm->mn", R, X) if push else np.ascontiguousarray(X.T)
    if bad.any():
        idx = np.flatnonzero(bad)
        dq[idx] = _lapack_step(rows[idx], e[idx], lam[idx])
    return dq


def _targets(chain: Chain, targets: ArrayLike, mode: str, axis: ArrayLike | None,
             tool: NDArray) -> tuple[NDArray, NDArray | None]:  # fmt: skip
    """Target positions (M, 3) and rotations (M, 3, 3) (pose) or directions (M, 3) (axis)."""
    t = np.asarray(targets, dtype=float)
    if t.ndim == 3 and t.shape[1:] == (4, 4):
        p, Rt = t[:, :3, 3].copy(), t[:, :3, :3]
    elif t.ndim == 2 and t.shape[1] == 3 and mode != "pose":
        p, Rt = t.copy(), None
    else:
        want = "(M, 4, 4) poses" if mode == "pose" else "(M, 3) positions or (M, 4, 4) poses"
        raise ValueError(f"targets must be {want} in mode {mode!r}; got shape {t.shape}")
    if not np.all(np.isfinite(t)):
        raise ValueError("targets must be finite")
    if mode == "pose":
        return p, Rt
    if mode == "axis":
        if axis is not None:
            d = np.broadcast_to(np.asarray(axis, dtype=float), p.shape).copy()
        elif Rt is not None:
            d = Rt @ tool
        else:
            raise ValueError("mode 'axis' needs axis= (a direction, (3,) or (M, 3)) or (M, 4, 4) pose targets")
        norm = np.linalg.norm(d, axis=1)
        if np.any(~np.isfinite(norm)) or np.any(norm < 1e-9):
            raise ValueError("axis directions must be finite and non-zero")
        return p, d / norm[:, None]
    return p, None


def parse(chain: Chain, targets: ArrayLike, q0: ArrayLike | None, mode: str, axis: ArrayLike | None,
          tool_axis: ArrayLike) -> tuple[NDArray, NDArray | None, NDArray, NDArray]:  # fmt: skip
    """Checked arrays of ``controller.ik.Solver.solve_many``'s arguments: target positions (M, 3),
    rotations (M, 3, 3) (pose) or directions (M, 3) (axis) or None, the unit tool axis (3,) and the
    seeds (M, n). Raises ValueError for malformed input."""
    if mode not in ("pose", "position", "axis"):
        raise ValueError(f"mode must be 'pose', 'position' or 'axis'; got {mode!r}")
    tool = np.asarray(tool_axis, dtype=float).reshape(3)
    tool = tool / np.linalg.norm(tool)
    goal_p, goal_r = _targets(chain, targets, mode, axis, tool)
    M, n = len(goal_p), chain.n
    if q0 is None:
        seeds_q = np.broadcast_to(chain.mid_range(), (M, n)).copy()
    else:
        seeds_q = np.broadcast_to(np.asarray(q0, dtype=float), (M, n)).copy() if np.ndim(q0) == 1 else np.asarray(q0, float)
        if seeds_q.shape != (M, n):
            raise ValueError(f"q0 must have shape ({n},) or ({M}, {n}); got {np.shape(q0)}")
    return goal_p, goal_r, tool, seeds_q


def solve_batch(chain: Chain, kernel: Kernel, table: seeds.Table, max_step: NDArray, tip_index: int, mode: str,
                goal_p: NDArray, goal_r: NDArray | None, tool: NDArray, seeds_q: NDArray,
                limits: tuple[ArrayLike, ArrayLike] | None, position_tolerance: float, orientation_tolerance: float,
                max_iterations: int, max_restarts: int, seed: int,
                finish: Finish | None = None) -> BatchResult:  # fmt: skip
    """The vectorised solve of the arrays ``parse`` returns, in chunks of ``_CHUNK`` targets, with
    the chain's batched ``kernel``, lookup ``table`` and largest step per coordinate ``max_step``
    (a chain without ball joints). ``finish(i, attempts)``, if given, solves target ``i`` by itself once
    no more than ``TAIL`` of a chunk are still searching: ``attempts`` is the number of attempts the
    batch finished (the one it was making is given up), and ``finish`` spends what is left of
    ``max_restarts`` on the whole lookup table's nearest configurations and then random ones."""
    M, n = len(goal_p), chain.n
    lower, upper = chain.lower.copy(), chain.upper.copy()
    if limits is not None:
        lower = np.maximum(lower, np.asarray(limits[0], dtype=float))
        upper = np.minimum(upper, np.asarray(limits[1], dtype=float))
    q_out = np.empty((M, n))
    results = [np.empty(M, bool), np.empty(M), np.empty(M), np.zeros(M, np.int64), np.zeros(M, np.int64)]
    rng = np.random.default_rng(seed)
    for a in range(0, M, _CHUNK):
        b = min(M, a + _CHUNK)
        out = _solve_chunk(chain, kernel, table, tip_index, mode, goal_p[a:b], None if goal_r is None else goal_r[a:b],
                           tool, np.clip(seeds_q[a:b], lower, upper), lower, upper, max_step, position_tolerance,
                           orientation_tolerance, max_iterations, max_restarts, rng,
                           TAIL if finish is not None else 0)  # fmt: skip
        q_out[a:b] = out[0]
        for r, v in zip(results, out[1:-1]):
            r[a:b] = v
        for i in out[-1]:  # the chunk's tail, target by target: solve's answer (a miss polished to its closest)
            g = a + int(i)
            q_out[g], results[0][g], results[1][g], results[2][g], its, results[4][g] = finish(
                g, int(results[4][g]))  # type: ignore[misc]
            results[3][g] += its  # the batch's iterations stay counted: they were made
    return BatchResult(q_out, *results)  # type: ignore[arg-type]


#: ``finish(i, attempts) -> (q, success, position_error, orientation_error, iterations, restarts)``, restarts
#: counted from the seed (the batch's included)
Finish = Callable[[int, int], tuple[NDArray, bool, float, float, int, int]]


def _table_seeds(table: seeds.Table, tip: int, mode: str, goal_p: NDArray, goal_r: NDArray | None, tool: NDArray,
                 count: int) -> NDArray:  # fmt: skip
    """The lookup table's ``count`` configurations nearest each target, nearest first: (m, count, n)
    (``seeds.nearest``, for many targets)."""
    k2 = 1.0 / (table.reach * table.reach)
    w = np.zeros((len(goal_p), 13))
    w[:, :3] = -2.0 * k2 * goal_p
    if mode == "pose":
        w[:, 3:12] = -seeds.ROTATION_WEIGHT * goal_r.reshape(-1, 9)  # type: ignore[union-attr]
    elif mode == "axis":
        w[:, 3:12] = (-2.0 * seeds.ROTATION_WEIGHT * goal_r[:, :, None] * tool[None, None, :]).reshape(-1, 9)  # type: ignore[index]
    w[:, 12] = k2
    d = w @ table.features[tip, :, : seeds.BATCH_ROWS]  # (m, rows)
    count = min(count, d.shape[1])
    idx = np.argpartition(d, count - 1, axis=1)[:, :count]
    order = np.take_along_axis(d, idx, axis=1).argsort(axis=1)
    return table.q[np.take_along_axis(idx, order, axis=1)]


def _step_scale(dq: NDArray, max_step: NDArray) -> NDArray:
    """Per target the factor (<= 1) that keeps its step ``dq`` within the largest motion per coordinate."""
    scale = np.max(np.abs(dq) / max_step, axis=1)
    return np.where(scale > 1.0, 1.0 / np.maximum(scale, 1e-300), 1.0)


def _random(chain: Chain, lower: NDArray, upper: NDArray, rng: np.random.Generator, m: int) -> NDArray:
    lo = np.where(np.isfinite(lower), lower, np.where([j.kind is JointKind.HINGE for j in chain.joints], -_FREE_HINGE, -_FREE_SLIDE))
    hi = np.where(np.isfinite(upper), upper, np.where([j.kind is JointKind.HINGE for j in chain.joints], _FREE_HINGE, _FREE_SLIDE))
    return lo + rng.random((m, len(lo))) * (hi - lo)


def _solve_chunk(chain: Chain, kernel: Kernel, lookup: seeds.Table, tip: int, mode: str, goal_p: NDArray,
                 goal_r: NDArray | None, tool: NDArray, q: NDArray, lower: NDArray, upper: NDArray, max_step: NDArray, tol_p: float, tol_r: float,
                 max_it: int, max_restarts: int, rng: np.random.Generator, tail: int = 0) -> tuple[NDArray, ...]:  # fmt: skip
    """The batched search of one chunk; the last item returned is the indices still searching when no
    more than ``tail`` of them were (their best so far in the other items), empty with ``tail`` 0."""
    m = len(goal_p)
    nearest = min(seeds.NEAREST, max_restarts)
    table = np.empty((m, nearest, chain.n))  # the table's nearest configurations per target, filled at its first restart
    best_q, best_cost = q.copy(), np.full(m, np.inf)
    best_pe, best_re = np.full(m, np.inf), np.full(m, np.inf)
    done = np.zeros(m, bool)
    iterations = np.zeros(m, np.int64)
    restarts = np.zeros(m, np.int64)
    it = np.zeros(m, np.int64)  # iterations of the present attempt
    slow = np.zeros(m, np.int64)
    cur = q.copy()

    # the target rotations entry by entry, (3, 3, m) (``_log_rotation``); directions (m, 3) as they are
    goals_r = np.ascontiguousarray(goal_r.transpose(1, 2, 0)) if mode == "pose" else goal_r  # type: ignore[union-attr]

    def evaluate(idx: NDArray, qs: NDArray) -> tuple[NDArray, ...]:
        pose, jac = _evaluate(kernel, tip, qs)
        g = None if goals_r is None else (goals_r[:, :, idx] if mode == "pose" else goals_r[idx])
        e, rows, pe, re = _errors(mode, pose, jac, goal_p[idx], g, tool)
        return e, rows, np.einsum("mk,mk->m", e, e), pe, re

    active = np.arange(m)
    e, rows, cost, pe, re = evaluate(active, cur)
    while active.size:
        # keep the best so far; converged targets leave the batch
        better = cost < best_cost[active]
        best_cost[active] = np.where(better, cost, best_cost[active])
        best_q[active] = np.where(better[:, None], cur, best_q[active])
        best_pe[active] = np.where(better, pe, best_pe[active])
        best_re[active] = np.where(better, re, best_re[active])
        ok = (pe <= tol_p) & (re <= tol_r)
        best_q[active[ok]], best_pe[active[ok]], best_re[active[ok]] = cur[ok], pe[ok], re[ok]
        done[active[ok]] = True
        ended = ok | (it[active] >= max_it) | (slow[active] >= SLOW_RUN)
        # an attempt that ended unconverged restarts from the table, then at random, while restarts remain
        again = ended & ~ok & (restarts[active] < max_restarts)
        if again.any():
            ia = active[again]
            k = restarts[ia]
            fresh = _random(chain, lower, upper, rng, len(ia))
            first = ia[k == 0]
            if first.size and nearest:
                table[first] = _table_seeds(lookup, tip, mode, goal_p[first], None if goal_r is None else goal_r[first],
                                            tool, nearest)  # fmt: skip
            from_table = k < nearest
            fresh[from_table] = table[ia[from_table], k[from_table]]
            cur[again] = np.clip(fresh, lower, upper)
            restarts[ia] += 1
            it[ia] = 0
            slow[ia] = 0
            e2, rows2, cost2, pe2, re2 = evaluate(ia, cur[again])
            e[again], rows[again], cost[again], pe[again], re[again] = e2, rows2, cost2, pe2, re2
        keep = ~ended | again
        active, cur, e, rows, cost, pe, re = active[keep], cur[keep], e[keep], rows[keep], cost[keep], pe[keep], re[keep]
        if not active.size:
            break
        if active.size <= tail and m > tail:
            return best_q, done, best_pe, best_re, iterations, restarts, active
        # one damped least-squares iteration for every target still searching
        lam = MU * cost + max(LAMBDA0, 1e-12)
        dq = _damped_step(rows, e, lam)
        # Coordinates the step carries past a limit are pinned there (for the rest of the iteration, as
        # ``descent.descend`` keeps its frozen set) and the step solved again for the others.
        frozen = np.zeros(dq.shape, bool)
        fixed = np.zeros(dq.shape)  # the pinned coordinates' steps
        alpha = _step_scale(dq, max_step)
        for _ in range(ACTIVE_ROUNDS - 1):
            y = cur + alpha[:, None] * dq
            hit = ((y < lower) | (y > upper)) & ~frozen
            h = np.flatnonzero(hit.any(axis=1))  # only these targets' steps change
            if not h.size:
                break
            hit_h = hit[h]
            fixed[h] = np.where(hit_h, (np.where(y[h] < lower, lower, upper) - cur[h]) / alpha[h, None], fixed[h])
            frozen[h] |= hit_h
            fz, fx, rows_h = frozen[h], fixed[h], rows[h]
            e_free = e[h] - np.einsum("mkn,mn->mk", rows_h, np.where(fz, fx, 0.0))
            dq[h] = np.where(fz, fx, _damped_step(rows_h * ~fz[:, None, :], e_free, lam[h]))
            alpha[h] = _step_scale(dq[h], max_step)
        it[active] += 1
        iterations[active] += 1
        # halve the step while the cost grows (``HALVINGS`` times); no descent ends the attempt
        trial_q = np.clip(cur + alpha[:, None] * dq, lower, upper)
        et, rowst, costt, pet, ret = evaluate(active, trial_q)
        for _ in range(HALVINGS):
            worse = costt >= cost
            if not worse.any():
                break
            alpha = np.where(worse, 0.5 * alpha, alpha)
            trial_q[worse] = np.clip(cur[worse] + alpha[worse, None] * dq[worse], lower, upper)
            ew, roww, costw, pew, rew = evaluate(active[worse], trial_q[worse])
            et[worse], rowst[worse], costt[worse], pet[worse], ret[worse] = ew, roww, costw, pew, rew
        descent = costt < cost
        slow[active] = np.where(descent & ~((costt > SLOW * cost) & (costt > NEAR)), 0, slow[active] + 1)
        stuck = ~descent | (alpha * np.max(np.abs(dq), axis=1) < STATIONARY)
        slow[active[stuck]] = SLOW_RUN  # a local minimum: the attempt ends
        cur = np.where(descent[:, None], trial_q, cur)
        e = np.where(descent[:, None], et, e)
        rows = np.where(descent[:, None, None], rowst, rows)
        cost, pe, re = np.where(descent, costt, cost), np.where(descent, pet, pe), np.where(descent, ret, re)
    return best_q, done, best_pe, best_re, iterations, restarts, active[:0]
