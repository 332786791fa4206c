"""Servo firmware as it behaves, in SI units: profile, PID, motor, protections.

``MOTORS`` (datasheet figures: torque, speed, resolution, gains) is the
simulation's own copy on purpose, apart from the drivers' table
(``drivers/tables.py``): the stand-in hardware is the independent oracle the
drivers are tested against, so it shares no fact with them;
tests/test_servo_facts.py checks both against the vendors' manuals.

Everything here is numpy over a bank of servos (one entry per joint) so the
world can evaluate all joints of an arm in a handful of vector operations per
physics step. Nothing here imports MuJoCo: the physics hands in the joint
angles/velocities and takes back joint torques.

The chain one servo runs every control period (as in the ROBOTIS e-Manual's
position-controller block diagram, and the same shape on Feetech STS):

1. **Profile**: the goal position is turned into a desired trajectory
   (position ``p_ref``, velocity ``v_ref``) limited by the profile velocity and
   acceleration -- a trapezoid, or a triangle for short moves; a new goal
   mid-move continues from the present desired velocity ("velocity override").
   A profile velocity of 0 / ``inf`` means "unlimited" as the vendors define it:
   a step on Dynamixel, the firmware's top speed on Feetech.
2. **PID** on the encoder reading (quantised to whole ticks, like the real
   encoder): duty = kp e + ki ∫e + kd ė, in the vendor's register scaling
   (:func:`sim.motors.gains_from_registers`), limited to ± the torque-limit fraction.
3. **Motor** (DC motor driven by PWM): τ = stall (duty − ω / ω₀), clipped to
   ± stall. At full duty this is exactly the datasheet torque-speed line
   τ_max(ω) = stall (1 − |ω|/ω₀) in the driving direction.
4. **Protections**: sustained output torque above the overload threshold for
   the overload time latches ``"overload"``; a first-order thermal model
   latches ``"overheating"`` at the temperature limit; supply voltage outside
   the allowed range raises ``"input_voltage"``. Errors stay latched until
   :meth:`ServoBank.reboot`; shutdown errors switch the torque off, and an
   overload that is not one leaves the output limited to the protective
   torque (Feetech's Unloading Condition / Protective Torque).

Back-EMF and the MJCF: published MJCF fits of servo joints fold the motor's
electrical damping (stall/ω₀, e.g. 2.94/4.71 = 0.62 N·m·s/rad for the
STS3215, the fitted joint damping is 0.60) into the joint's ``damping``. The
bank therefore takes the part of the MJCF damping that stands for back-EMF
(``model_damping``, at most stall/ω₀) and adds it back while the torque is on,
so the joint sees the DC-motor law exactly once whether or not the model
already carries it. With torque off the driver is off and the motor is open
circuit -- a free shaft, not a shorted one -- so the same back-EMF part is taken
away again and only the gearbox remains: the MJCF's ``frictionloss`` (gear
friction), any damping beyond stall/ω₀, and the armature. No vendor publishes
a back-drive friction figure for the STS3215 or the XL330/XL430 that would hold
an arm, so an unsupported joint falls as users report (SERVOS.md, "the arm
dropping when torque goes off at exit"); see sim/README.md.

Stiffness, as on the real servos: with factory gains (P only) a servo holds a
load L with an error of about L / kp. STS3215 at P = 32: kp = 15.3 N·m/rad,
so the SO-101 elbow's ~0.45 N·m of gravity costs ~1.5° (a bench test of a
12 V STS3215 measured 20-30 ticks under 1.04 N·m); LeRobot's P = 16 doubles
that. An I gain removes the error over time.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
import numpy as np
from numpy.typing import ArrayLike

from armctl.sim.motors import MotorSpec, motor_spec
from armctl.sim.profile import profile_step


# Error words, in a fixed order; bit k of an error mask is ERRORS[k].
ERRORS: tuple[str, ...] = ("input_voltage", "overheating", "encoder", "electrical_shock", "overload")
_BIT = {name: 1 << k for k, name in enumerate(ERRORS)}

# Errors that switch the torque off by default. This is the Dynamixel factory
# Shutdown(63) = 52 (overheating, electrical shock, overload) plus "encoder",
# whose failure leaves a position loop blind. "input_voltage" only reports.
DEFAULT_SHUTDOWN: frozenset[str] = frozenset({"overheating", "electrical_shock", "overload", "encoder"})

AMBIENT_TEMPERATURE = 25.0  # [°C]


def error_words(mask: int) -> frozenset[str]:
    """Error bit mask -> frozenset of error words."""
    return frozenset(name for name in ERRORS if mask & _BIT[name])


def error_mask(words: Sequence[str] | frozenset[str]) -> int:
    """Error words -> bit mask; ``ValueError`` for an unknown word."""
    m = 0
    for w in words:
        if w not in _BIT:
            raise ValueError(f"unknown servo error {w!r}; known errors: {', '.join(ERRORS)}")
        m |= _BIT[w]
    return m


# --- The bank: per-servo state, vectorised -------------------------------------


@dataclass(frozen=True)
class BankOutput:
    """What one firmware update produced, arrays of shape (n,).

    torque: to apply to the joints [N·m] (motor torque plus the back-EMF part
    the MJCF damping takes away again); effort: the motor's output torque
    [N·m]; duty in [-1, 1]; current [A] (signed, motor only); moving (bool).
    """

    torque: np.ndarray
    effort: np.ndarray
    duty: np.ndarray
    current: np.ndarray
    moving: np.ndarray


class ServoBank:
    """The firmware state of n servos (one per joint), updated together.

    Public arrays (shape (n,)) are the servos' RAM in SI: ``goal`` [rad],
    ``torque_enabled``, ``profile_velocity`` [rad/s] (inf = unlimited),
    ``profile_acceleration`` [rad/s²] (inf = unlimited), ``torque_limit``
    (fraction of full duty), ``kp``/``ki``/``kd`` (SI, see
    :func:`sim.motors.gains_from_registers`), ``overload_fraction``, ``overload_time``
    [s], ``protective_torque``, ``moving_threshold`` [rad/s]; state:
    ``p_ref``/``v_ref`` (the profile's desired trajectory),
    ``integral`` [rad·s], ``overload_timer`` [s], ``temperature`` [°C],
    ``errors`` (bit masks, see :data:`ERRORS`), ``supply_voltage`` [V] and
    ``voltage`` [V]. Mutate them through the methods, which keep the
    invariants (torque cannot come on while a shutdown error is latched).
    """

    def __init__(self, motors: Sequence[str], *, model_damping: ArrayLike | None = None,
                 quantize: bool = True, supply_resistance: float = 0.05) -> None:
        if not motors:
            raise ValueError("motors: at least one servo model is needed")
        self.specs: tuple[MotorSpec, ...] = tuple(motor_spec(k) for k in motors)
        n = self.n = len(self.specs)
        sp = self.specs
        self.stall = np.array([s.stall_torque for s in sp])
        self.no_load = np.array([s.no_load_speed for s in sp])
        self.stall_current = np.array([s.stall_current for s in sp])
        self.idle_current = np.array([s.idle_current for s in sp])
        self.rad_per_tick = np.array([s.rad_per_tick for s in sp])
        self.v_cap = np.array([s.max_velocity for s in sp])
        self.moving_threshold = np.array([s.moving_threshold for s in sp])
        self.temperature_limit = np.array([s.temperature_limit for s in sp])
        self.v_min = np.array([s.voltage_range[0] for s in sp])
        self.v_max = np.array([s.voltage_range[1] for s in sp])
        self.thermal_rise = np.array([s.thermal_rise for s in sp])
        self.thermal_tau = np.array([s.thermal_time_constant for s in sp])
        b_emf = np.array([s.back_emf_damping for s in sp])
        md = np.zeros(n) if model_damping is None else np.asarray(model_damping, dtype=float).reshape(n)
        self.model_damping = np.clip(md, 0.0, b_emf)
        self.quantize = quantize
        self.supply_resistance = float(supply_resistance)
        # RAM (settings)
        self.goal = np.zeros(n)
        self.torque_enabled = np.zeros(n, dtype=bool)
        self.profile_velocity = np.full(n, np.inf)
        self.profile_acceleration = np.full(n, np.inf)
        self.torque_limit = np.ones(n)
        g = np.array([s.factory_gains_si for s in sp])
        self.kp, self.ki, self.kd = g[:, 0].copy(), g[:, 1].copy(), g[:, 2].copy()
        self.overload_fraction = np.array([s.overload_fraction for s in sp])
        self.overload_time = np.array([s.overload_time for s in sp])
        self.shutdown_mask = np.full(n, error_mask(DEFAULT_SHUTDOWN), dtype=np.int64)
        self.protective_torque = np.ones(n)  # duty limit while "overload" is latched without a shutdown
        self.effort_limit = np.ones(n)  # output torque limit, fraction of stall (a current loop: Dynamixel mode 5)
        self._any_effort_limit = False
        # Dynamixel Bus Watchdog: time allowed without a packet [s] (0 = off), when the last one came, tripped.
        # Counted on the host's clock (``clock``, monotonic [s]), not in simulated time: the packets' rhythm is
        # the host's, and a bus run faster than real time must not make a 50 Hz host look like a 12 Hz one.
        self.clock = time.monotonic
        self.watchdog_time = np.zeros(n)
        self.watchdog_fed = np.zeros(n)
        self.watchdog_tripped = np.zeros(n, dtype=bool)
        self._any_watchdog = False
        self.supply_voltage = np.array([s.rated_voltage for s in sp])
        # Feetech STS/SCS loop shaping (0 = none): dead zones [rad] either side of the goal in which the
        # output is off, and the minimum output duty outside them (see set_dead_zone / set_min_duty)
        self.dead_zone_pos = np.zeros(n)
        self.dead_zone_neg = np.zeros(n)
        self.min_duty = np.zeros(n)
        self._any_shaping = False
        # state
        self.p_ref = np.zeros(n)
        self.v_ref = np.zeros(n)
        self.integral = np.zeros(n)
        self.overload_timer = np.zeros(n)
        self.temperature = np.full(n, AMBIENT_TEMPERATURE)
        self.errors = np.zeros(n, dtype=np.int64)
        self.voltage = self.supply_voltage.copy()
        self.effort = np.zeros(n)
        self.duty = np.zeros(n)
        self.current = np.zeros(n)
        self.moving = np.zeros(n, dtype=bool)
        self._any_ki = bool((self.ki > 0.0).any())
        self._any_protected = False
        self._idle_total = float(self.idle_current.sum())
        self._thermal_dt = -1.0
        self._thermal_k = np.zeros(n)

    @classmethod
    def single(cls, model_key: str, **kw: object) -> "ServoBank":
        """A bank of one servo (handy in tests)."""
        return cls([model_key], **kw)  # type: ignore[arg-type]

    # -------------------------------------------------------------- commands
    def reset(self, q: ArrayLike) -> None:
        """Power-on state at joint angles q [rad]: torque off, goal = q, no errors, ambient temperature."""
        q = np.asarray(q, dtype=float).reshape(self.n)
        self.goal[:] = q
        self.p_ref[:] = q
        self.v_ref[:] = 0.0
        self.torque_enabled[:] = False
        self.integral[:] = 0.0
        self.overload_timer[:] = 0.0
        self.temperature[:] = AMBIENT_TEMPERATURE
        self.errors[:] = 0
        self._any_protected = False
        self.effort[:] = 0.0
        self.duty[:] = 0.0
        self.current[:] = 0.0
        self.moving[:] = False

    def set_torque(self, i: int, on: bool, q: float, qd: float = 0.0) -> bool:
        """Torque Enable of servo i; q/qd: present angle/velocity. Returns the resulting state.

        Enabling restarts the profile from the present position and velocity
        (no jump) and clears the integrator; it is refused while a shutdown
        error is latched (only :meth:`reboot` clears it).
        """
        if on and not self.torque_enabled[i]:
            if self.errors[i] & self.shutdown_mask[i]:
                return False
            self.p_ref[i] = q
            self.v_ref[i] = qd
            self.integral[i] = 0.0
            self.overload_timer[i] = 0.0
        self.torque_enabled[i] = bool(on)
        return bool(self.torque_enabled[i])

    def set_goal(self, i: int, goal: float) -> None:
        """Goal position of servo i [rad]; the profile picks it up on the next update."""
        if not math.isfinite(goal):
            raise ValueError(f"goal must be finite, got {goal!r}")
        self.goal[i] = float(goal)

    def set_profile(self, i: int, velocity: float | None = None, acceleration: float | None = None) -> None:
        """Profile limits of servo i: velocity [rad/s], acceleration [rad/s²]; 0 or inf = unlimited."""
        if velocity is not None:
            if not velocity >= 0.0:
                raise ValueError(f"profile_velocity must be >= 0 [rad/s], got {velocity!r}")
            self.profile_velocity[i] = math.inf if velocity == 0.0 else float(velocity)
        if acceleration is not None:
            if not acceleration >= 0.0:
                raise ValueError(f"profile_acceleration must be >= 0 [rad/s^2], got {acceleration!r}")
            self.profile_acceleration[i] = math.inf if acceleration == 0.0 else float(acceleration)

    def set_torque_limit(self, i: int, fraction: float) -> None:
        """Duty (torque) limit of servo i as a fraction of full scale, in [0, 1]."""
        if not 0.0 <= fraction <= 1.0:
            raise ValueError(f"torque_limit must be in [0, 1], got {fraction!r}")
        self.torque_limit[i] = float(fraction)

    def set_gains(self, i: int, kp: float, ki: float, kd: float) -> None:
        """PID gains of servo i in SI (kp [N·m/rad], ki [N·m/(rad·s)], kd [N·m·s/rad])."""
        for name, val in (("kp", kp), ("ki", ki), ("kd", kd)):
            if not (math.isfinite(val) and val >= 0.0):
                raise ValueError(f"{name} must be finite and >= 0, got {val!r}")
        self.kp[i], self.ki[i], self.kd[i] = float(kp), float(ki), float(kd)
        self.integral[i] = 0.0
        self._any_ki = bool((self.ki > 0.0).any())

    def set_overload(self, i: int, fraction: float | None = None, time: float | None = None) -> None:
        """Overload threshold (fraction of stall torque) and time [s] of servo i."""
        if fraction is not None:
            if not 0.0 < fraction <= 1.0:
                raise ValueError(f"overload fraction must be in (0, 1], got {fraction!r}")
            self.overload_fraction[i] = float(fraction)
        if time is not None:
            if not time > 0.0:
                raise ValueError(f"overload time must be > 0 [s], got {time!r}")
            self.overload_time[i] = float(time)

    def set_protective_torque(self, i: int, fraction: float) -> None:
        """Duty limit of servo i while "overload" is latched but not a shutdown error, in [0, 1].

        Feetech STS: Protective Torque, the output left after overload
        protection when the Unloading Condition does not switch torque off.
        """
        if not 0.0 <= fraction <= 1.0:
            raise ValueError(f"protective torque must be in [0, 1], got {fraction!r}")
        self.protective_torque[i] = float(fraction)

    def set_effort_limit(self, i: int, fraction: float) -> None:
        """Output torque limit of servo i as a fraction of stall torque, in [0, 1].

        A current loop around the PWM stage (Dynamixel current-based position
        mode: Goal Current bounds the position loop's demand, e-Manual
        "Operating Mode(11)"): it bounds the torque whatever the speed, where a
        duty limit (:meth:`set_torque_limit`) bounds it less the faster the
        motor turns.
        """
        if not 0.0 <= fraction <= 1.0:
            raise ValueError(f"effort limit must be in [0, 1], got {fraction!r}")
        self.effort_limit[i] = float(fraction)
        self._any_effort_limit = bool((self.effort_limit < 1.0).any())

    def set_watchdog(self, i: int, seconds: float) -> None:
        """Dynamixel Bus Watchdog of servo i: stop after ``seconds`` [s] without a packet; 0 = off.

        e-Manual "Bus Watchdog(98)": it watches while torque is on; when no
        instruction packet arrives for longer than the set time the servo
        stops ("the Profile Acceleration and Profile Velocity are applied as
        0": it holds where it is) and the error stays until 0 is written,
        which also switches the watchdog off. Arming restarts the count.
        """
        if not (math.isfinite(seconds) and seconds >= 0.0):
            raise ValueError(f"watchdog time must be finite and >= 0 [s], got {seconds!r}")
        self.watchdog_time[i] = float(seconds)
        self.watchdog_fed[i] = self.clock()
        if seconds == 0.0:
            self.watchdog_tripped[i] = False
        self._any_watchdog = bool((self.watchdog_time > 0.0).any())

    def feed_watchdog(self, i: int) -> None:
        """A packet reached servo i: its Bus Watchdog starts counting again (lock-free, one store)."""
        self.watchdog_fed[i] = self.clock()

    def set_temperature_limit(self, i: int, celsius: float) -> None:
        """Temperature [°C] at which servo i latches "overheating" (Dynamixel Temperature Limit(31), Feetech Max Temperature Limit(13))."""
        if not math.isfinite(celsius):
            raise ValueError(f"temperature limit must be finite [°C], got {celsius!r}")
        self.temperature_limit[i] = float(celsius)

    def set_voltage_limits(self, i: int, low: float, high: float) -> None:
        """Input voltage range [V] of servo i; outside it "input_voltage" latches (Min/Max Voltage Limit)."""
        if not (math.isfinite(low) and math.isfinite(high) and 0.0 <= low):
            raise ValueError(f"voltage limits must be finite and >= 0 [V], got {low!r}, {high!r}")
        self.v_min[i], self.v_max[i] = float(low), float(high)

    def set_moving_threshold(self, i: int, speed: float) -> None:
        """Speed [rad/s] above which servo i reports moving (Dynamixel Moving Threshold)."""
        if not (math.isfinite(speed) and speed >= 0.0):
            raise ValueError(f"moving threshold must be finite and >= 0 [rad/s], got {speed!r}")
        self.moving_threshold[i] = float(speed)

    def set_dead_zone(self, i: int, positive: float, negative: float) -> None:
        """Dead zones [rad] of servo i: no output while the goal is at most this far above / below.

        Feetech STS/SCS CW / CCW Dead Zone (addresses 26 / 27, in steps, factory 1): the
        memory table's "insensitive zone" -- within it the position counts as reached.
        """
        if not (positive >= 0.0 and negative >= 0.0):
            raise ValueError(f"dead zones must be >= 0 [rad], got ({positive!r}, {negative!r})")
        self.dead_zone_pos[i], self.dead_zone_neg[i] = float(positive), float(negative)
        self._any_shaping = bool(self.dead_zone_pos.any() or self.dead_zone_neg.any() or self.min_duty.any())

    def set_min_duty(self, i: int, fraction: float) -> None:
        """Smallest output duty of servo i while it drives towards the goal, in [0, 1].

        Feetech STS/SCS Minimum Startup Force (address 24, 0.1 % of full output, factory
        16): the least output the loop gives outside the dead zones, to break static friction.
        """
        if not 0.0 <= fraction <= 1.0:
            raise ValueError(f"minimum duty must be in [0, 1], got {fraction!r}")
        self.min_duty[i] = float(fraction)
        self._any_shaping = bool(self.dead_zone_pos.any() or self.dead_zone_neg.any() or self.min_duty.any())

    def set_shutdown(self, i: int, errors: Sequence[str] | frozenset[str]) -> None:
        """Which error words switch servo i's torque off (Dynamixel Shutdown register)."""
        self.shutdown_mask[i] = error_mask(errors)

    def inject_error(self, i: int, error: str) -> None:
        """Latch an error word on servo i (torque goes off if it is a shutdown error)."""
        self.errors[i] |= error_mask([error])
        if self.errors[i] & self.shutdown_mask[i]:
            self.torque_enabled[i] = False
        self._any_protected = bool((self.errors & _BIT["overload"]).any())

    def reboot(self, i: int, q: float) -> None:
        """Reboot servo i at present angle q [rad]: errors cleared, torque off, profile at q.

        Settings (gains, profile, limits) are kept; temperature is physical and stays.
        """
        self.errors[i] = 0
        self._any_protected = bool((self.errors & _BIT["overload"]).any())
        self.torque_enabled[i] = False
        self.set_watchdog(i, 0.0)  # RAM back to its default: Bus Watchdog 0
        self.p_ref[i] = q
        self.v_ref[i] = 0.0
        self.integral[i] = 0.0
        self.overload_timer[i] = 0.0

    # ---------------------------------------------------------------- update
    def update(self, q: np.ndarray, qd: np.ndarray, dt: float) -> BankOutput:
        """One control period of every servo: q [rad], qd [rad/s] -> torques [N·m]."""
        on = self.torque_enabled
        all_on = bool(on.all())
        # profile (skipped while every trajectory rests on its goal, the common case)
        if not (np.array_equal(self.p_ref, self.goal) and not self.v_ref.any()):
            v_lim = np.where(np.isinf(self.profile_velocity), self.v_cap, self.profile_velocity)
            self.p_ref, self.v_ref = profile_step(self.p_ref, self.v_ref, self.goal, v_lim,
                                                  self.profile_acceleration, dt)
        if not all_on:  # with torque off the trajectory follows the joint (nothing to catch up on)
            self.p_ref = np.where(on, self.p_ref, q)
            self.v_ref = np.where(on, self.v_ref, 0.0)

        q_meas = np.round(q / self.rad_per_tick) * self.rad_per_tick if self.quantize else q
        e = self.p_ref - q_meas
        if self._any_shaping:  # Feetech dead zones: within them the position counts as reached
            inside = ((e >= 0.0) & (e <= self.dead_zone_pos + 1e-12)) | ((e < 0.0) & (-e <= self.dead_zone_neg + 1e-12))
            e = np.where(inside, 0.0, e)
        tau_pid = self.kp * e + self.kd * (self.v_ref - qd)
        if self._any_ki:
            tau_pid += self.ki * self.integral
        lim = self.torque_limit
        if self._any_protected:
            lim = np.where(self.errors & _BIT["overload"], np.minimum(lim, self.protective_torque), lim)
        duty_cmd = tau_pid / self.stall
        if self._any_shaping:  # Feetech Minimum Startup Force: at least min_duty towards the goal outside the dead zones
            weak = (e != 0.0) & (e * duty_cmd > 0.0) & (np.abs(duty_cmd) < self.min_duty)
            duty_cmd = np.where(weak, np.sign(duty_cmd) * self.min_duty, duty_cmd)
        duty = np.minimum(np.maximum(duty_cmd, -lim), lim)
        if self._any_ki:
            # integrate only while the output is not pinned at the limit (anti-windup)
            pinned = (duty != duty_cmd) & (e * duty_cmd > 0.0)
            self.integral = np.where(on & ~pinned, self.integral + e * dt, np.where(on, self.integral, 0.0))
        effort = self.stall * (duty - qd / self.no_load)
        cap = self.stall * self.effort_limit if self._any_effort_limit else self.stall
        effort = np.minimum(np.maximum(effort, -cap), cap)
        torque = effort + self.model_damping * qd
        if not all_on:
            duty = np.where(on, duty, 0.0)
            effort = np.where(on, effort, 0.0)
            # Torque off: the driver's bridge is off and the motor's terminals are open (a free
            # shaft, not a shorted one), so the back-EMF part of the MJCF damping is taken away
            # too; only the gearbox's friction (the MJCF frictionloss) and inertia remain.
            torque = np.where(on, torque, self.model_damping * qd)
        frac = np.abs(effort) / self.stall
        current = self.stall_current * effort / self.stall

        # overload: output torque above the threshold for overload_time (leaky timer)
        over = frac >= self.overload_fraction * (1.0 - 1e-9)
        self.overload_timer = np.where(over, self.overload_timer + dt, np.maximum(self.overload_timer - dt, 0.0))
        tripped = self.overload_timer >= self.overload_time
        # temperature: first order toward ambient + rise * (tau/stall)^2
        if dt != self._thermal_dt:
            self._thermal_dt = dt
            self._thermal_k = 1.0 - np.exp(-dt / self.thermal_tau)
        self.temperature += (AMBIENT_TEMPERATURE + self.thermal_rise * frac * frac - self.temperature) * self._thermal_k
        hot = self.temperature >= self.temperature_limit
        # supply: one source, a small series resistance shared by the bus
        self.voltage = self.supply_voltage - self.supply_resistance * float(np.abs(current).sum() + self._idle_total)
        bad_v = (self.voltage < self.v_min) | (self.voltage > self.v_max)
        if tripped.any() or hot.any() or bad_v.any():
            new = (np.where(tripped, _BIT["overload"], 0) | np.where(hot, _BIT["overheating"], 0)
                   | np.where(bad_v, _BIT["input_voltage"], 0))
            self.errors = self.errors | new
            self.overload_timer = np.where(tripped, 0.0, self.overload_timer)
            self._any_protected = bool((self.errors & _BIT["overload"]).any())
            off = (self.errors & self.shutdown_mask) != 0
            self.torque_enabled = self.torque_enabled & ~off

        if self._any_watchdog:
            self._run_watchdog(q)

        moving = np.abs(qd) > self.moving_threshold
        moving |= on & ((self.p_ref != self.goal) | (self.v_ref != 0.0))
        self.effort, self.duty, self.current, self.moving = effort, duty, current, moving
        return BankOutput(torque=torque, effort=effort, duty=duty, current=current, moving=moving)

    def _run_watchdog(self, q: np.ndarray) -> None:
        """Bus Watchdog: time without a packet while armed and torque is on; trip = stop where it is."""
        now = self.clock()
        armed = (self.watchdog_time > 0.0) & self.torque_enabled & ~self.watchdog_tripped
        fed = self.watchdog_fed
        fed[~armed] = now  # it only counts while armed with torque on
        trip = armed & (now - fed > self.watchdog_time)
        if trip.any():
            self.watchdog_tripped |= trip
            self.goal = np.where(trip, q, self.goal)
            self.p_ref = np.where(trip, q, self.p_ref)
            self.v_ref = np.where(trip, 0.0, self.v_ref)
            self.integral = np.where(trip, 0.0, self.integral)
