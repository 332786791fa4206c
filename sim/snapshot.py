"""What a World hands its readers: an immutable snapshot of the arm and its servos, and its counters."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from armctl.sim.firmware import ServoBank, error_words


def frozen(a: np.ndarray) -> np.ndarray:
    """A read-only copy of ``a``."""
    a = np.array(a, copy=True)
    a.flags.writeable = False
    return a


@dataclass(frozen=True)
class Snapshot:
    """A consistent copy of the arm and its servos at sim time ``t`` [s].

    Arrays are read-only, shape (n,), in the world's joint order:
    q [rad], qd [rad/s], effort (motor torque) [N·m], goal [rad],
    torque_enabled, moving (bool), voltage [V], temperature [°C];
    errors: one frozenset of error words per servo.
    Additions beyond the contract: duty (PWM fraction in [-1, 1]),
    current (motor current) [A], trajectory_q / trajectory_qd (the profile's
    desired position [rad] and velocity [rad/s], Dynamixel's Position/Velocity
    Trajectory), external (applied external torque) [N·m], step (physics
    step count).
    """

    t: float
    q: np.ndarray
    qd: np.ndarray
    effort: np.ndarray
    goal: np.ndarray
    torque_enabled: np.ndarray
    moving: np.ndarray
    errors: tuple[frozenset[str], ...]
    voltage: np.ndarray
    temperature: np.ndarray
    duty: np.ndarray
    current: np.ndarray
    trajectory_q: np.ndarray
    trajectory_qd: np.ndarray
    external: np.ndarray
    step: int
    watchdog_tripped: np.ndarray | None = None  # Dynamixel Bus Watchdog error per servo (bool)


@dataclass(frozen=True)
class WorldStats:
    """Counters of the stepping: steps taken; overruns = times the background
    thread fell behind real time (by more than ``max_lag``) and dropped the
    lag; lag [s] behind the requested sim time at the last check; running;
    speed (the requested sim/wall ratio)."""

    steps: int
    overruns: int
    lag: float
    running: bool
    real_time_factor: float


def bank_snapshot(b: ServoBank, g: np.ndarray, words: dict[int, frozenset[str]], *, t: float, q: np.ndarray,
                  qd: np.ndarray, external: np.ndarray, step: int) -> Snapshot:
    """A snapshot of servo bank ``b`` in joint units: ``g`` is the transmission (servo rad per joint
    unit); words: a cache of error masks' word sets (filled here); t [s], q / qd the joints' position and
    velocity, external the applied external torque, step the physics step count."""
    errors = []
    for m in b.errors.tolist():
        w = words.get(m)
        if w is None:
            w = words[m] = error_words(m)
        errors.append(w)
    return Snapshot(
        t=t, q=frozen(q), qd=frozen(qd), effort=frozen(b.effort * g),
        goal=frozen(b.goal / g), torque_enabled=frozen(b.torque_enabled), moving=frozen(b.moving),
        errors=tuple(errors), voltage=frozen(b.voltage), temperature=frozen(b.temperature),
        duty=frozen(b.duty), current=frozen(b.current), trajectory_q=frozen(b.p_ref / g),
        trajectory_qd=frozen(b.v_ref / g), external=frozen(external), step=step,
        watchdog_tripped=frozen(b.watchdog_tripped))
