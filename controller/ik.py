"""Inverse kinematics on a ``controller.kinematics.Chain``.

Frames as in ``controller.kinematics``: W world, B base, E tip, T target; all
targets and errors are expressed in B (= W for a chain without a base).

- ``solve_two_link``: the closed form for the planar two-segment arm (both
  elbow solutions, or the closest reachable point when the target is outside
  the annulus |l1 - l2| <= r <= l1 + l2).
- ``solve``: the numerical solver for any chain. Per iteration: the error e and
  its Jacobian (``controller.residuals``: position p_BT - p_BE [m]; rotation
  vector log(R_BT R_BE^T) [rad], B-aligned like the Jacobian, so J dq = e is
  the Newton step; for one unweighted task a kernel generated per chain, tip
  and mode), a damped least-squares step (``controller.descent``) on the normal equations
  (``controller.lsq``: Levenberg-Marquardt damping proportional to the squared
  error, so it vanishes at the solution and the step becomes the
  pseudo-inverse; an SVD step with singular-value damping when the system is
  near singular), coordinates the step would carry past a limit pinned on it
  and the step solved again for the others (an active set), the step clipped
  into the limits and halved while the error grows. Attempts start from the
  seed, then from the configurations of a per-chain lookup table nearest to the
  target in task space (``controller.seeds``), then from random configurations
  within the limits (seeded, deterministic), until a solution is found or the
  restart/time budget is spent; the result is a value, also when nothing
  converged.

  With the optional extra ``armctl[fast]`` (numba) each attempt of a one-goal,
  unweighted solve (hinges, slides, ball joints) runs in machine code
  (``controller.ik_compiled``: the same method, step for step), ten or more
  times faster; ``compiled_attempts`` says whether it is in use (the library's
  default where installed, not the command line's: ``prefer_compiled``;
  ``ARMCTL_COMPILED=0/1`` overrides both).

State: a ``Solver`` per chain (like mink's ``Configuration``) owns what the
solver builds once per chain and keeps: the limits in float form
(``controller.ik_limits``), the generated residual kernels, the restart table,
the batched kernel of ``solve_many`` and the compiled attempts' chain arrays. ``solve(chain, ...)`` and
``solve_many(chain, ...)`` are the one-call forms: they keep the Solvers of the
last ``_CACHED`` chains (a bounded cache: a Solver refers to its chain, so a
weak-keyed one would keep every chain alive). A program that solves on one
chain for long (``controller.arm.Arm``) holds its own ``Solver``.

In a control loop, warm-start from the present configuration:
``q_goal = solver.solve(X_BT, q_present).q`` — a nearby target converges from
the seed in a few iterations and stays on the present branch.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import inspect
import math
import os
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from types import ModuleType
from typing import Any, Literal

import mujoco
import numpy as np
from numpy.typing import ArrayLike, NDArray

from armctl.controller import ik_batch, seeds
from armctl.controller.descent import Attempt, Settings, descend
from armctl.controller.ik_goals import goal, vector
from armctl.controller.ik_limits import chain_data, clip, collisions, narrowed, near_seed
from armctl.controller.chain_model import JointKind
from armctl.controller.kinematics import Chain
from armctl.controller.residuals import Evaluation, Goal, evaluator

__all__ = ["IKResult", "Mode", "Solver", "StopReason", "Task", "TwoLinkSolution", "solve", "solve_many", "solve_two_link", "solver", "compiled_attempts", "prefer_compiled"]

Mode = Literal["pose", "position", "axis"]
_TOOL_AXIS = (0.0, 0.0, 1.0)  # the default tool axis [tip frame]
_POLISH_SHARE = 0.1  # of the time budget kept for polishing the closest configuration after a failed search
_CACHED = 16  # chains whose Solvers the one-call forms keep
_COMPILED_ITERATIONS = 200  # the most iterations per attempt the compiled attempts run under a time budget


class StopReason(enum.Enum):
    """Why ``solve`` stopped."""

    CONVERGED = "converged"  # a solution within the tolerances (and collision-free when checked)
    TIMEOUT = "timeout"  # the time budget ran out first
    MAX_RESTARTS = "max_restarts"  # every allowed attempt ended without a solution


@dataclass(frozen=True)
class Task:
    """One tip's target for ``solve`` (several tasks drive several tips of one tree).

    target: pose X_BT, shape (4, 4) [m]; or a position p_BT, shape (3,) [m] in
    modes "position" and "axis". mode: "pose" (6-D), "position" (3-D) or
    "axis" (position plus one direction: the tip's ``tool_axis`` [tip frame]
    points along ``axis`` [B frame]; when ``axis`` is None the target pose's
    rotation gives it, ``R_BT @ tool_axis``). weights: on the squared errors,
    per B axis: (x, y, z [1/m^2], rx, ry, rz [1/rad^2]) for "pose", (x, y, z)
    for "position", (x, y, z, direction) for "axis"; default all 1. A weight 0
    frees its component: it is neither driven nor checked for success.
    """

    target: ArrayLike
    tip: str | None = None
    mode: Mode = "pose"
    axis: ArrayLike | None = None
    tool_axis: ArrayLike = _TOOL_AXIS
    weights: ArrayLike | None = None


@dataclass(frozen=True)
class IKResult:
    """Outcome of ``solve``.

    q: the solution, or the closest configuration found, shape (n,), always
    within the limits. position_error [m] and orientation_error [rad]: of the
    constrained quantities (the largest over tasks; orientation 0 in mode
    "position", the tool-axis angle in mode "axis"). iterations: over all
    attempts; restarts: attempts after the one from the seed. collisions: body
    pairs in contact at q (only when collisions were checked).
    """

    q: NDArray[np.float64]
    success: bool
    position_error: float
    orientation_error: float
    iterations: int
    restarts: int
    reason: StopReason
    collisions: tuple[tuple[str, str], ...] = field(default=())


@dataclass(frozen=True)
class TwoLinkSolution:
    """Closed-form IK of the planar two-segment arm.

    solutions: (theta1, theta2) pairs [rad], the elbow with theta2 >= 0 first
    (one pair on the boundary of the workspace). When the target is outside
    the annulus, reachable is False, solutions hold the configuration reaching
    ``closest``, the nearest reachable point (px, pz) [m], and distance is the
    distance to it [m] (0 when reachable).
    """

    reachable: bool
    solutions: tuple[tuple[float, float], ...]
    closest: tuple[float, float]
    distance: float


def solve_two_link(px: float, pz: float, l1: float, l2: float) -> TwoLinkSolution:
    """Solve p_x = l1 cos t1 + l2 cos(t1 + t2), p_z = l1 sin t1 + l2 sin(t1 + t2) for (t1, t2) [rad].

    px, pz: target relative to the shoulder [m]; l1, l2: segment lengths [m] (> 0).
    """
    for name, v in (("px", px), ("pz", pz), ("l1", l1), ("l2", l2)):
        if not math.isfinite(v):
            raise ValueError(f"{name} must be finite; got {v}")
    if l1 <= 0 or l2 <= 0:
        raise ValueError(f"segment lengths must be positive; got l1={l1}, l2={l2}")
    r = math.hypot(px, pz)
    lo, hi = abs(l1 - l2), l1 + l2
    slack = 1e-12 * hi  # rounding at the boundary counts as reachable
    if lo - slack <= r <= hi + slack:
        c2 = max(-1.0, min(1.0, (r * r - l1 * l1 - l2 * l2) / (2.0 * l1 * l2)))
        sols = []
        for t2 in (math.acos(c2), -math.acos(c2)):
            t1 = math.atan2(pz, px) - math.atan2(l2 * math.sin(t2), l1 + l2 * math.cos(t2))
            t1 = math.atan2(math.sin(t1), math.cos(t1))
            if (t1, t2) not in sols:
                sols.append((t1, t2))
        return TwoLinkSolution(True, tuple(sols), (px, pz), 0.0)
    heading = math.atan2(pz, px) if r > 0.0 else 0.0
    ux, uz = math.cos(heading), math.sin(heading)
    if r > hi:  # stretched towards the target
        return TwoLinkSolution(False, ((heading, 0.0),), (hi * ux, hi * uz), r - hi)
    # folded: the tip sits at |l1 - l2| along the target's direction
    t1 = heading if l1 >= l2 else math.atan2(-uz, -ux)
    return TwoLinkSolution(False, ((t1, math.pi),), (lo * ux, lo * uz), lo - r)


class Solver:
    """The IK of one chain, with what it builds once for the chain and keeps (like mink's
    ``Configuration``): the limits in float form, the residual kernels generated per tip and
    mode, the restart lookup table and the batched kernel of ``solve_many``.

    ``Solver(chain)`` is cheap; the kernels and the table are built on first use (``solve``
    builds the table before its clock starts). Attributes: ``chain``; ``data`` (the chain's
    limits as the solver sees them, ``controller.ik_limits.ChainData``); ``table`` (the
    restart table, ``controller.seeds.Table``).
    """

    def __init__(self, chain: Chain) -> None:
        self.chain = chain
        self.data = chain_data(chain)
        self._kernels: dict[tuple[int, str], Callable[..., Evaluation]] = {}
        self._table: seeds.Table | None = None
        self._batch_kernel: ik_batch.Kernel | None = None
        self._compiled: dict[int, Any] = {}  # per tip: controller.ik_compiled.Compiled

    def __repr__(self) -> str:
        return f"Solver({self.chain!r})"

    @property
    def table(self) -> seeds.Table:
        """The chain's restart lookup table (built on first use: 10-15 ms, ``controller.seeds.build``)."""
        if self._table is None:
            self._table = seeds.build(self.chain)
        return self._table

    def solve(
        self,
        target: ArrayLike | Task | Sequence[Task],
        q0: ArrayLike | None = None,
        *,
        mode: Mode | None = None,
        axis: ArrayLike | None = None,
        tool_axis: ArrayLike | None = None,
        weights: ArrayLike | None = None,
        rest: ArrayLike | None = None,
        rest_gain: float = 0.5,
        position_tolerance: float = 1e-6,
        orientation_tolerance: float = 1e-6,
        max_iterations: int = 60,
        max_restarts: int = 1000,
        start_attempt: int = 0,
        timeout: float | None = 0.01,
        first_timeout: float | None = None,
        seed: int | np.random.Generator = 0,
        solutions: int = 1,
        check_collisions: bool = False,
        qpos: ArrayLike | None = None,
        limits: tuple[ArrayLike, ArrayLike] | None = None,
        clock: Callable[[], float] = time.perf_counter,
    ) -> IKResult:
        """Joint coordinates q that put the chain's tip(s) on the target(s).

        target: for the chain's first tip, a pose X_BT, shape (4, 4) [m]; in modes
            "position" and "axis" also a position p_BT, shape (3,) [m]. Or a
            ``Task`` / sequence of ``Task`` for several tips (each task carries its
            mode, axis, tool_axis and weights: giving those here too is refused).
        q0: seed, shape (n,) (default: the middle of the limits); clipped into the
            limits. Among solutions the one closest to it is returned.
        mode: "pose" (6-D, the default), "position" (3-D) or "axis": the position plus
            ``tool_axis`` (tip frame, default (0, 0, 1)) pointing along ``axis`` (B
            frame; default the target pose's ``R_BT @ tool_axis``), right for 5-DOF arms.
        weights: on the squared errors, see ``Task``.
        rest, rest_gain: a rest configuration, shape (n,), pulled towards in the
            task's null space (redundant chains only), with this gain per iteration.
        position_tolerance [m], orientation_tolerance [rad]: success thresholds.
        max_iterations: per attempt. max_restarts: attempts after the seed (from the
            lookup table nearest to the target first, then random ones).
        start_attempt: the attempt to begin with: 0 (the default) the seed, k the k-th
            restart, the earlier ones taken as made and failed (``solve_many`` hands on
            this way the few targets its batch has not solved); at most max_restarts.
        timeout: time budget [s] for all attempts and the final polish of the closest
            configuration when none converged (None: only max_restarts bounds it,
            and the result is deterministic). first_timeout: the budget [s] for the first
            solution, at most ``timeout``: a search that has found none by then stops (and
            polishes its closest configuration within it), one that has goes on collecting
            ``solutions`` until ``timeout``; None: ``timeout`` alone. A reachable target is found
            within a few milliseconds (benchmarks/ik.py), so a caller with a fallback (another
            mode, other limits) loses little on an unreachable one. seed: of the random restarts.
        solutions: collect this many solutions (within the budgets) and return the
            one closest to q0; 1 returns the first.
        check_collisions: reject solutions where MuJoCo finds contacts between bodies
            whose relative pose depends on the chain (links, floor, scene) and keep
            searching; ``qpos`` sets the model's other joints for that check
            (default the model's qpos0).
        limits: (lower, upper), each shape (n,): narrower limits to solve within (each
            intersected with the chain's; a ball joint's cone stays the chain's), e.g.
            a servo's calibrated range, or the range less a margin; default the chain's.
        clock: the time source for ``timeout`` [s] (monotonic).

        Raises ValueError (naming the argument) for malformed input and
        ModelError for an unknown tip. Not converging is a result.
        """
        chain = self.chain
        data = self.data if limits is None else narrowed(chain, self.data, limits)
        goals = _goals(chain, target, mode, axis, tool_axis, weights)
        seed_q, _ = clip(data, chain.mid_range().tolist() if q0 is None else chain.check_q(q0, "q0"))
        rest_q = None if rest is None else tuple(chain.check_q(rest, "rest"))
        for name, v in (("position_tolerance", position_tolerance), ("orientation_tolerance", orientation_tolerance),
                        ("rest_gain", rest_gain)):  # fmt: skip
            if not (v > 0 and math.isfinite(v)):
                raise ValueError(f"{name} must be a positive number; got {v}")
        for name, v in (("timeout", timeout), ("first_timeout", first_timeout)):
            if v is not None and not v > 0:
                raise ValueError(f"{name} must be positive or None; got {v}")
        if first_timeout is not None and timeout is not None:
            first_timeout = min(first_timeout, timeout)
        for name, v, least in (("max_iterations", max_iterations, 1), ("max_restarts", max_restarts, 0),
                               ("solutions", solutions, 1), ("start_attempt", start_attempt, 0)):  # fmt: skip
            if not isinstance(v, int) or isinstance(v, bool) or v < least:
                raise ValueError(f"{name} must be an integer >= {least}; got {v!r}")
        if start_attempt > max_restarts:
            raise ValueError(f"start_attempt must be at most max_restarts ({max_restarts}); got {start_attempt}")
        mjdata = None
        if check_collisions:
            mjdata = mujoco.MjData(chain.model)
            if qpos is not None:
                mjdata.qpos[:] = vector(qpos, (chain.model.nq,), "qpos")
        table = self.table if max_restarts > 0 else None  # built outside the time budget
        # the search stops early enough to leave the polish of the closest configuration its share
        # (the deadline set once the clock starts, below)
        settings = Settings(position_tolerance, orientation_tolerance, max_iterations, rest_q, rest_gain, None, clock)
        fast = compiled_attempts()  # loaded (the first time) outside the time budget too
        select = None if fast is None else fast.nearest
        # The compiled attempt is not interrupted by a deadline (the interpreter checks it every
        # iteration): under a time budget it runs only on the real clock and with attempts short
        # enough (_COMPILED_ITERATIONS at about 1-3 us each) that a budget is overrun by little.
        timed = timeout is not None or first_timeout is not None
        if fast is not None and fast.applies(chain, goals) and (
                not timed or (clock is time.perf_counter and max_iterations <= _COMPILED_ITERATIONS)):  # fmt: skip
            tip = goals[0].tip
            if tip not in self._compiled:
                self._compiled[tip] = fast.Compiled(chain, tip)
            run = self._compiled[tip].bind(goals[0], data, settings)
        else:
            evaluate = evaluator(chain, goals, self._kernels)

            def run(q: list[float], s: Settings, polish: bool = False) -> Attempt:
                return descend(chain, data, evaluate, q, s, polish)

        start = clock()
        settings.deadline = None if timeout is None else start + (1.0 - _POLISH_SHARE) * timeout
        first_deadline = None if first_timeout is None else start + (1.0 - _POLISH_SHARE) * first_timeout
        rng = seed if isinstance(seed, np.random.Generator) else None  # made on the first random restart

        def restart_q(k: int) -> list[float]:
            """Where restart k starts: the lookup table's k-th nearest configuration, then random ones."""
            nonlocal rng
            if k <= len(near):  # type: ignore[arg-type]
                return clip(data, near[k - 1])[0]  # type: ignore[index]
            if rng is None:
                rng = np.random.default_rng(seed)
            return clip(data, chain.random(rng).tolist())[0]

        found: list[tuple[float, Attempt, tuple[tuple[str, str], ...]]] = []
        best: tuple[tuple[float, bool], Attempt, tuple[tuple[str, str], ...]] | None = None
        iterations, restarts, q = 0, start_attempt, seed_q
        near = None
        if restarts:
            near = seeds.nearest(table, goals, select)  # type: ignore[arg-type]
            if restarts > len(near) + 1:  # the random starts the skipped restarts drew, drawn and dropped
                rng = np.random.default_rng(seed) if rng is None else rng
                for _ in range(restarts - len(near) - 1):
                    chain.random(rng)
            q = restart_q(restarts)
        while True:
            att = run(q, settings)
            iterations += att.iterations
            if att.converged:
                att = Attempt(near_seed(data, att.q, seed_q), att.cost, att.position_error,
                              att.orientation_error, att.iterations, True)  # fmt: skip
            hits = collisions(chain, data, mjdata, att.q) if mjdata is not None else ()
            if att.converged and not hits:  # (the distance to the seed ranks several solutions)
                found.append((sum((a - b) ** 2 for a, b in zip(att.q, seed_q)) if solutions > 1 else 0.0, att, hits))
                if len(found) >= solutions:
                    break
            rank = (att.cost, len(hits) > 0)  # the closest, with its contacts reported
            if best is None or rank < best[0]:
                best = (rank, att, hits)
            now = clock() if settings.deadline is not None or first_deadline is not None else 0.0
            out_of_time = (settings.deadline is not None and now > settings.deadline) or (
                not found and first_deadline is not None and now > first_deadline)
            if restarts >= max_restarts or out_of_time:
                break
            restarts += 1
            if near is None:
                near = seeds.nearest(table, goals, select)  # type: ignore[arg-type]
            q = restart_q(restarts)
        if found:
            _, att, hits = min(found, key=lambda f: f[0]) if len(found) > 1 else found[0]
            reason = StopReason.CONVERGED
        else:
            assert best is not None
            _, att, hits = best
            reason = StopReason.TIMEOUT if out_of_time else StopReason.MAX_RESTARTS
            # Descend the best attempt to its minimum, the true closest configuration (bounded by
            # max_iterations and the rest of the budget: a caller wants the right distance, in time).
            budget = timeout if first_timeout is None else first_timeout
            polish = dataclasses.replace(settings, deadline=None if budget is None else start + budget)
            polished = run(att.q, polish, polish=True)
            iterations += polished.iterations
            if polished.cost < att.cost:
                polished_hits = collisions(chain, data, mjdata, polished.q) if mjdata is not None else ()
                if polished.converged and not polished_hits:  # a solution after all
                    att, hits, reason = polished, polished_hits, StopReason.CONVERGED
                    found.append((0.0, att, hits))
                else:
                    att, hits = polished, polished_hits
        q_out = np.array(att.q)
        q_out.flags.writeable = False
        return IKResult(q_out, bool(found), att.position_error, att.orientation_error, iterations, restarts, reason, hits)

    def solve_many(
        self,
        targets: ArrayLike,
        q0: ArrayLike | None = None,
        *,
        mode: Mode = "position",
        tip: str | None = None,
        axis: ArrayLike | None = None,
        tool_axis: ArrayLike = _TOOL_AXIS,
        position_tolerance: float = 1e-6,
        orientation_tolerance: float = 1e-6,
        max_iterations: int = 60,
        max_restarts: int = 64,
        seed: int = 0,
        limits: tuple[ArrayLike, ArrayLike] | None = None,
    ) -> ik_batch.BatchResult:
        """Joint coordinates putting the chain's tip on each of ``targets``, solved together
        (vectorised over the targets: ``controller.ik_batch``).

        targets: positions p_BT, shape (M, 3) [m] (modes "position" and "axis"), or poses X_BT, shape
            (M, 4, 4). q0: the seed, shape (n,) for all or (M, n) per target (default the middle of the
            limits); among solutions the one the descent from it finds is kept, as in ``solve``.
        mode, axis (direction (3,) or (M, 3), B frame), tool_axis, position_tolerance [m],
            orientation_tolerance [rad], max_iterations (per attempt), seed, limits: as ``solve``.
        max_restarts: attempts after the seed per target (the lookup table's nearest first, then random).

        Deterministic (no time budget). Raises ValueError for malformed input.
        """
        chain = self.chain
        goal_p, goal_r, tool, seeds_q = ik_batch.parse(chain, targets, q0, mode, axis, tool_axis)

        def one(i: int, start_attempt: int = 0, restarts: int = max_restarts) -> IKResult:
            """Target ``i`` by itself from attempt ``start_attempt`` (0: its seed; deterministic: no clock)."""
            if mode == "pose":
                X = np.eye(4)
                X[:3, :3], X[:3, 3] = goal_r[i], goal_p[i]  # type: ignore[index]
                task = Task(X, tip, "pose")
            else:
                task = Task(goal_p[i], tip, mode, None if goal_r is None else goal_r[i], tool)  # type: ignore[arg-type]
            return self.solve([task], seeds_q[i], position_tolerance=position_tolerance, timeout=None,
                              orientation_tolerance=orientation_tolerance, max_iterations=max_iterations,
                              max_restarts=restarts, start_attempt=start_attempt, seed=seed + i,
                              limits=limits)  # fmt: skip

        def finish(i: int, attempts: int) -> tuple[np.ndarray, bool, float, float, int, int]:
            """Target ``i`` after the batch made ``attempts`` of its attempts (the seed's and the first
            restarts', from the first ``seeds.BATCH_ROWS`` rows of the table): what is left of the
            restarts, from the whole table's nearest configurations on (its restart 1)."""
            r = one(i) if attempts == 0 else one(i, 1, max(1, max_restarts - attempts + 1))
            restarts = r.restarts if attempts == 0 else attempts - 1 + r.restarts
            return np.asarray(r.q), r.success, r.position_error, r.orientation_error, r.iterations, restarts

        if any(j.kind is JointKind.BALL for j in chain.joints):  # rotation-vector terms branch per value
            out = [one(i) for i in range(len(goal_p))]
            return ik_batch.BatchResult(
                np.array([r.q for r in out]).reshape(len(out), chain.n), np.array([r.success for r in out], bool),
                np.array([r.position_error for r in out]), np.array([r.orientation_error for r in out]),
                np.array([r.iterations for r in out], np.int64), np.array([r.restarts for r in out], np.int64),
            )  # fmt: skip
        if self._batch_kernel is None:
            self._batch_kernel = ik_batch.compile_kernel(chain)
        with one_blas_thread():
            return ik_batch.solve_batch(chain, self._batch_kernel, self.table, np.array(self.data.max_step),
                                        chain.tip_index(tip) if tip is not None else 0, mode, goal_p, goal_r, tool,
                                        seeds_q, limits, position_tolerance, orientation_tolerance, max_iterations,
                                        max_restarts, seed, finish)  # fmt: skip


def _goals(chain: Chain, target: ArrayLike | Task | Sequence[Task], mode: Mode | None, axis: ArrayLike | None,
           tool_axis: ArrayLike | None, weights: ArrayLike | None) -> list[Goal]:  # fmt: skip
    """The solver's goals of ``Solver.solve``'s target: its tasks, or one task of the arguments."""
    tasks = [target] if isinstance(target, Task) else target
    if isinstance(tasks, Sequence) and tasks and all(isinstance(t, Task) for t in tasks):
        given = [name for name, v in (("mode", mode), ("axis", axis), ("tool_axis", tool_axis), ("weights", weights))
                 if v is not None]  # fmt: skip
        if given:
            raise ValueError(f"target is given as Task: set {', '.join(given)} in the Task, not as arguments to solve")
        return [goal(chain, t, f"target[{i}]" if len(tasks) > 1 else "target") for i, t in enumerate(tasks)]
    task = Task(target, None, "pose" if mode is None else mode, axis, _TOOL_AXIS if tool_axis is None else tool_axis,
                weights)  # type: ignore[arg-type]  # fmt: skip
    return [goal(chain, task, "target")]


@functools.lru_cache(maxsize=_CACHED)
def solver(chain: Chain) -> Solver:
    """The Solver the one-call forms use for ``chain`` (one per chain, the last ``_CACHED`` chains kept)."""
    return Solver(chain)


def solve(chain: Chain, target: ArrayLike | Task | Sequence[Task], q0: ArrayLike | None = None, **options: Any) -> IKResult:
    """``Solver(chain).solve(target, q0, **options)``, keeping the chain's Solver: see ``Solver.solve``."""
    return solver(chain).solve(target, q0, **options)


_compiled: dict[str, Any] = {"prefer": True}  # the process's default, and the module once imported


def prefer_compiled(on: bool) -> bool:
    """Set the process's default for ``compiled_attempts`` (True unless set; ``ARMCTL_COMPILED`` in
    the environment overrides it) and return the previous one. armctl's command line sets False: its
    commands solve a few targets each, and loading the machine code (about 0.5 s a process) would
    cost more than it saves."""
    previous, _compiled["prefer"] = _compiled["prefer"], bool(on)
    return previous


def compiled_attempts() -> ModuleType | None:
    """``controller.ik_compiled`` (each attempt in machine code, ten or more times faster) when the
    extra ``armctl[fast]`` (numba) is installed and wanted: ``ARMCTL_COMPILED`` "1" or "0" in the
    environment, else ``prefer_compiled``'s setting; None otherwise, and ``solve`` runs its attempts
    in the interpreter. Imported on the first solve that wants it, once per process."""
    env = os.environ.get("ARMCTL_COMPILED")
    if not (env == "1" if env in ("0", "1") else _compiled["prefer"]):
        return None
    if "module" not in _compiled:
        try:
            from armctl.controller import ik_compiled
        except ImportError:  # not installed (or numba unusable with this numpy)
            ik_compiled = None  # type: ignore[assignment]
        except Exception as e:  # noqa: BLE001 (numba failed to build or load: the interpreter still works)
            warnings.warn(f"armctl: the compiled IK attempts are unusable here ({type(e).__name__}: {e}); "
                          "solving in the interpreter", RuntimeWarning, stacklevel=2)  # fmt: skip
            ik_compiled = None  # type: ignore[assignment]
        _compiled["module"] = ik_compiled
    return _compiled["module"]


@functools.cache
def _blas_threads() -> Any:
    """The process's BLAS thread pools (``threadpoolctl``; found once, about 0.5 ms)."""
    from threadpoolctl import ThreadpoolController

    return ThreadpoolController()


def one_blas_thread() -> Any:
    """A context in which BLAS runs on one thread (and after which it runs as before).

    ``solve_many``'s matrix products are small; OpenBLAS splits them over the cores and its threads
    spin while they wait, so with another core busy a second thread cost 35-50 % of the rate (UR5e
    position, 10,000 targets: 35,600-51,200 against 76,800-78,500 solves/s with one thread, a spinning
    process beside it; on an idle machine the same either way). 15 us per use."""
    return _blas_threads().limit(limits=1, user_api="blas")


def solve_many(chain: Chain, targets: ArrayLike, q0: ArrayLike | None = None, **options: Any) -> ik_batch.BatchResult:
    """``Solver(chain).solve_many(targets, q0, **options)``, keeping the chain's Solver: see ``Solver.solve_many``."""
    return solver(chain).solve_many(targets, q0, **options)


def _signature_with_chain(method: Callable[..., object]) -> inspect.Signature:
    """``method``'s signature with ``chain`` in place of ``self``: the one-call form takes what the method takes."""
    sig = inspect.signature(method)
    chain = inspect.Parameter("chain", inspect.Parameter.POSITIONAL_OR_KEYWORD, annotation="Chain")
    return sig.replace(parameters=[chain, *list(sig.parameters.values())[1:]])


solve.__signature__ = _signature_with_chain(Solver.solve)  # type: ignore[attr-defined]
solve_many.__signature__ = _signature_with_chain(Solver.solve_many)  # type: ignore[attr-defined]
