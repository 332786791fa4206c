"""Straight Cartesian lines of the tip: ``plan_line``, IK per waypoint, timed by ``controller.trajectory``.

The tip follows the segment p_W0 -> p_WT (and, for a pose line, the rotation
R_W0 -> R_WT by slerp). Waypoints along it are solved by the caller's IK, each
warm-started from the previous one, and refined where a segment's
joint-interpolated midpoint strays from the line; the joint path through them is
timed with the one minimum-jerk law of ``controller.trajectory``, so the limits
hold along it as between any in-limit waypoints. A line that cannot be followed
(a waypoint out of reach, a jump between IK branches, a deviation that halving
does not cure) is refused with ``PathError`` while planning: nothing moves.

Frames: W world, E tip, T target; ``X_WE`` is the 4x4 pose of E in W.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Literal, Protocol

import mujoco
import numpy as np
from numpy.typing import ArrayLike

from armctl.controller.trajectory import JointLimits, JointTrajectory, as_joints, min_jerk_duration
from armctl.models.errors import ArmError

__all__: Sequence[str] = ("IKResultLike", "LineOptions", "PathError", "PathProblem", "plan_line")


class IKResultLike(Protocol):
    """The part of an IK result plan_line uses (controller.ik.IKResult has it)."""

    q: np.ndarray
    success: bool
    position_error: float


# solve(target, q_warm) -> IK result; target is p_WT shape (3,) or X_WT shape (4, 4).
Solve = Callable[[np.ndarray, np.ndarray], IKResultLike]
# fk(q) -> X_WE shape (4, 4).
ForwardKinematics = Callable[[np.ndarray], np.ndarray]

PathProblem = Literal["unreachable", "jump", "deviation"]


class PathError(ArmError):
    """A Cartesian line cannot be followed; raised while planning, so nothing has moved.

    index: the waypoint that failed; point: p_WT of that waypoint, shape (3,) [m];
    fraction: where along the line (0 = start, 1 = target); problem: what went wrong.
    """

    def __init__(self, message: str, *, index: int, point: np.ndarray, fraction: float, problem: PathProblem) -> None:
        super().__init__(message)
        self.index = index
        self.point = np.asarray(point, dtype=float)
        self.fraction = fraction
        self.problem = problem


@dataclass(frozen=True)
class LineOptions:
    """Knobs of plan_line.

    max_joint_step: largest change of any joint between neighbouring waypoints [rad];
    tolerance: allowed tip deviation from the line at the joint-interpolated midpoint
    of each segment [m]; orientation_tolerance: the same for pose lines [rad];
    spacing / angular_spacing: initial waypoint spacing [m] / [rad]; max_halvings:
    how often a segment may be halved before the line is refused.
    """

    max_joint_step: float = 0.2
    tolerance: float = 0.5e-3
    orientation_tolerance: float = 5e-3
    spacing: float = 0.01
    angular_spacing: float = 0.1
    max_halvings: int = 8


@dataclass(frozen=True)
class _Line:
    """p_WT(sigma) on the segment p0 -> p1, R_WT(sigma) by slerp (pose lines only)."""

    p0: np.ndarray
    p1: np.ndarray
    quat0: np.ndarray | None = None  # w-x-y-z
    rot_axis: np.ndarray = field(default_factory=lambda: np.zeros(3))  # of R_W0^T R_WT, in the start frame
    angle: float = 0.0  # [rad]

    @property
    def is_pose(self) -> bool:
        return self.quat0 is not None

    def position(self, sigma: float) -> np.ndarray:
        return (1.0 - sigma) * self.p0 + sigma * self.p1

    def rotation(self, sigma: float) -> np.ndarray:
        assert self.quat0 is not None
        dq = np.zeros(4)
        mujoco.mju_axisAngle2Quat(dq, self.rot_axis, sigma * self.angle)
        quat = np.zeros(4)
        mujoco.mju_mulQuat(quat, self.quat0, dq)  # R_WT(sigma) = R_W0 * R_0(sigma): rotate in the start frame
        R = np.zeros(9)
        mujoco.mju_quat2Mat(R, quat)
        return R.reshape(3, 3)

    def target(self, sigma: float) -> np.ndarray:
        p = self.position(sigma)
        if not self.is_pose:
            return p
        X = np.eye(4)
        X[:3, :3] = self.rotation(sigma)
        X[:3, 3] = p
        return X


def _quat(R: np.ndarray) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R, dtype=float).reshape(9))
    return q


def _rotation_angle(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Angle [rad] of the rotation between R_a and R_b."""
    c = 0.5 * (np.trace(R_a.T @ R_b) - 1.0)
    return float(np.arccos(np.clip(c, -1.0, 1.0)))


def _make_line(X_W0: np.ndarray, target: np.ndarray) -> _Line:
    p0 = X_W0[:3, 3].copy()
    if target.shape == (3,):
        return _Line(p0, target.copy())
    if target.shape != (4, 4):
        raise ValueError(f"target: expected p_WT shape (3,) or X_WT shape (4, 4), got {target.shape}")
    q0 = _quat(X_W0[:3, :3])
    q1 = _quat(target[:3, :3])
    if np.dot(q0, q1) < 0:  # the shorter way round
        q1 = -q1
    q0_inv = np.zeros(4)
    mujoco.mju_negQuat(q0_inv, q0)
    rel = np.zeros(4)
    mujoco.mju_mulQuat(rel, q0_inv, q1)
    rotvec = np.zeros(3)
    mujoco.mju_quat2Vel(rotvec, rel, 1.0)  # axis * angle, in the start frame
    angle = float(np.linalg.norm(rotvec))
    rot_axis = rotvec / angle if angle > 1e-12 else np.array([1.0, 0.0, 0.0])
    return _Line(p0, target[:3, 3].copy(), q0, rot_axis, angle)


def plan_line(
    q_start: ArrayLike,
    target: ArrayLike,
    *,
    solve: Solve,
    fk: ForwardKinematics,
    limits: JointLimits,
    speed: float = 1.0,
    tool_axis: ArrayLike | None = None,
    options: LineOptions = LineOptions(),
) -> JointTrajectory:
    """Straight-line tip move from the pose at q_start to ``target``, IK per waypoint.

    q_start: shape (n,) [rad] (clipped into the limits); target: p_WT shape (3,) [m]
    (position line, orientation left to ``solve``) or X_WT shape (4, 4) (position on
    the line, orientation by slerp). ``solve(target_k, q_prev)`` is called for each
    waypoint, warm-started from the previous one; ``fk(q)`` gives X_WE (4, 4).
    tool_axis: for a pose target, shape (3,) in the tip frame: only this axis's
    direction (``R_WT(sigma) @ tool_axis``) is held to the slerp, the roll about it
    is free, as for IK mode "axis" on a 5-DOF arm.

    Waypoints start ``options.spacing`` apart; a segment is halved while its IK
    fails (an answer within a tenth of the line's tolerances counts as reached,
    whatever the solver's own verdict), its largest joint step exceeds
    ``max_joint_step``, or the tip at the joint-space midpoint strays more than
    ``tolerance`` from the line. After
    ``max_halvings`` halvings the line is refused with a PathError naming the
    waypoint, the point and the fraction of the line; planning happens before
    any motion, so nothing has moved. The returned trajectory passes the
    waypoints with min-jerk timing along the line.
    """
    q0 = np.clip(as_joints(q_start, limits, "q_start"), limits.lower, limits.upper)
    target = np.asarray(target, dtype=float)
    line = _make_line(np.asarray(fk(q0), dtype=float), target)
    opt = options
    axis = None if tool_axis is None else np.asarray(tool_axis, dtype=float) / np.linalg.norm(tool_axis)

    length = float(np.linalg.norm(line.p1 - line.p0))
    steps = max(1, math.ceil(length / opt.spacing), math.ceil(line.angle / opt.angular_spacing))
    min_gap = 1.0 / (steps * 2**opt.max_halvings)

    fractions = [0.0]
    points = [q0]
    todo = [k / steps for k in range(steps, 0, -1)]  # a stack: pop() gives increasing fractions
    todo[0] = 1.0  # exact, so the last waypoint is the target itself
    while todo:
        sigma = todo[-1]
        s_prev, q_prev = fractions[-1], points[-1]
        result = solve(line.target(sigma), q_prev)
        q = np.asarray(result.q, dtype=float)
        in_limits = bool(np.all((q >= limits.lower - 1e-9) & (q <= limits.upper + 1e-9)))
        problem: PathProblem | None = None
        detail = ""
        if not (in_limits and (result.success or _near_miss(result, opt))):
            problem = "unreachable"
            if not in_limits:
                detail = "the IK answer is outside the joint limits"
            else:
                detail = f"IK misses it by {1e3 * float(result.position_error):.2f} mm"
                orientation_error = getattr(result, "orientation_error", None)  # not every solver reports it
                if orientation_error:
                    detail += f" and {float(orientation_error):.4f} rad"

        else:
            step = np.abs(q - q_prev)
            j = int(np.argmax(step))
            if step[j] > opt.max_joint_step:
                problem = "jump"
                detail = f"{limits.names[j]!r} would jump {step[j]:.3f} rad (limit {opt.max_joint_step:.3f} rad): a singularity or an IK branch switch"
            else:
                dev, rot_dev = _midpoint_deviation(fk, line, q_prev, q, s_prev, sigma, axis)
                if dev > opt.tolerance or rot_dev > opt.orientation_tolerance:
                    problem = "deviation"
                    detail = f"tip strays {1e3 * dev:.2f} mm / {rot_dev:.4f} rad from the line between waypoints"
        if problem is None:
            fractions.append(sigma)
            points.append(q)
            todo.pop()
            continue
        if sigma - s_prev <= min_gap * 1.0001:
            p = line.position(sigma)
            raise PathError(
                f"the straight line cannot be followed at {100 * sigma:.1f}% of its length "
                f"(waypoint {len(fractions)}, point [{p[0]:.4f}, {p[1]:.4f}, {p[2]:.4f}] m): "
                + ("it leaves the reachable workspace; " if problem == "unreachable" else "")
                + f"{detail}; nothing was moved",
                index=len(fractions),
                point=p,
                fraction=sigma,
                problem=problem,
            )
        todo.append(0.5 * (s_prev + sigma))

    f = np.array(fractions)
    p = np.stack(points)
    return JointTrajectory(f, p, min_jerk_duration(f, p, limits, speed=speed))


def _near_miss(result: IKResultLike, opt: LineOptions) -> bool:
    """An IK answer short of the solver's own (much tighter) tolerance but well inside the line's.

    Near the edge of what a 5-DOF arm can do with its tool axis, the best answer
    can stall microns from a waypoint: for following a line that is on it.
    """
    orientation_error = getattr(result, "orientation_error", None) or 0.0
    return result.position_error <= 0.1 * opt.tolerance and orientation_error <= 0.1 * opt.orientation_tolerance


def _midpoint_deviation(
    fk: ForwardKinematics,
    line: _Line,
    q_a: np.ndarray,
    q_b: np.ndarray,
    s_a: float,
    s_b: float,
    axis: np.ndarray | None,
) -> tuple[float, float]:
    """Tip position [m] and orientation [rad] deviation at the joint-space midpoint of a segment.

    The trajectory is at 0.5 (q_a + q_b) exactly when the path fraction is the
    mean of the two, so that is the line point it is compared with. With a tool
    axis only that axis's direction counts.
    """
    X = np.asarray(fk(0.5 * (q_a + q_b)), dtype=float)
    s_mid = 0.5 * (s_a + s_b)
    dev = float(np.linalg.norm(X[:3, 3] - line.position(s_mid)))
    if not line.is_pose:
        return dev, 0.0
    R_line = line.rotation(s_mid)
    if axis is None:
        return dev, _rotation_angle(X[:3, :3], R_line)
    c = float(np.dot(X[:3, :3] @ axis, R_line @ axis))
    return dev, float(np.arccos(np.clip(c, -1.0, 1.0)))
