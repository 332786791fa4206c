"""One damped Gauss-Newton descent of the IK within the limits (``descend``).

The method of ``controller.ik`` per attempt: the error e and its Jacobian rows
(``controller.residuals``), a damped least-squares step on the normal equations
(``controller.lsq``: Levenberg-Marquardt damping ``MU`` times the squared error,
so it vanishes at the solution and the step becomes the pseudo-inverse; an SVD
step with singular-value damping when the system is near singular), coordinates
the step would carry past a limit pinned on it and the step solved again for the
others (an active set), the step clipped into the limits and halved while the
error grows. ``controller.ik_batch`` runs the same method over arrays and reads
its constants here.
"""

from __future__ import annotations

import operator
from collections.abc import Callable, Collection, Sequence
from dataclasses import dataclass

from armctl.controller.ik_limits import ChainData, clip
from armctl.controller.kinematics import Chain
from armctl.controller.lsq import NormalStep, normal_solver, svd_step
from armctl.controller.residuals import Evaluation

__all__ = ["ACTIVE_ROUNDS", "HALVINGS", "LAMBDA0", "MU", "NEAR", "SLOW", "SLOW_RUN", "STATIONARY", "Attempt", "Settings",
           "descend"]  # fmt: skip

# Solver constants (dimensionless unless noted). Damping: lambda = MU * cost + LAMBDA0.
MU = 0.1
LAMBDA0 = 1e-12
_NEAR_SINGULAR = 1e-7  # smallest/largest Cholesky pivot below which the SVD step takes over
HALVINGS = 2  # line search: halve the step at most this often (searching) ...
_POLISH_HALVINGS = 10  # ... or this often (polishing the closest configuration)
SLOW = 0.5  # an iteration that keeps more than this fraction of the cost is slow ...
SLOW_RUN = 4  # ... and this many slow iterations in a row mean a stall: restart,
NEAR = 1e-8  # unless the cost is this small: then convergence may be slow (near-singular solutions)
STATIONARY = 1e-10  # an accepted step smaller than this [rad or m] means a stationary point
ACTIVE_ROUNDS = 4  # steps solved per iteration at most, pinning coordinates at their limits


@dataclass(slots=True)  # not frozen: a frozen dataclass's __init__ costs microseconds per solve
class Settings:
    position_tolerance: float
    orientation_tolerance: float
    max_iterations: int
    rest: tuple[float, ...] | None
    rest_gain: float
    deadline: float | None
    clock: Callable[[], float]


@dataclass(slots=True)  # not frozen: a frozen dataclass's __init__ costs microseconds per solve
class Attempt:
    q: list[float]
    cost: float
    position_error: float
    orientation_error: float
    iterations: int
    converged: bool


def descend(chain: Chain, data: ChainData, evaluate: Callable[[Sequence[float]], Evaluation], q: list[float],
            s: Settings, polish: bool = False) -> Attempt:  # fmt: skip
    """One damped Gauss-Newton descent from q (within the limits) until convergence or a stall;
    ``polish`` keeps going through slow progress, to a stationary point (the closest configuration
    to an unreachable target).

    Step control: the step is clamped to the largest joint motion. Coordinates it would carry
    past a limit are put on the limit and the step is solved again for the others with their
    motion accounted for (an active set: plain clipping of the step often points uphill, and a
    descent would stop at the limits far from a solution close to them). The step is then halved
    while the cost grows; a few halvings without descent mean a local minimum, and the attempt
    ends (a restart from elsewhere is cheaper than a long crawl out of it)."""
    e, rows, cost, pe, re = evaluate(q)
    solver = normal_solver(len(e), chain.n)
    tol_p, tol_r, deadline, max_it = s.position_tolerance, s.orientation_tolerance, s.deadline, s.max_iterations
    uniform, lower, upper, max_step = data.uniform_step, data.lower, data.upper, data.max_step
    redundant = s.rest is not None and len(e) < chain.n
    halvings = _POLISH_HALVINGS if polish else HALVINGS
    slow, it = 0, 0
    best: Attempt | None = None
    while True:
        if pe <= tol_p and re <= tol_r:
            best = Attempt(q, cost, pe, re, it, True)
            if not redundant:
                return best
        elif best is not None:  # a null-space step left the solution: keep the last one
            return best
        if it == max_it or (slow >= SLOW_RUN and not polish) or (deadline is not None and s.clock() > deadline):
            break
        it += 1
        z = [s.rest_gain * (r - x) for r, x in zip(s.rest, q)] if redundant else None  # type: ignore[arg-type]
        lam = MU * cost + LAMBDA0
        dq = _step(solver, rows, e, lam, cost, z, ())
        frozen: dict[int, float] = {}
        for rounds in range(ACTIVE_ROUNDS):
            size = max(map(abs, dq))
            scale = size / uniform if uniform is not None else max(map(operator.truediv, map(abs, dq), max_step))
            alpha = 1.0 / scale if scale > 1.0 else 1.0
            qt, touched = clip(data, q, dq, alpha)
            if not touched or rounds == ACTIVE_ROUNDS - 1:
                break
            # on a limit or past one: pin those coordinates there, solve again for the others
            hit = {}
            for i, (x, d, lo, hi) in enumerate(zip(q, dq, lower, upper)):
                if i not in frozen:
                    y = x + alpha * d
                    if y < lo or y > hi:
                        hit[i] = ((lo if y < lo else hi) - x) / alpha
            if not hit:
                break
            frozen.update(hit)
            eh = [x - sum([row[i] * v for i, v in frozen.items()]) for x, row in zip(e, rows)]
            dq = _step(solver, rows, eh, lam, cost, z, frozen)
            for i, v in frozen.items():
                dq[i] = v
        if best is not None and size < 1e-6:  # the null-space motion has settled
            return best
        for _ in range(halvings + 1):
            et, rowst, costt, pet, ret = evaluate(qt)
            if costt < cost or (best is not None and pet <= tol_p and ret <= tol_r):
                break
            alpha *= 0.5
            qt, _ = clip(data, q, dq, alpha)
        else:
            break  # no descent along the step: a local minimum (possibly on the limits)
        slow = slow + 1 if costt > SLOW * cost and costt > NEAR else 0
        q, e, rows, cost, pe, re = qt, et, rowst, costt, pet, ret
        if alpha * size < STATIONARY:  # a least-squares minimum (an unreachable target)
            break
    return best if best is not None else Attempt(q, cost, pe, re, it, False)


def _step(solver: NormalStep, rows: Sequence[tuple[float, ...]], e: list[float], lam: float, cost: float,
          z: list[float] | None, frozen: Collection[int]) -> list[float]:  # fmt: skip
    """Damped least-squares step for the Jacobian rows without the frozen columns (their entries
    0), plus z (a preferred motion, frozen entries dropped) projected into the task's null space."""
    if frozen:  # the same step on the free columns alone
        free = [i for i in range(len(rows[0])) if i not in frozen]
        dq = [0.0] * len(rows[0])
        if free:
            zf = None if z is None else [z[i] for i in free]
            sub = _step(normal_solver(len(rows), len(free)), [tuple([row[i] for i in free]) for row in rows],
                        e, lam, cost, zf, ())  # fmt: skip
            for i, d in zip(free, sub):
                dq[i] = d
        return dq
    rhs = e if z is None else [x - sum(map(operator.mul, row, z)) for x, row in zip(e, rows)]
    res = solver(rows, rhs, lam)
    dq = list(res[0]) if res is not None and res[1] > _NEAR_SINGULAR else svd_step(rows, rhs, lam, cost)
    if z is not None:
        dq = [d + x for d, x in zip(dq, z)]
    return dq
