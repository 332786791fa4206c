"""The measurement protocol of the IK benchmark (after TRAC-IK's): targets, the success test, timing.

Targets are FK of joint configurations sampled uniformly within the joint
limits with a fixed seed, so every target is reachable. Every solver starts from
the same configuration, TRAC-IK's two seeds: the middle of the joint ranges
(start ``mid``) or the model's ``home`` keyframe (start ``home``, clipped into
the limits; an arm whose model has no such keyframe has no home cells). A solve
succeeds when, measured by this module with MuJoCo FK (``mj_kinematics``) from
the solver's returned configuration:

* every component of the error is below the tolerance (default 1e-5):
  ``pose`` = position x, y, z [m] and the rotation vector of ``R_BE · R_BT^T``
  about the base axes x, y, z (roll, pitch, yaw) [rad]; ``position`` = x, y, z;
  ``axis`` = x, y, z and the angle [rad] between the tip axis and the target
  direction;
* the configuration is finite and inside the joint limits (slack ``LIMIT_SLACK``);
* the call returned within the time budget (default 5 ms): a later answer is
  a failure ("timeout") even if it is exact.

A solver's own success flag is never used. Frames: B = base of the chain
(world unless a base body is given), E = tip, T = target.
"""

from __future__ import annotations

import gc
import math
import time
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Callable, Literal, Protocol

import mujoco
import numpy as np

from benchmarks.chain import ChainInfo, chain_fk, chain_info, load_model
from benchmarks.urdf_export import UrdfChain, export_urdf

Mode = Literal["pose", "position", "axis"]
MODES: tuple[Mode, ...] = ("pose", "position", "axis")
#: Where every solver starts: the middle of the joint ranges, or the model's ``home`` keyframe.
Start = Literal["mid", "home"]
STARTS: tuple[Start, ...] = ("mid", "home")
#: Name of the keyframe of the ``home`` start.
HOME_KEYFRAME = "home"

#: Default per-component tolerance [m or rad].
TOLERANCE = 1e-5
#: Default time budget per target [s].
BUDGET_S = 5e-3
#: How far outside a joint range a returned configuration may be and still count [rad or m];
#: covers solvers that store limits in single precision.
LIMIT_SLACK = 1e-6


@dataclass(frozen=True)
class Target:
    """One target, in every form an adapter may want (all in the base frame B).

    Attributes:
        X_BT: Target pose, shape (4, 4).
        p_BT: Target position [m], shape (3,).
        R_BT: Target rotation, shape (3, 3).
        quat_BT: Target orientation as MuJoCo's w-x-y-z unit quaternion, shape (4,).
        d_B: Target direction of the tip axis (``axis`` mode), unit, shape (3,).
    """

    X_BT: np.ndarray
    p_BT: np.ndarray
    R_BT: np.ndarray
    quat_BT: np.ndarray
    d_B: np.ndarray


@dataclass(frozen=True)
class Problem:
    """An arm and tip to benchmark.

    Attributes:
        label: Short name used in tables (``so101``, ``ur5e_menagerie``, a file stem).
        mjcf: The model file.
        tip: Site or body name of the tip.
        base: Base body name, or None for the world.
        axis_E: Tool axis in the tip frame for ``axis`` mode, unit, shape (3,).
        chain: The chain in the compiled model.
        modes: Modes that make sense for this chain.
        skipped: Modes left out, with the reason.
    """

    label: str
    mjcf: Path
    tip: str
    base: str | None
    axis_E: np.ndarray
    chain: ChainInfo
    modes: tuple[Mode, ...]
    skipped: dict[str, str] = field(default_factory=dict)

    @cached_property
    def urdf(self) -> UrdfChain:
        """URDF export of the chain (made on first use); ``ValueError`` for a chain URDF cannot express."""
        return export_urdf(self.chain, robot_name=self.label)

    @property
    def seed(self) -> np.ndarray:
        """The mid-range seed configuration, shape (n,)."""
        return 0.5 * (self.chain.lower + self.chain.upper)

    @cached_property
    def home(self) -> np.ndarray | None:
        """The chain's coordinates in the model's ``home`` keyframe, clipped into the limits (a ball
        joint into its cone), shape (n,); None when the model has no such keyframe."""
        m = self.chain.model
        k = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_KEY, HOME_KEYFRAME)
        if k < 0:
            return None
        q = self.chain.from_qpos(np.array(m.key_qpos[k], dtype=float))
        for j in self.chain.joints:
            s = slice(j.index, j.index + j.size)
            if j.type == "ball":
                norm = float(np.linalg.norm(q[s]))
                if norm > j.cone:  # type: ignore[operator]
                    q[s] *= j.cone / norm  # type: ignore[operator]
            else:
                q[s] = np.clip(q[s], self.chain.lower[s], self.chain.upper[s])
        return q

    def start(self, which: Start) -> np.ndarray | None:
        """The configuration every solver starts from (a copy), shape (n,); None if the model has no
        ``home`` keyframe and ``which`` is ``"home"``."""
        if which == "mid":
            return self.seed
        if which == "home":
            return None if self.home is None else self.home.copy()
        raise ValueError(f"unknown start {which!r}; choose from {', '.join(STARTS)}")

    def no_start(self, which: Start) -> str | None:
        """Why the arm has no ``which`` start (None if it has one)."""
        if self.start(which) is None:
            return f"the model ({self.mjcf.name}) has no {HOME_KEYFRAME!r} keyframe"
        return None

    @cached_property
    def X_WB(self) -> np.ndarray:
        """Pose of the base in the world at ``qpos0`` (the base does not move with the chain), shape (4, 4)."""
        m = self.chain.model
        d = mujoco.MjData(m)
        mujoco.mj_kinematics(m, d)
        X = np.eye(4)
        X[:3, :3] = d.xmat[self.chain.base_body].reshape(3, 3)
        X[:3, 3] = d.xpos[self.chain.base_body]
        return X


def jacobian_ranks(chain: ChainInfo, samples: int = 5, seed: int = 0) -> tuple[int, int]:
    """Generic ranks (position rows, rotation rows) of the tip Jacobian over random configurations."""
    m = chain.model
    d = mujoco.MjData(m)
    rng = np.random.default_rng(seed)
    jp = np.zeros((3, m.nv))
    jr = np.zeros((3, m.nv))
    best = (0, 0)
    for _ in range(samples):
        d.qpos[:] = chain.to_qpos(chain.sample(rng, 1)[0])
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        if chain.tip_kind == "site":
            mujoco.mj_jacSite(m, d, jp, jr, chain.tip_id)
        else:
            mujoco.mj_jacBody(m, d, jp, jr, chain.tip_id)
        cols = chain.dof_adr
        r = (int(np.linalg.matrix_rank(jp[:, cols], tol=1e-9)),
             int(np.linalg.matrix_rank(jr[:, cols], tol=1e-9)))
        best = max(best, r)
    return best


def make_problem(label: str, mjcf: str | Path, tip: str, base: str | None = None,
                 axis: np.ndarray | None = None, modes: tuple[Mode, ...] | None = None) -> Problem:
    """Load a model and decide which modes make sense for its chain.

    ``position`` always; ``pose`` when the tip moves in 3-D (position rank 3) and
    can turn (rotation rank >= 1); ``axis`` when it can also point its axis
    (rotation rank >= 2). A planar arm is therefore position-only, its targets in
    its plane. ``modes`` overrides the choice.
    """
    model = load_model(mjcf)
    chain = chain_info(model, tip, base)
    a = np.array([0.0, 0.0, 1.0] if axis is None else axis, dtype=float)
    a /= np.linalg.norm(a)
    r_pos, r_rot = jacobian_ranks(chain)
    skipped: dict[str, str] = {}
    if modes is None:
        chosen: list[Mode] = []
        for mode in MODES:
            if mode == "position":
                chosen.append(mode)
            elif r_pos < 3:
                skipped[mode] = f"planar chain (position rank {r_pos}): position only, targets in its plane"
            elif mode == "pose" and r_rot < 1:
                skipped[mode] = "the tip cannot turn (rotation rank 0): position only"
            elif mode == "axis" and r_rot < 2:
                skipped[mode] = f"the tip axis cannot be pointed (rotation rank {r_rot})"
            else:
                chosen.append(mode)
        modes = tuple(chosen)
    return Problem(label=label, mjcf=Path(mjcf), tip=tip, base=base or None, axis_E=a,
                   chain=chain, modes=modes, skipped=skipped)


# ---------------------------------------------------------------------------
# targets and the success test
# ---------------------------------------------------------------------------

@dataclass(frozen=True)
class TargetSet:
    """Sampled configurations and their FK targets.

    Attributes:
        q: Sampled joint configurations [rad or m], shape (N, n).
        targets: Their FK targets, length N.
        seed: RNG seed used.
    """

    q: np.ndarray
    targets: tuple[Target, ...]
    seed: int


def sample_targets(problem: Problem, n: int, seed: int = 0) -> TargetSet:
    """Sample ``n`` configurations uniformly within the limits (``default_rng(seed)``) and FK them.

    Ball joints are sampled uniformly in their cone's ball of rotation vectors.
    """
    chain = problem.chain
    rng = np.random.default_rng(seed)
    qs = chain.sample(rng, n)
    d = mujoco.MjData(chain.model)
    out = []
    for q in qs:
        X = chain_fk(chain, q, d)
        quat = np.empty(4)
        mujoco.mju_mat2Quat(quat, X[:3, :3].flatten())
        out.append(Target(X_BT=X, p_BT=X[:3, 3].copy(), R_BT=X[:3, :3].copy(), quat_BT=quat,
                          d_B=X[:3, :3] @ problem.axis_E))
    return TargetSet(q=qs, targets=tuple(out), seed=seed)


def rotation_vector(R: np.ndarray) -> np.ndarray:
    """Axis-angle vector [rad] of rotation R (angle in [0, pi]), shape (3,)."""
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(R).flatten())
    v = np.empty(3)
    mujoco.mju_quat2Vel(v, quat, 1.0)
    return v


class Checker:
    """The one success test used for every solver (module docstring).

    Args:
        problem: The arm.
        tolerance: Per-component tolerance [m or rad].
    """

    def __init__(self, problem: Problem, tolerance: float = TOLERANCE) -> None:
        self.problem = problem
        self.tolerance = tolerance
        self._data = mujoco.MjData(problem.chain.model)

    def errors(self, q: np.ndarray, target: Target, mode: Mode) -> np.ndarray:
        """Absolute error components of configuration ``q`` against ``target``: 6 (pose), 3 or 4 values."""
        X = chain_fk(self.problem.chain, q, self._data)
        e_p = np.abs(X[:3, 3] - target.p_BT)
        if mode == "position":
            return e_p
        if mode == "pose":
            # KDL-style: rotation vector of R_BE R_BT^T, components about the base axes
            return np.concatenate([e_p, np.abs(rotation_vector(X[:3, :3] @ target.R_BT.T))])
        a_B = X[:3, :3] @ self.problem.axis_E
        angle = math.atan2(np.linalg.norm(np.cross(a_B, target.d_B)), float(a_B @ target.d_B))
        return np.concatenate([e_p, [abs(angle)]])

    def judge(self, q: object, target: Target, mode: Mode) -> str:
        """``"ok"``, or why ``q`` fails: ``"no answer"`` (None), ``"invalid"`` (ill-shaped or
        non-finite), ``"limits"`` (outside a joint range), ``"error"`` (an error component too large)."""
        chain = self.problem.chain
        if q is None:
            return "no answer"
        arr = np.asarray(q, dtype=float).reshape(-1)
        if arr.shape != (chain.n,) or not np.all(np.isfinite(arr)):
            return "invalid"
        if not chain.within_limits(arr, LIMIT_SLACK):
            return "limits"
        if np.any(self.errors(arr, target, mode) >= self.tolerance):
            return "error"
        return "ok"


# ---------------------------------------------------------------------------
# timing
# ---------------------------------------------------------------------------

@dataclass(frozen=True)
class SolveOutput:
    """What an adapter returns: the configuration (or None), its iteration count and why it
    stopped, where the solver says (e.g. ``"timeout"``, ``"max_iterations"``)."""

    q: np.ndarray | None
    iterations: int | None = None
    stop: str | None = None


class Solver(Protocol):
    """What the harness needs from a solver adapter (see benchmarks/peers.py)."""

    name: str

    def unsupported(self, mode: Mode) -> str | None:
        """None if the solver can do ``mode``, else why not."""

    def prepare(self, mode: Mode) -> None:
        """Build whatever the mode needs (not timed)."""

    def solve(self, target: Target, q0: np.ndarray) -> SolveOutput:
        """Solve one target from seed ``q0`` (timed)."""


@dataclass
class CellResult:
    """Results of one solver on one arm and mode.

    Times are wall-clock per call [ms] over every attempted target (failures
    included); ``attempted < requested`` when the cell hit its time cap.
    """

    arm: str
    mode: str
    solver: str
    requested: int
    start: str = "mid"
    attempted: int = 0
    solved: int = 0
    mean_ms: float = float("nan")
    median_ms: float = float("nan")
    p95_ms: float = float("nan")
    mean_iterations: float | None = None
    failures: dict[str, int] = field(default_factory=dict)
    failure_stops: dict[str, int] = field(default_factory=dict)
    na: str | None = None
    capped: bool = False

    @property
    def rate(self) -> float:
        """Solve rate [%] over the attempted targets."""
        return 100.0 * self.solved / self.attempted if self.attempted else float("nan")


def run_cell(solver: Solver, checker: Checker, targets: TargetSet, mode: Mode, *,
             budget_s: float = BUDGET_S, max_seconds: float | None = None, warmup: int = 3,
             clock: Callable[[], float] = time.perf_counter, start: Start = "mid") -> CellResult:
    """Solve every target from the ``start`` configuration (until ``max_seconds`` of wall time),
    timing each call, and judge each answer."""
    problem = checker.problem
    res = CellResult(arm=problem.label, mode=mode, solver=solver.name, requested=len(targets.targets),
                     start=start)
    q0 = problem.start(start)
    reason = solver.unsupported(mode) or problem.no_start(start)
    if reason or q0 is None:
        res.na = reason
        return res
    solver.prepare(mode)
    for t in targets.targets[:warmup]:  # first calls (lazy imports, caches) stay out of the timing
        try:
            solver.solve(t, q0.copy())
        except Exception:  # counted when the same target comes round in the timed loop
            pass
    times: list[float] = []
    iters: list[int] = []
    failures: dict[str, int] = {}
    gc.collect()
    gc.disable()
    start = clock()
    try:
        for t in targets.targets:
            seed = q0.copy()
            t0 = clock()
            out: SolveOutput | None
            try:
                out = solver.solve(t, seed)
            except Exception:  # a peer crashing on one target is a failed solve, not a crashed run
                out = None
            dt = clock() - t0
            times.append(dt)
            if out is None:
                verdict = "exception"
            else:
                if out.iterations is not None:
                    iters.append(out.iterations)
                verdict = checker.judge(out.q, t, mode)
            if dt > budget_s and verdict != "exception":
                verdict = "timeout"
            if verdict == "ok":
                res.solved += 1
            else:
                failures[verdict] = failures.get(verdict, 0) + 1
                if out is not None and out.stop is not None:
                    res.failure_stops[out.stop] = res.failure_stops.get(out.stop, 0) + 1
            if max_seconds and clock() - start > max_seconds and len(times) < len(targets.targets):
                res.capped = True
                break
    finally:
        gc.enable()
    ms = np.array(times) * 1e3
    res.attempted = len(times)
    if len(ms):
        res.mean_ms = float(ms.mean())
        res.median_ms = float(np.median(ms))
        res.p95_ms = float(np.percentile(ms, 95))
    res.mean_iterations = float(np.mean(iters)) if iters else None
    res.failures = failures
    return res
