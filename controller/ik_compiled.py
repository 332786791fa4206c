"""The IK's attempt (``controller.descent.descend``) compiled to machine code with numba.

Needs the optional extra ``armctl[fast]`` (numba); ``controller.ik`` imports this module
only then (``controller.ik.compiled_attempts``), and runs each attempt of a one-goal,
unweighted solve here (hinges, slides and ball joints) instead of in the interpreter: the
same method step for step (the error and Jacobian of ``controller.residuals``, the damped
normal equations of ``controller.lsq`` with its SVD fallback, the active set, the clipped and
halved step, the stall and stationary tests, the constants of ``controller.descent``),
written as loops over the chain's fixed transforms rather than generated straight-line code,
so one compiled function serves every chain. The restarts, the lookup table and the time
budget stay in ``controller.ik``; an attempt is not interrupted by the deadline (it is
bounded by ``max_iterations``: tens of microseconds here; ``controller.ik`` keeps solves with a
time budget on a fake clock or with long attempts in the interpreter).

The results agree with the interpreter's to rounding: the sums run in another order, so a
descent that ends on a knife edge (a step accepted or refused by 1e-16) may go another way.
The machine code is cached on disk by numba (beside this file, or in numba's user cache
where that is not writable): only the first run on a machine compiles (about 20 s on a
2-core machine; a line on stderr says so), later processes load it (about 0.2 s, after numba's
own import, about as much).
"""

from __future__ import annotations

import math
import os
import sys
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from numba import njit
from numpy.typing import NDArray

from armctl.controller import chain_kernel, descent, ik_limits, lsq, residuals
from armctl.controller.chain_model import JointKind
from armctl.controller.descent import Attempt, Settings
from armctl.controller.ik_limits import ChainData
from armctl.controller.kinematics import Chain
from armctl.controller.residuals import Goal

__all__ = ["Compiled", "applies", "nearest"]

_MODES = {"pose": 0, "position": 1, "axis": 2}
_KINDS = {JointKind.HINGE: 0, JointKind.SLIDE: 1, JointKind.BALL: 2}
# The method's constants, read once (numba freezes globals into the machine code)
MU, LAMBDA0, HALVINGS, POLISH_HALVINGS = descent.MU, descent.LAMBDA0, descent.HALVINGS, descent._POLISH_HALVINGS  # noqa: SLF001
SLOW, SLOW_RUN, NEAR, STATIONARY, ROUNDS = descent.SLOW, descent.SLOW_RUN, descent.NEAR, descent.STATIONARY, descent.ACTIVE_ROUNDS
NEAR_SINGULAR = descent._NEAR_SINGULAR  # noqa: SLF001
SVD_EPS, SVD_DAMP = lsq.SVD_EPS, lsq.SVD_DAMP
INSIDE = ik_limits._INSIDE  # noqa: SLF001
jit = njit(cache=True, nogil=True, error_model="numpy")


def applies(chain: Chain, goals: Sequence[Goal]) -> bool:
    """Whether the compiled attempt serves these goals: one goal, unweighted (several goals and
    weights stay in the interpreter)."""
    return len(goals) == 1 and goals[0].w is None


class Compiled:
    """One tip of a chain on the compiled attempt (a ``controller.ik.Solver`` keeps one per tip):
    ``bind(goal, data, settings)`` gives f(q, settings, polish=False) -> Attempt, which is
    ``controller.descent.descend`` for that goal within the limits of ``data``."""

    def __init__(self, chain: Chain, tip: int) -> None:
        links = chain._links  # noqa: SLF001 (the chain's geometry, as its own kernels read it)
        parent_link, tip_X = chain._tip_frames[tip]  # noqa: SLF001
        self.n = chain.n
        self.ints = np.array([[lk.parent for lk in links], [_KINDS[lk.joint.kind] for lk in links],
                              [lk.joint.index for lk in links]], dtype=np.int64).reshape(3, len(links))  # fmt: skip
        self.X_PJ = np.array([lk.X_PJ for lk in links], dtype=np.float64).reshape(len(links), 12)
        self.tip_parent = int(parent_link)
        self.tip_X = np.array(tip_X, dtype=np.float64)
        self._limits: tuple[Any, ...] = (None,)

    def bind(self, goal: Goal, data: ChainData, s: Settings) -> Callable[..., Attempt]:
        """f(q, settings, polish=False) -> Attempt for this goal within ``data``'s limits; its tolerances,
        iterations and rest configuration are those of ``s`` (a solve's: the same for every attempt)."""
        mode = _MODES[goal.mode]
        g = np.zeros(15)  # p_BT, the tool axis, then R_BT row-major (pose) or the direction d (axis)
        g[:3] = goal.p
        if goal.mode == "pose":
            g[6:15] = goal.R
        elif goal.mode == "axis":
            g[3:6], g[6:9] = goal.tool, goal.R
        cache = self._limits  # the limits in the kernel's form, kept for the chain's own (unnarrowed) limits;
        if cache[0] is not data:  # replaced whole, read once (Solvers may be shared between threads)
            cache = self._limits = (data, np.array(data.lower), np.array(data.upper), np.array(data.max_step),
                                    np.array(data.balls, dtype=np.float64).reshape(len(data.balls), 2),
                                    0.0 if data.uniform_step is None else float(data.uniform_step))  # fmt: skip
        _, lower, upper, max_step, balls, uniform = cache
        ints, X_PJ, tip_parent, tip_X, n = self.ints, self.X_PJ, self.tip_parent, self.tip_X, self.n
        has_rest = s.rest is not None
        rest_q = np.array(s.rest, dtype=np.float64) if has_rest else np.zeros(n)
        # the argument types fixed (an int tolerance would make numba compile another version)
        tol_p, tol_r, max_it, gain = float(s.position_tolerance), float(s.orientation_tolerance), int(s.max_iterations), float(s.rest_gain)
        out = np.empty(n)

        def run(q: Sequence[float], _: Settings, polish: bool = False) -> Attempt:
            cost, pe, re, it, ok = descend(ints, X_PJ, tip_parent, tip_X, mode, g, lower, upper, balls, max_step, uniform,
                                           np.array(q, dtype=np.float64), tol_p, tol_r, max_it, rest_q, has_rest, gain,
                                           polish, out)  # fmt: skip
            return Attempt(out.tolist(), cost, pe, re, it, ok)

        return run


def nearest(w: NDArray[np.float32], features: NDArray[np.float32], k: int) -> NDArray[np.int64]:
    """``controller.seeds.nearest``'s selection, compiled: the indices of the k smallest ``w @ features``, smallest first."""
    out = np.zeros(k, np.int64)
    _nearest(w, features, k, out)
    return out


# ---- the compiled functions -------------------------------------------------------------------


@jit
def compose(A: Any, X: Any, out: Any) -> None:  # out = A @ X, 12-entry layout (R row-major, p)
    for i in range(3):
        a0, a1, a2 = A[3 * i], A[3 * i + 1], A[3 * i + 2]
        for j in range(3):
            out[3 * i + j] = a0 * X[j] + a1 * X[3 + j] + a2 * X[6 + j]
        out[9 + i] = a0 * X[9] + a1 * X[10] + a2 * X[11] + A[9 + i]


@jit
def fkjac(ints: Any, X_PJ: Any, tip_parent: int, tip_X: Any, q: Any, F: Any, Mv: Any, B: Any, E: Any, J: Any) -> None:
    """Tip pose E (12) and Jacobian J (6, n) at q; F, Mv: per link the joint frame and the moved frame,
    B: a ball joint's left Jacobian J_l (row-major)."""
    for i in range(X_PJ.shape[0]):
        p = ints[0, i]
        if p < 0:
            F[i, :] = X_PJ[i, :]
        else:
            compose(Mv[p], X_PJ[i], F[i])
        x = q[ints[2, i]]
        if ints[1, i] == 0:  # hinge: X_BJ @ Rz(x)
            c, s = math.cos(x), math.sin(x)
            for r in range(3):
                a, b = F[i, 3 * r], F[i, 3 * r + 1]
                Mv[i, 3 * r] = c * a + s * b
                Mv[i, 3 * r + 1] = c * b - s * a
                Mv[i, 3 * r + 2] = F[i, 3 * r + 2]
                Mv[i, 9 + r] = F[i, 9 + r]
        elif ints[1, i] == 1:  # slide: along the joint's z
            for r in range(9):
                Mv[i, r] = F[i, r]
            for r in range(3):
                Mv[i, 9 + r] = F[i, 9 + r] + x * F[i, 3 * r + 2]
        else:  # ball: X_BJ @ R(r), r the rotation vector
            j = ints[2, i]
            t = rotvec_terms(q[j], q[j + 1], q[j + 2])
            for r in range(3):
                for c in range(3):
                    Mv[i, 3 * r + c] = F[i, 3 * r] * t[c] + F[i, 3 * r + 1] * t[3 + c] + F[i, 3 * r + 2] * t[6 + c]
                Mv[i, 9 + r] = F[i, 9 + r]
            for k in range(9):
                B[i, k] = t[9 + k]
    if tip_parent < 0:
        E[:] = tip_X
    else:
        compose(Mv[tip_parent], tip_X, E)
    J[:, :] = 0.0
    link = tip_parent
    while link >= 0:
        col = ints[2, link]
        kind = ints[1, link]
        if kind == 1:  # slide: the joint's z, linear only
            J[0, col], J[1, col], J[2, col] = F[link, 2], F[link, 5], F[link, 8]
        else:  # hinge: w = the joint's z; ball: w = R_BJ J_l[:, c] per coordinate c; column (w x d, w)
            dx, dy, dz = E[9] - F[link, 9], E[10] - F[link, 10], E[11] - F[link, 11]
            for c in range(1 if kind == 0 else 3):
                if kind == 0:
                    wx, wy, wz = F[link, 2], F[link, 5], F[link, 8]
                else:
                    wx = F[link, 0] * B[link, c] + F[link, 1] * B[link, 3 + c] + F[link, 2] * B[link, 6 + c]
                    wy = F[link, 3] * B[link, c] + F[link, 4] * B[link, 3 + c] + F[link, 5] * B[link, 6 + c]
                    wz = F[link, 6] * B[link, c] + F[link, 7] * B[link, 3 + c] + F[link, 8] * B[link, 6 + c]
                J[0, col + c] = wy * dz - wz * dy
                J[1, col + c] = wz * dx - wx * dz
                J[2, col + c] = wx * dy - wy * dx
                J[3, col + c], J[4, col + c], J[5, col + c] = wx, wy, wz
        link = ints[0, link]


# the interpreter's own scalar functions, compiled (one source)
log_rotation = jit(residuals.log_rotation)
axis_frame = jit(residuals.axis_frame)
rotvec_terms = jit(chain_kernel.rotvec_terms)


@jit
def evaluate(ints: Any, X_PJ: Any, tip_parent: int, tip_X: Any, mode: int, g: Any, q: Any, F: Any, Mv: Any,
             B: Any, E: Any, J: Any, e: Any, rows: Any) -> tuple[float, float, float]:  # fmt: skip
    """residuals' error e and rows for the mode at q: (cost, position error, angle)."""
    fkjac(ints, X_PJ, tip_parent, tip_X, q, F, Mv, B, E, J)
    n = J.shape[1]
    ex, ey, ez = g[0] - E[9], g[1] - E[10], g[2] - E[11]
    pp = ex * ex + ey * ey + ez * ez
    e[0], e[1], e[2] = ex, ey, ez
    rows[:3, :] = J[:3, :]
    if mode == 1:
        return pp, math.sqrt(pp), 0.0
    if mode == 0:  # R_BT R_BE^T, entry (i, j) = sum_k R_BT[i, k] R_BE[j, k]
        def entry(i: int, j: int) -> float:
            return g[6 + 3 * i] * E[3 * j] + g[7 + 3 * i] * E[3 * j + 1] + g[8 + 3 * i] * E[3 * j + 2]

        wx, wy, wz, angle = log_rotation(entry(0, 0), entry(0, 1), entry(0, 2), entry(1, 0), entry(1, 1), entry(1, 2),
                                         entry(2, 0), entry(2, 1), entry(2, 2))  # fmt: skip
        e[3], e[4], e[5] = wx, wy, wz
        rows[3:6, :] = J[3:6, :]
        return pp + wx * wx + wy * wy + wz * wz, math.sqrt(pp), angle
    # axis: residuals.axis_frame from the tool axis a = R_BE tool to the direction d
    ax = E[0] * g[3] + E[1] * g[4] + E[2] * g[5]
    ay = E[3] * g[3] + E[4] * g[4] + E[5] * g[5]
    az = E[6] * g[3] + E[7] * g[4] + E[8] * g[5]
    angle, ux, uy, uz, vx, vy, vz = axis_frame(ax, ay, az, g[6], g[7], g[8])
    for c in range(n):
        rows[3, c] = ux * J[3, c] + uy * J[4, c] + uz * J[5, c]
        rows[4, c] = vx * J[3, c] + vy * J[4, c] + vz * J[5, c]
    e[3], e[4] = angle, 0.0
    return pp + angle * angle, math.sqrt(pp), angle


@jit
def rotate(M: Any, p: int, r: int, c: float, s: float) -> None:
    """Columns p and r of M rotated by (c, s)."""
    for i in range(M.shape[0]):
        a, b = M[i, p], M[i, r]
        M[i, p], M[i, r] = c * a - s * b, s * a + c * b


@jit
def jacobi_svd(W: Any, V: Any) -> None:
    """One-sided Jacobi: rotate the columns of W (and of V, starting from the identity) until
    they are orthogonal; then W = U diag(sigma) and the input was W V^T."""
    k = W.shape[1]
    for _ in range(60):
        rotated = False
        for p in range(k - 1):
            for r in range(p + 1, k):
                alpha = beta = gamma = 0.0
                for i in range(W.shape[0]):
                    alpha += W[i, p] * W[i, p]
                    beta += W[i, r] * W[i, r]
                    gamma += W[i, p] * W[i, r]
                if gamma == 0.0 or abs(gamma) <= 1e-15 * math.sqrt(alpha * beta):
                    continue
                rotated = True
                zeta = (beta - alpha) / (2.0 * gamma)
                t = (1.0 if zeta >= 0.0 else -1.0) / (abs(zeta) + math.sqrt(1.0 + zeta * zeta))
                c = 1.0 / math.sqrt(1.0 + t * t)
                s = c * t
                rotate(W, p, r, c, s)
                rotate(V, p, r, c, s)
        if not rotated:
            return


@jit
def svd_step(A: Any, rhs: Any, lam: float, cost: float) -> Any:
    """lsq.svd_step for the m x k system A."""
    m, k = A.shape
    wide = m < k  # work on the transpose: its columns are the fewer
    W = A.T.copy() if wide else A.copy()
    V = np.eye(W.shape[1])
    jacobi_svd(W, V)
    r = W.shape[1]
    sigma = np.empty(r)
    for c in range(r):
        sigma[c] = math.sqrt(np.sum(W[:, c] * W[:, c]))
    s0, s_last = sigma.max(), sigma.min()
    dq = np.zeros(k)
    if s0 <= 0.0:
        return dq
    lam_s = (1.0 - min(s_last / (SVD_EPS * s0), 1.0) ** 2) * min((SVD_DAMP * s0) ** 2, cost)
    for c in range(r):
        sc = sigma[c]
        if sc <= 0.0:
            continue
        gain = sc / (sc * sc + lam + lam_s)
        if wide:  # A = V diag(sigma) U^T with U = W / sigma: dq += gain U_c (V_c . rhs)
            proj = np.sum(V[:, c] * rhs)
            dq += (gain * proj / sc) * W[:, c]
        else:  # A = U diag(sigma) V^T: dq += gain V_c (U_c . rhs)
            proj = np.sum(W[:, c] * rhs) / sc
            dq += (gain * proj) * V[:, c]
    return dq


@jit
def normal_step(A: Any, m: int, k: int, rhs: Any, lam: float, dq: Any, N: Any, L: Any, w: Any) -> float:
    """lsq.normal_solver on the m x k system in A[:m, :k]: the damped normal equations by Cholesky,
    the step into dq[:k]; the smallest/largest pivot ratio, -1 when a pivot is not positive.
    N, L: (7, 7) and w: (3, 7) or larger work space."""
    wide = m <= k
    size = m if wide else k
    b, inv, y = w[0], w[1], w[2]
    # wide: (A A^T + lam I) y = rhs, dq = A^T y; tall: (A^T A + lam I) dq = A^T rhs; B B^T either way
    B = A[:m, :k] if wide else A[:m, :k].T
    for i in range(size):
        for j in range(i + 1):
            acc = 0.0
            for c in range(B.shape[1]):
                acc += B[i, c] * B[j, c]
            N[i, j] = acc
        if wide:
            b[i] = rhs[i]
        else:
            acc = 0.0
            for r in range(m):
                acc += B[i, r] * rhs[r]
            b[i] = acc
    dmin, dmax = math.inf, 0.0
    for i in range(size):
        for j in range(i):
            acc = N[i, j]
            for t in range(j):
                acc -= L[i, t] * L[j, t]
            L[i, j] = acc * inv[j]
        D = N[i, i] + lam
        d = D
        for t in range(i):
            d -= L[i, t] * L[i, t]
        if d <= 0.0:
            return -1.0
        L[i, i] = math.sqrt(d)
        inv[i] = 1.0 / L[i, i]
        dmin, dmax = min(dmin, d), max(dmax, D)
    for i in range(size):  # forward (into b), then back substitution
        acc = b[i]
        for j in range(i):
            acc -= L[i, j] * b[j]
        b[i] = acc * inv[i]
    for i in range(size - 1, -1, -1):
        acc = b[i]
        for j in range(i + 1, size):
            acc -= L[j, i] * y[j]
        y[i] = acc * inv[i]
    if wide:
        for c in range(k):
            acc = 0.0
            for r in range(m):
                acc += A[r, c] * y[r]
            dq[c] = acc
    else:
        for c in range(k):
            dq[c] = y[c]
    return dmin / dmax


@jit
def step(rows: Any, m: int, e: Any, lam: float, cost: float, z: Any, redundant: bool, frozen: Any, dq: Any,
         A: Any, N: Any, L: Any, w: Any) -> None:  # fmt: skip
    """descent._step into dq: the damped step on the free columns (frozen ones 0), plus z projected.
    A: (6, n), N, L: (7, 7), w: (6, max(n, 7)) work space."""
    n = rows.shape[1]
    free, rhs, sub = w[3], w[4], w[5]
    k = 0
    for c in range(n):
        dq[c] = 0.0
        if not frozen[c]:
            free[k] = c
            k += 1
    if k == 0:
        return
    for r in range(m):
        acc = e[r]
        for c in range(k):
            f = int(free[c])
            A[r, c] = rows[r, f]
            if redundant:
                acc -= rows[r, f] * z[f]
        rhs[r] = acc
    ratio = normal_step(A, m, k, rhs, lam, sub, N, L, w)
    if not ratio > NEAR_SINGULAR:
        sub[:k] = svd_step(A[:m, :k], rhs[:m], lam, cost)
    for c in range(k):
        f = int(free[c])
        dq[f] = sub[c] + (z[f] if redundant else 0.0)


@jit
def clip(q: Any, dq: Any, alpha: float, lower: Any, upper: Any, balls: Any, out: Any) -> bool:
    """ik_limits.clip of q + alpha dq into out; whether a coordinate was moved onto a limit of the box.
    balls: (first coordinate, cone) per ball joint."""
    touched = False
    for i in range(q.shape[0]):
        x = q[i] + alpha * dq[i]
        if x < lower[i]:
            x, touched = lower[i], True
        elif x > upper[i]:
            x, touched = upper[i], True
        out[i] = x
    for b in range(balls.shape[0]):
        i, cone = int(balls[b, 0]), balls[b, 1]
        angle = math.sqrt(out[i] * out[i] + out[i + 1] * out[i + 1] + out[i + 2] * out[i + 2])
        if angle > cone:  # limited: onto the cone (a hair inside); unlimited: the same rotation
            k = INSIDE * cone / angle if cone < math.pi else 1.0 - 2.0 * math.pi / angle
            out[i], out[i + 1], out[i + 2] = out[i] * k, out[i + 1] * k, out[i + 2] * k
    return touched


@jit
def descend(ints: Any, X_PJ: Any, tip_parent: int, tip_X: Any, mode: int, g: Any, lower: Any, upper: Any,
            balls: Any, max_step: Any, uniform: float, q0: Any, tol_p: float, tol_r: float, max_it: int, rest: Any,
            has_rest: bool, rest_gain: float, polish: bool, out: Any) -> tuple[float, float, float, int, bool]:  # fmt: skip
    """descent.descend from q0; the attempt's q into out: (cost, position error, angle, iterations, converged)."""
    n = q0.shape[0]
    L = X_PJ.shape[0]
    F, Mv, B, E, J = np.empty((L, 12)), np.empty((L, 12)), np.empty((L, 9)), np.empty(12), np.empty((6, n))
    m = 6 if mode == 0 else 3 if mode == 1 else 5
    e, rows, et, rowst = np.empty(6), np.empty((6, n)), np.empty(6), np.empty((6, n))
    q, qt = q0.copy(), np.empty(n)
    cost, pe, re = evaluate(ints, X_PJ, tip_parent, tip_X, mode, g, q, F, Mv, B, E, J, e, rows)
    redundant = has_rest and m < n
    halvings = POLISH_HALVINGS if polish else HALVINGS
    slow, it = 0, 0
    have_best = False
    best_cost = best_pe = best_re = 0.0
    best_it = 0
    z = np.zeros(n)
    frozen = np.zeros(n, np.bool_)
    value, dq, eh = np.zeros(n), np.zeros(n), np.zeros(6)
    A, N, Lw, w = np.zeros((6, n)), np.zeros((7, 7)), np.zeros((7, 7)), np.zeros((6, max(n, 7)))
    while True:
        if pe <= tol_p and re <= tol_r:
            out[:] = q
            best_cost, best_pe, best_re, best_it, have_best = cost, pe, re, it, True
            if not redundant:
                return best_cost, best_pe, best_re, best_it, True
        elif have_best:
            return best_cost, best_pe, best_re, best_it, True
        if it == max_it or (slow >= SLOW_RUN and not polish):
            break
        it += 1
        if redundant:
            for i in range(n):
                z[i] = rest_gain * (rest[i] - q[i])
        lam = MU * cost + LAMBDA0
        frozen[:] = False
        step(rows, m, e, lam, cost, z, redundant, frozen, dq, A, N, Lw, w)
        alpha, size = 1.0, 0.0
        for rounds in range(ROUNDS):
            size = 0.0
            scale = 0.0
            for i in range(n):
                a = abs(dq[i])
                size = max(size, a)
                if uniform <= 0.0:
                    scale = max(scale, a / max_step[i])
            if uniform > 0.0:
                scale = size / uniform
            alpha = 1.0 / scale if scale > 1.0 else 1.0
            touched = clip(q, dq, alpha, lower, upper, balls, qt)
            if not touched or rounds == ROUNDS - 1:
                break
            # on a limit or past one: pin those coordinates there, solve again for the others
            hit = False
            for i in range(n):
                if not frozen[i]:
                    y = q[i] + alpha * dq[i]
                    if y < lower[i] or y > upper[i]:
                        value[i] = ((lower[i] if y < lower[i] else upper[i]) - q[i]) / alpha
                        frozen[i] = True
                        hit = True
            if not hit:
                break
            for r in range(m):
                acc = e[r]
                for i in range(n):
                    if frozen[i]:
                        acc -= rows[r, i] * value[i]
                eh[r] = acc
            step(rows, m, eh, lam, cost, z, redundant, frozen, dq, A, N, Lw, w)
            for i in range(n):
                if frozen[i]:
                    dq[i] = value[i]
        if have_best and size < 1e-6:  # the null-space motion has settled
            return best_cost, best_pe, best_re, best_it, True
        accepted = False
        costt = pet = ret = 0.0
        for _ in range(halvings + 1):
            costt, pet, ret = evaluate(ints, X_PJ, tip_parent, tip_X, mode, g, qt, F, Mv, B, E, J, et, rowst)
            if costt < cost or (have_best and pet <= tol_p and ret <= tol_r):
                accepted = True
                break
            alpha *= 0.5
            clip(q, dq, alpha, lower, upper, balls, qt)
        if not accepted:
            break  # no descent along the step: a local minimum (possibly on the limits)
        slow = slow + 1 if costt > SLOW * cost and costt > NEAR else 0
        q, qt = qt, q
        e, et = et, e
        rows, rowst = rowst, rows
        cost, pe, re = costt, pet, ret
        if alpha * size < STATIONARY:  # a least-squares minimum (an unreachable target)
            break
    if have_best:
        return best_cost, best_pe, best_re, best_it, True
    out[:] = q
    return cost, pe, re, it, False



@jit
def _nearest(w: Any, features: Any, k: int, out: Any) -> None:
    """seeds.nearest's selection: the indices of the k smallest w . features[:, r] into out, smallest first."""
    M = features.shape[1]
    d = np.zeros(M, np.float32)
    for f in range(features.shape[0]):
        wf = w[f]
        if wf == 0.0:  # a feature the mode does not weigh (rotation in mode "position"): not read at all
            continue
        for r in range(M):
            d[r] += wf * features[f, r]
    best = np.full(k, np.inf, np.float32)
    for r in range(M):
        x = d[r]
        if x < best[k - 1]:
            j = k - 1
            while j > 0 and best[j - 1] > x:
                best[j], out[j] = best[j - 1], out[j - 1]
                j -= 1
            best[j], out[j] = x, r


def _warm() -> None:
    """Call every entry point once on a one-joint chain, so numba loads (or, the first time on a
    machine, compiles) the machine code at import, not inside a solve's time budget. Says so on
    stderr when there is nothing to load (a pause of some seconds should not look like a hang)."""
    try:
        cached = os.path.exists(descend._cache._cache_file._index_path)  # noqa: SLF001 (numba's cache index)
    except AttributeError:  # another numba's layout: say nothing
        cached = True
    if not cached:
        print("armctl: compiling the IK's machine code for this machine (armctl[fast]; once, about 20 s)",
              file=sys.stderr, flush=True)  # fmt: skip
    ints = np.array([[-1], [0], [0]], dtype=np.int64)
    X = np.array([[1.0, 0, 0, 0, 1, 0, 0, 0, 1, 0, 0, 0]])
    tip = np.array([1.0, 0, 0, 0, 1, 0, 0, 0, 1, 0.1, 0, 0])
    lower, upper, balls, step = np.array([-1.0]), np.array([1.0]), np.zeros((0, 2)), np.array([1.0])
    for mode in (0, 1, 2):
        descend(ints, X, 0, tip, mode, np.zeros(15), lower, upper, balls, step, 1.0, np.zeros(1), 1e-6, 1e-6, 1, np.zeros(1), False, 0.5,
                False, np.empty(1))  # fmt: skip
    nearest(np.zeros(13, np.float32), np.zeros((13, 1), np.float32), 1)


_warm()
