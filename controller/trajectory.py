"""Joint trajectories: minimum-jerk timing and joint-space moves (straight Cartesian lines, timed
the same way, are ``controller.cartesian``).

Every trajectory here is a path through joint space traversed with one
minimum-jerk timing law::

    q(t) = path(s(t / T)),   s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5,   tau in [0, 1]

``path`` is piecewise linear in joint space through waypoints ``points[k]`` at
path fractions ``fractions[k]`` (0 = start, 1 = goal). A joint-space move has
two waypoints; a Cartesian line has one waypoint per IK solution along the line.
Because ``s`` maps [0, 1] onto [0, 1] and the path between waypoints is a convex
combination of them, every sample lies inside the box spanned by in-limit
waypoints: the limits hold everywhere along the path, not just at the waypoints.

Time scaling: along a segment with slope ``m = dq/dsigma`` the joint velocity is
``m * s'(tau) / T`` and its peak is ``1.875 |m| / T``; the acceleration is
``(q'' s'^2 + m s'') / T^2`` with ``max |s''| = 5.7735``. ``T`` is the smallest
duration that keeps both under the per-joint limits, divided by the speed fraction.

Frames and names follow the project's monogram style: ``X_WE`` is the 4x4 pose
of the tip E in the world W, ``p_WE`` its position [m], ``R_WE`` its rotation.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike

from armctl.models.errors import LimitError

# Peaks of the min-jerk profile's derivatives on tau in [0, 1]:
# s'(1/2) = 15/8 and |s''(1/2 -+ sqrt(3)/6)| = 10/sqrt(3).
PEAK_VELOCITY = 1.875
PEAK_ACCELERATION = 10.0 / math.sqrt(3.0)  # 5.7735


def min_jerk(tau: ArrayLike) -> np.ndarray:
    """Min-jerk profile s(tau) for tau in [0, 1] (clipped outside): s(0) = 0, s(1) = 1 exactly."""
    x = np.clip(np.asarray(tau, dtype=float), 0.0, 1.0)
    return x**3 * (10.0 + x * (-15.0 + 6.0 * x))


def min_jerk_rate(tau: ArrayLike) -> np.ndarray:
    """ds/dtau = 30 tau^2 (1 - tau)^2 (zero outside [0, 1])."""
    x = np.clip(np.asarray(tau, dtype=float), 0.0, 1.0)
    return 30.0 * x**2 * (1.0 - x) ** 2


class Trajectory(Protocol):
    """What the control loop streams: a duration [s] and joint positions at any time."""

    @property
    def duration(self) -> float: ...

    def sample(self, t: ArrayLike) -> np.ndarray: ...


@dataclass(frozen=True)
class JointLimits:
    """Per-joint limits used for planning, all shape (n,).

    lower/upper [rad]; max_velocity [rad/s] > 0; max_acceleration [rad/s^2] > 0;
    names label the joints in messages (default "joint 0", "joint 1", ...).
    """

    lower: np.ndarray
    upper: np.ndarray
    max_velocity: np.ndarray
    max_acceleration: np.ndarray
    names: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        arrays = {}
        for name in ("lower", "upper", "max_velocity", "max_acceleration"):
            a = np.array(getattr(self, name), dtype=float).reshape(-1)
            a.setflags(write=False)
            arrays[name] = a
        n = arrays["lower"].size
        for name, a in arrays.items():
            if n == 0 or a.size != n:
                raise ValueError(f"JointLimits.{name}: expected shape ({n},), got ({a.size},)")
            object.__setattr__(self, name, a)
        if not np.all(arrays["lower"] < arrays["upper"]):
            raise ValueError("JointLimits: need lower < upper for every joint")
        for name in ("max_velocity", "max_acceleration"):
            if not np.all((arrays[name] > 0) & np.isfinite(arrays[name])):
                raise ValueError(f"JointLimits.{name}: every value must be finite and > 0")
        names = tuple(self.names) or tuple(f"joint {i}" for i in range(n))
        if len(names) != n:
            raise ValueError(f"JointLimits.names: expected {n} names, got {len(names)}")
        object.__setattr__(self, "names", names)

    @property
    def n(self) -> int:
        return self.lower.size

    def require_within(self, q: np.ndarray, what: str, *, tol: float = 1e-9) -> None:
        """Raise LimitError naming the first joint of ``q`` [rad] outside the limits."""
        bad = np.flatnonzero((q < self.lower - tol) | (q > self.upper + tol))
        if bad.size:
            i = int(bad[0])
            raise LimitError(
                f"{what}: {q[i]:.4f} rad for {self.names[i]!r} is outside its limits "
                f"[{self.lower[i]:.4f}, {self.upper[i]:.4f}] rad; nothing was moved"
            )


@dataclass(frozen=True)
class JointTrajectory:
    """A min-jerk-timed, piecewise-linear joint path; see the module docstring.

    fractions: shape (m,), strictly increasing from 0 to 1 (path fraction of each
    waypoint); points: shape (m, n) [rad]; duration: T [s] (0 = already there).
    ``sample(T)`` returns ``points[-1]`` exactly.
    """

    fractions: np.ndarray
    points: np.ndarray
    duration: float

    def __post_init__(self) -> None:
        f = np.array(self.fractions, dtype=float).reshape(-1)
        p = np.array(self.points, dtype=float)
        if p.ndim != 2 or p.shape[0] != f.size or f.size < 2:
            raise ValueError(f"JointTrajectory: need fractions (m,) and points (m, n) with m >= 2, got {f.shape}, {p.shape}")
        if f[0] != 0.0 or f[-1] != 1.0 or not np.all(np.diff(f) > 0):
            raise ValueError("JointTrajectory.fractions must increase strictly from 0 to 1")
        if not np.all(np.isfinite(p)):
            raise ValueError("JointTrajectory.points must be finite")
        if not (math.isfinite(self.duration) and self.duration >= 0):
            raise ValueError(f"JointTrajectory.duration must be finite and >= 0, got {self.duration!r}")
        f.setflags(write=False)
        p.setflags(write=False)
        object.__setattr__(self, "fractions", f)
        object.__setattr__(self, "points", p)
        object.__setattr__(self, "duration", float(self.duration))

    @property
    def start(self) -> np.ndarray:
        """First waypoint, shape (n,) [rad]."""
        return self.points[0]

    @property
    def goal(self) -> np.ndarray:
        """Last waypoint, shape (n,) [rad]."""
        return self.points[-1]

    def _tau(self, t: ArrayLike) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        if self.duration == 0.0:
            return np.ones_like(t)
        return np.clip(t / self.duration, 0.0, 1.0)

    def _segment(self, sigma: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        f = self.fractions
        i = np.clip(np.searchsorted(f, sigma, side="right") - 1, 0, f.size - 2)
        w = (sigma - f[i]) / (f[i + 1] - f[i])
        return i, np.clip(w, 0.0, 1.0)

    def sample(self, t: ArrayLike) -> np.ndarray:
        """Joint positions at time(s) t [s]: shape (n,) for a scalar, (k, n) for shape (k,).

        Times before 0 give the start, after the duration the goal (exactly).
        """
        sigma = min_jerk(self._tau(t))
        i, w = self._segment(sigma)
        w = w[..., None]
        # (1-w) a + w b (not a + w (b-a)) so that w = 1 gives b bit for bit.
        return (1.0 - w) * self.points[i] + w * self.points[i + 1]

    def velocity(self, t: ArrayLike) -> np.ndarray:
        """Joint velocities at time(s) t [rad/s], same shapes as ``sample``."""
        tau = self._tau(t)
        if self.duration == 0.0:
            return np.zeros(tau.shape + (self.points.shape[1],))
        i, _ = self._segment(min_jerk(tau))
        slope = (self.points[i + 1] - self.points[i]) / (self.fractions[i + 1] - self.fractions[i])[..., None]
        return slope * (min_jerk_rate(tau) / self.duration)[..., None]

    def waypoint_times(self) -> np.ndarray:
        """Time [s] at which each waypoint is passed, shape (m,) (inverts s by bisection)."""
        lo = np.zeros_like(self.fractions)
        hi = np.ones_like(self.fractions)
        for _ in range(60):  # s is monotonic on [0, 1]; 60 halvings reach double precision
            mid = 0.5 * (lo + hi)
            below = min_jerk(mid) < self.fractions
            lo = np.where(below, mid, lo)
            hi = np.where(below, hi, mid)
        tau = 0.5 * (lo + hi)
        # s is flat at both ends, so bisection there is only good to ~1e-6: pin the ends.
        tau[0], tau[-1] = 0.0, 1.0
        return tau * self.duration


def min_jerk_duration(
    fractions: np.ndarray, points: np.ndarray, limits: JointLimits, *, speed: float = 1.0
) -> float:
    """Shortest duration T [s] that keeps the path under the velocity/acceleration limits.

    fractions: shape (m,); points: shape (m, n) [rad]; speed: fraction (0, 1] of the
    limits (T is divided by it). Slopes m_k = dq/dsigma per segment bound the
    velocity (1.875 |m| / T); slope changes between segments (the path's curvature)
    add to the acceleration bound, peaks taken together so the bound is conservative.
    """
    if not 0.0 < speed <= 1.0:
        raise ValueError(f"speed must be in (0, 1], got {speed!r}")
    slopes = np.abs(np.diff(points, axis=0) / np.diff(fractions)[:, None])  # (m-1, n)
    m_max = slopes.max(axis=0)
    if len(fractions) > 2:
        # Curvature d2q/dsigma2 at interior waypoints from the slope change over the mean segment length.
        dm = np.abs(np.diff(np.diff(points, axis=0) / np.diff(fractions)[:, None], axis=0))
        dsig = 0.5 * (np.diff(fractions)[1:] + np.diff(fractions)[:-1])
        c_max = (dm / dsig[:, None]).max(axis=0)
    else:
        c_max = np.zeros_like(m_max)
    t_vel = PEAK_VELOCITY * m_max / limits.max_velocity
    t_acc = np.sqrt((PEAK_ACCELERATION * m_max + PEAK_VELOCITY**2 * c_max) / limits.max_acceleration)
    return float(max(t_vel.max(), t_acc.max())) / speed


def plan_joint_move(q_start: ArrayLike, q_goal: ArrayLike, limits: JointLimits, *, speed: float = 1.0) -> JointTrajectory:
    """Min-jerk move in joint space from q_start to q_goal, both shape (n,) [rad].

    The goal must be inside the limits (LimitError otherwise). The start is the
    present position and is clipped into the limits (a joint resting a hair
    outside after calibration is brought back along the path).
    """
    q0 = as_joints(q_start, limits, "q_start")
    q1 = as_joints(q_goal, limits, "q_goal")
    limits.require_within(q1, "goal")
    q0 = np.clip(q0, limits.lower, limits.upper)
    fractions = np.array([0.0, 1.0])
    points = np.stack([q0, q1])
    return JointTrajectory(fractions, points, min_jerk_duration(fractions, points, limits, speed=speed))


def as_joints(q: ArrayLike, limits: JointLimits, name: str) -> np.ndarray:
    a = np.asarray(q, dtype=float)
    if a.shape != (limits.n,):
        raise ValueError(f"{name}: expected shape ({limits.n},), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: joint positions must be finite")
    return a


__all__: Sequence[str] = (
    "JointLimits",
    "JointTrajectory",
    "Trajectory",
    "as_joints",
    "min_jerk",
    "min_jerk_duration",
    "min_jerk_rate",
    "plan_joint_move",
)
