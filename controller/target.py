"""A tip target in the world frame: ``Target``, parsed and checked from what a user gives.

Frames as in ``controller.kinematics``: W world, T target. ``Target.parse`` takes
the position [m] and at most one of roll-pitch-yaw [rad], a quaternion (w, x, y,
z, MuJoCo's order) or a tool-axis direction, and refuses malformed input with a
``ValueError`` naming the argument (the CLI's option names); ``format_position``
and ``format_length`` write positions and distances [m] for messages.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

__all__ = ["ORIENTATION_TOLERANCE", "Target", "format_length", "format_position", "rot_z", "within_reach_of_numbers"]

_ORIENTATION_TOLERANCE = 1e-4  # [rad] where no orientation was asked (the arm's default tool axis)
# How close an orientation asked with --rpy/--quat/--axis must be reached, unless the user says
# otherwise: a 5-DOF arm reaches most poses only to a fraction of a degree.
ORIENTATION_TOLERANCE = math.radians(1.0)  # [rad]
# No arm reaches this far [m]: a target beyond it is solved as the point this far along its
# direction (the same closest reachable point; a 1e308 m target would overflow the solver's squares).
_FAR = 1e3


@dataclass(frozen=True)
class Target:
    """A tip target in the world frame.

    position p_WT shape (3,) [m]; rotation R_WT shape (3, 3) or None; axis: the
    world direction the arm's tool axis should point along, shape (3,) or None.
    With neither rotation nor axis the arm's default IK mode applies.
    orientation_tolerance [rad]: how close the rotation or axis must be reached.
    """

    position: np.ndarray
    rotation: np.ndarray | None = None
    axis: np.ndarray | None = None
    orientation_tolerance: float = _ORIENTATION_TOLERANCE

    @staticmethod
    def parse(
        xyz: ArrayLike,
        *,
        rpy: ArrayLike | None = None,
        quat: ArrayLike | None = None,
        axis: ArrayLike | None = None,
        orientation_tolerance: float | None = None,
    ) -> "Target":
        """Build and check a target; raises ValueError naming the bad argument.

        rpy: roll, pitch, yaw [rad] (R = Rz(yaw) Ry(pitch) Rx(roll)); quat: w, x, y, z;
        orientation_tolerance [rad] for an orientation given (default ORIENTATION_TOLERANCE).
        """
        p = _finite(xyz, 3, "target")
        tol = ORIENTATION_TOLERANCE if orientation_tolerance is None else float(orientation_tolerance)
        if not (math.isfinite(tol) and 0 < tol <= math.pi):
            raise ValueError(f"--orientation-tolerance must be within (0, 180] deg, got {math.degrees(tol):g} deg")
        given = [name for name, v in (("--rpy", rpy), ("--quat", quat), ("--axis", axis)) if v is not None]
        if len(given) > 1:
            raise ValueError(f"give one of --rpy, --quat, --axis, not {' and '.join(given)}")
        rotation = None
        direction = None
        if rpy is not None:
            r, pch, y = _finite(rpy, 3, "--rpy")
            rotation = rot_z(y) @ _ry(pch) @ _rx(r)
        elif quat is not None:
            w, x, yq, z = _finite(quat, 4, "--quat")
            norm = math.sqrt(w * w + x * x + yq * yq + z * z)
            if norm < 1e-9:
                raise ValueError("--quat must not be zero")
            w, x, yq, z = (v / norm for v in (w, x, yq, z))
            rotation = np.array(
                [
                    [1 - 2 * (yq * yq + z * z), 2 * (x * yq - z * w), 2 * (x * z + yq * w)],
                    [2 * (x * yq + z * w), 1 - 2 * (x * x + z * z), 2 * (yq * z - x * w)],
                    [2 * (x * z - yq * w), 2 * (yq * z + x * w), 1 - 2 * (x * x + yq * yq)],
                ]
            )
        elif axis is not None:
            a = _finite(axis, 3, "--axis")
            n = float(np.linalg.norm(a))
            if n < 1e-9:
                raise ValueError("--axis must not be the zero vector")
            direction = a / n
        if rotation is None and direction is None:
            return Target(p)
        return Target(p, rotation, direction, tol)

    def expressed_in(self, X_AW: np.ndarray) -> Target:
        """This target in frame A, given X_AW, shape (4, 4): p_AT = R_AW p_WT + p_AW, R_AT = R_AW R_WT,
        and the tool-axis direction turned by R_AW (the tolerance as it is)."""
        R_AW, p_AW = X_AW[:3, :3], X_AW[:3, 3]
        return dataclasses.replace(
            self,
            position=R_AW @ self.position + p_AW,
            rotation=None if self.rotation is None else R_AW @ self.rotation,
            axis=None if self.axis is None else R_AW @ self.axis,
        )

    def pose(self) -> np.ndarray:
        """X_WT, shape (4, 4) (identity rotation when none was given)."""
        X = np.eye(4)
        X[:3, 3] = self.position
        if self.rotation is not None:
            X[:3, :3] = self.rotation
        return X


def within_reach_of_numbers(target: Target) -> Target:
    """``target``, or, beyond _FAR, the point _FAR along its direction (the same orientation asked)."""
    p = np.asarray(target.position, dtype=float)
    if math.hypot(*p) <= _FAR:
        return target
    u = p / np.max(np.abs(p))  # scaled first: |p| itself may overflow
    return dataclasses.replace(target, position=u * (_FAR / float(np.linalg.norm(u))))


def _finite(values: ArrayLike, size: int, name: str) -> np.ndarray:
    try:
        a = np.asarray(values, dtype=float).reshape(-1)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{name} must be {size} numbers, got {values!r}") from e
    if a.size != size:
        raise ValueError(f"{name} must be {size} numbers, got {a.size}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite numbers, got {' '.join(f'{v:g}' for v in a)}")
    return a


def _rx(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=float)


def _ry(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=float)


def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=float)


def format_position(v: ArrayLike) -> str:
    """A position [m] as "(x, y, z)": 0.1 mm steps, or 3 significant digits where that would be long."""
    return "(" + ", ".join(f"{x:.4f}" if abs(x) < 1e4 else f"{x:.3g}" for x in np.asarray(v, dtype=float)) + ")"


def format_length(d: float) -> str:
    """A distance [m] for a message: in mm up to 10 m, else in m with 3 significant digits."""
    if not math.isfinite(d):
        return f"more than {np.finfo(float).max:.3g} m"
    return f"{d * 1000:.1f} mm" if d < 10.0 else f"{d:.3g} m"
