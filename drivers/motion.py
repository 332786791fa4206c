"""Motion helpers every bus shares, serial or simulated: per-joint limits, a slow glide to a pose.

Nothing here touches a port (no pyserial, no SDK): :class:`drivers.sim.SimDriver`
uses them as the serial drivers do.
"""

from __future__ import annotations

import math
import time

import numpy as np
from numpy.typing import ArrayLike

from armctl.drivers.base import ServoBus
from armctl.models.errors import ConfigError


def per_joint(values: ArrayLike | None, n: int, name: str) -> np.ndarray | None:
    """A per-joint limit such as max_velocity [rad/s]: None, or shape (n,) of positive finite values."""
    if values is None:
        return None
    a = np.asarray(values, dtype=float)
    if a.shape != (n,) or not np.all(np.isfinite(a)) or np.any(a <= 0):
        raise ConfigError(f"{name}: expected {n} positive finite values, got {values!r}")
    return a


def glide_to(
    bus: ServoBus,
    target: ArrayLike,
    *,
    speed: float = 0.6,
    rate: float = 50.0,
    tolerance: float = 0.03,
    settle_timeout: float = 2.0,
) -> None:
    """Move to ``target`` [rad] on a straight joint-space line at ``speed`` [rad/s], then wait to settle.

    Used for the REST exit policy so the arm does not jump to its rest pose at
    full servo speed. Returns when every joint is within ``tolerance`` [rad] or
    after ``settle_timeout`` [s].
    """
    goal = np.clip(np.asarray(target, dtype=float), bus.lower, bus.upper)
    start = np.clip(bus.read_positions(), bus.lower, bus.upper)  # a joint may rest just past a limit
    steps = max(1, int(math.ceil(float(np.max(np.abs(goal - start))) / speed * rate)))
    t0 = time.monotonic()
    for k in range(1, steps + 1):
        bus.write_goals(start + (goal - start) * (k / steps))
        delay = t0 + k / rate - time.monotonic()
        if delay > 0:
            time.sleep(delay)
    deadline = time.monotonic() + settle_timeout
    while time.monotonic() < deadline:
        if np.max(np.abs(bus.read_positions() - goal)) < tolerance:
            return
        time.sleep(1.0 / rate)
