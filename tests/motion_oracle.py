"""Closed forms the tests hold the firmware model against (test-only: the simulation does not use them).

``profile_duration``: how long the ideal trapezoid / triangle profile takes;
``motor_torque`` / ``torque_speed_limit``: the DC-motor law at the output
shaft and the bounds it puts on the output torque.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike


def profile_duration(distance: float, velocity: float, acceleration: float) -> float:
    """Time [s] the ideal profile takes for ``distance`` [rad] from rest to rest.

    velocity [rad/s] and acceleration [rad/s²] may be ``inf`` (unlimited).
    Trapezoid when the cruise speed is reached (d ≥ v²/a), triangle otherwise.
    """
    d = abs(distance)
    if d == 0.0:
        return 0.0
    v, a = velocity, acceleration
    if math.isinf(v) and math.isinf(a):
        return 0.0
    if math.isinf(a):
        return d / v
    if math.isinf(v) or d < v * v / a:
        return 2.0 * math.sqrt(d / a)
    return d / v + v / a


def motor_torque(duty: ArrayLike, omega: ArrayLike, stall_torque: ArrayLike, no_load_speed: ArrayLike) -> np.ndarray:
    """DC motor at the output shaft: τ = stall (duty − ω/ω₀), clipped to ± stall [N·m].

    duty in [-1, 1]; omega [rad/s]. At duty = 1 and 0 ≤ ω ≤ ω₀ this is the
    datasheet torque-speed line; beyond the line the motor brakes.
    """
    stall = np.asarray(stall_torque, dtype=float)
    tau = stall * (np.asarray(duty, dtype=float) - np.asarray(omega, dtype=float) / np.asarray(no_load_speed))
    return np.clip(tau, -stall, stall)


def torque_speed_limit(omega: ArrayLike, stall_torque: ArrayLike, no_load_speed: ArrayLike,
                       torque_limit: ArrayLike = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """(lowest, highest) output torque [N·m] at ω [rad/s] with duty limited to ± torque_limit."""
    lo = motor_torque(-np.asarray(torque_limit, dtype=float), omega, stall_torque, no_load_speed)
    hi = motor_torque(np.asarray(torque_limit, dtype=float), omega, stall_torque, no_load_speed)
    return lo, hi
