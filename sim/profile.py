"""The motion profile a servo's firmware turns a goal into: a trapezoid, or a triangle for short moves.

Limited by the profile velocity and acceleration (``inf``: unlimited); a new
goal mid-move continues from the present desired velocity ("velocity
override"), as in the ROBOTIS e-Manual's profile description and on Feetech STS.
"""

from __future__ import annotations

import numpy as np


def profile_step(p: np.ndarray, v: np.ndarray, goal: np.ndarray, v_max: np.ndarray,
                 a_max: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Advance the desired trajectory (p [rad], v [rad/s]) by dt [s] toward goal.

    Time-optimal under |v| ≤ v_max and |dv/dt| ≤ a_max (inf: unlimited), from
    the present desired velocity (velocity override). Braking follows the
    discrete-time curve v = -a dt/2 + sqrt((a dt/2)² + 2 a |e|), so it lands
    on the goal without overshoot. Arrays of shape (n,); returns new arrays.
    """
    e = goal - p
    s = np.abs(e)
    sign = np.sign(e)
    finite_a = np.isfinite(a_max)
    a = np.where(finite_a, a_max, 0.0)
    half = 0.5 * a * dt
    with np.errstate(invalid="ignore"):
        v_brake = np.where(finite_a, -half + np.sqrt(half * half + 2.0 * a * s), s / dt)
    v_des = sign * np.minimum(v_max, v_brake)
    # accelerate at most a dt per step; braking onto the curve may be sharper
    dv = np.where(finite_a, np.clip(v_des - v, -a * dt, a * dt), v_des - v)
    v_new = v + dv
    braking = (np.abs(v_des) < np.abs(v)) & (v_des * v >= 0.0)
    v_new = np.where(braking & (np.abs(v_new) > np.abs(v_des)), v_des, v_new)
    p_new = p + v_new * dt
    # last step: the goal is within this step's travel and we may stop here
    arrive = (s <= np.abs(v_new) * dt + 1e-12) & (np.abs(v_new) <= np.where(finite_a, a * dt * 1.5, np.inf) + 1e-12)
    arrive |= s < 1e-12
    p_new = np.where(arrive, goal, p_new)
    v_new = np.where(arrive, 0.0, v_new)
    return p_new, v_new
