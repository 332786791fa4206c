"""The IK's problem set-up: a ``controller.ik.Task`` checked and turned into a ``residuals.Goal``.

Frames as in ``controller.kinematics`` (B base, E tip, T target). Building the
problem is kept apart from solving it (``controller.descent``), so malformed
input is refused with a ``ValueError`` naming the argument before any solving.
"""

from __future__ import annotations

import math
import operator
from collections.abc import Sequence
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from armctl.controller.kinematics import Chain
from armctl.controller.residuals import Goal

__all__ = ["MODES", "WEIGHTS", "TaskLike", "floats", "goal", "unit", "vector"]

MODES = ("pose", "position", "axis")
WEIGHTS = {"pose": 6, "position": 3, "axis": 4}  # weights per mode; axis: x, y, z, then the direction


class TaskLike(Protocol):
    """What ``goal`` reads of a task (``controller.ik.Task`` has these fields)."""

    @property
    def target(self) -> ArrayLike: ...
    @property
    def tip(self) -> str | None: ...
    @property
    def mode(self) -> str: ...
    @property
    def axis(self) -> ArrayLike | None: ...
    @property
    def tool_axis(self) -> ArrayLike: ...
    @property
    def weights(self) -> ArrayLike | None: ...


def vector(value: ArrayLike, shape: tuple[int, ...], name: str) -> NDArray[np.float64]:
    return np.reshape(floats(value, shape, name), shape)


def floats(value: ArrayLike, shape: tuple[int, ...], name: str) -> list[float]:
    """value checked for shape and finiteness, as a flat list of floats (row-major)."""
    if type(value) is np.ndarray and value.dtype == np.float64:  # the common case, without a copy
        arr = value
    else:
        try:
            arr = np.asarray(value, dtype=float)
        except (TypeError, ValueError) as e:
            raise ValueError(f"{name} must be a numeric array of shape {shape}; got {value!r}") from e
    if arr.shape != shape:
        raise ValueError(f"{name} must have shape {shape}; got {arr.shape}")
    flat = arr.ravel().tolist()
    if not all(map(math.isfinite, flat)):
        raise ValueError(f"{name} must be finite; got {arr.tolist()}")
    return flat


def unit(value: ArrayLike, name: str) -> tuple[float, float, float]:
    x, y, z = floats(value, (3,), name)
    norm = math.sqrt(x * x + y * y + z * z)
    if norm < 1e-9:
        raise ValueError(f"{name} must be a nonzero direction; got {[x, y, z]}")
    return x / norm, y / norm, z / norm


def _rotation_ok(R: Sequence[float], tol: float = 1e-6) -> bool:
    """R (row-major 3x3) is orthonormal with determinant +1, within tol."""
    a, b, c, d, e, f, g, h, k = R
    residuals = (a * a + b * b + c * c - 1.0, d * d + e * e + f * f - 1.0, g * g + h * h + k * k - 1.0,
                 a * d + b * e + c * f, a * g + b * h + c * k, d * g + e * h + f * k)  # fmt: skip
    return max(map(abs, residuals)) <= tol and a * (e * k - f * h) - b * (d * k - f * g) + c * (d * h - e * g) > 0.0


def goal(chain: Chain, task: TaskLike, name: str) -> Goal:
    """``task`` (a ``controller.ik.Task``) checked and in the solver's float form; ValueError
    naming ``name`` (the argument it came from) when malformed, ModelError for an unknown tip."""
    if task.mode not in MODES:
        raise ValueError(f"mode must be one of {', '.join(MODES)}; got {task.mode!r}")
    tip = chain.tip_index(task.tip)
    try:
        shape = np.shape(task.target)
    except (TypeError, ValueError):
        shape = None
    R: tuple[float, ...] = ()
    if task.mode == "pose" or shape == (4, 4):
        X = floats(task.target, (4, 4), name)
        R = (*X[0:3], *X[4:7], *X[8:11])
        if max(map(abs, map(operator.sub, X[12:], (0.0, 0.0, 0.0, 1.0)))) > 1e-9 or not _rotation_ok(R):
            X4 = [X[4 * i : 4 * i + 4] for i in range(4)]
            raise ValueError(f"{name} must be a homogeneous transform with a rotation matrix (orthonormal, det +1); got {X4}")
        p = (X[3], X[7], X[11])
    else:
        p = tuple(floats(task.target, (3,), name))
    tool: tuple[float, ...] = ()
    if task.mode == "axis":
        tool = unit(task.tool_axis, "tool_axis")
        if task.axis is not None:
            R = unit(task.axis, "axis")
        elif R:
            R = tuple(sum(R[3 * i + k] * tool[k] for k in range(3)) for i in range(3))  # R_BT @ tool
        else:
            raise ValueError(f"mode 'axis' needs a direction: give {name} as a 4x4 pose or pass axis=(x, y, z)")
    elif task.mode == "position":
        R = ()
    w = None
    if task.weights is not None:
        wv = vector(task.weights, (WEIGHTS[task.mode],), "weights")
        if np.any(wv < 0) or not np.any(wv > 0):
            raise ValueError(f"weights must be >= 0 and not all 0; got {wv.tolist()}")
        if task.mode == "axis":
            wv = np.append(wv, wv[3])  # both rows of the direction error
        if not np.all(wv == 1.0):
            w = tuple(np.sqrt(wv).tolist())
    return Goal(tip, task.mode, p, R, tool, w)
