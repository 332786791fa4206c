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
   (:func:`gains_from_registers`), limited to ± the torque-limit fraction.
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
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike

Vendor = Literal["feetech", "dynamixel"]

# Error words, in a fixed order; bit k of an error mask is ERRORS[k].
ERRORS: tuple[str, ...] = ("input_voltage", "overheating", "encoder", "electrical_shock", "overload")
_BIT = {name: 1 << k for k, name in enumerate(ERRORS)}

# Errors that switch the torque off by default. This is the Dynamixel factory
# Shutdown(63) = 52 (overheating, electrical shock, overload) plus "encoder",
# whose failure leaves a position loop blind. "input_voltage" only reports.
DEFAULT_SHUTDOWN: frozenset[str] = frozenset({"overheating", "electrical_shock", "overload", "encoder"})

AMBIENT_TEMPERATURE = 25.0  # [°C]


def _rpm(x: float) -> float:
    return x * 2.0 * math.pi / 60.0


def _kgcm(x: float) -> float:
    return x * 9.80665 / 100.0


@dataclass(frozen=True)
class MotorSpec:
    """Datasheet figures and firmware constants of one servo model.

    stall_torque [N·m] and no_load_speed [rad/s] at rated_voltage [V];
    stall_current / idle_current [A]; ticks_per_turn [ticks/turn] (may be
    fractional for servos with a partial-turn range, e.g. 1024 over 300°);
    factory_gains: raw (P, I, D) control-table values at delivery;
    gain_divisors / sample_period: the vendor's register scaling (see
    :func:`gains_from_registers`); overload_fraction: output torque, as a
    fraction of stall, above which the overload timer runs; overload_time [s];
    temperature_limit [°C]; voltage_range (min, max) [V]; max_velocity
    [rad/s]: the firmware's speed cap when the profile velocity is 0 (inf:
    no profile, a step); moving_threshold [rad/s]; thermal_rise [K]: steady
    temperature rise at continuous stall torque; thermal_time_constant [s].
    """

    key: str
    vendor: Vendor
    stall_torque: float
    no_load_speed: float
    rated_voltage: float
    stall_current: float
    idle_current: float
    ticks_per_turn: float
    factory_gains: tuple[int, int, int]
    gain_divisors: tuple[float, float, float]
    sample_period: float
    overload_fraction: float
    overload_time: float
    temperature_limit: float
    voltage_range: tuple[float, float]
    max_velocity: float
    moving_threshold: float
    thermal_rise: float
    thermal_time_constant: float

    @property
    def rad_per_tick(self) -> float:
        """Encoder resolution [rad/tick]."""
        return 2.0 * math.pi / self.ticks_per_turn

    @property
    def back_emf_damping(self) -> float:
        """Electrical damping of the motor at the output, stall/ω₀ [N·m·s/rad]."""
        return self.stall_torque / self.no_load_speed

    @property
    def factory_gains_si(self) -> tuple[float, float, float]:
        """Factory (kp [N·m/rad], ki [N·m/(rad·s)], kd [N·m·s/rad])."""
        return gains_from_registers(self.key, *self.factory_gains)


# --- Vendor register scaling -------------------------------------------------
# Dynamixel X (e-Manual, "Position PID Gain"): KPP = P/128, KPI = I/65536,
# KPD = D/16 act on the error in pulses and give PWM in counts, 885 counts =
# 100 % (PWM Limit); "the constant in each equation includes the sampling
# time" -- taken here as a 1 ms position loop (assumption).
_DXL_DIVISORS = (128.0 * 885.0, 65536.0 * 885.0, 16.0 * 885.0)
# Feetech STS: duty = P * error_ticks / 4000 (oscilloscope measurement on the
# STS3215: 0.166 duty per rad per unit of P = 1/3927 per tick; a static
# stiffness test of a 12 V STS3215 at factory gains, 20-30 ticks under
# 1.04 N·m, agrees within 1.5x). I and D use the same per-tick scale over a
# 1 ms loop (assumption: Feetech documents no scaling): I on the error summed
# per millisecond / 1000, D on the error change per millisecond.
_FT_DIVISORS = (4000.0, 4000.0 * 1000.0, 4000.0)
_MS = 1e-3

MOTORS: dict[str, MotorSpec] = {
    # Feetech STS3215 12 V (C018): 30 kg·cm, 45 rpm (0.222 s/60°), 2.7 A stall,
    # 180 mA no load; 4096 ticks. Factory P/I/D 32/0/32 (LeRobot writes 16/0/32).
    # Overload: Feetech Overload Torque 80 %, Protection Time 2 s; 70 °C limit.
    # Thermal: +23 K steady at ~50 % stall after 10 min (bench test) -> ~90 K at
    # stall, ~150 s time constant. Speed cap at Goal Speed 0: 3400 steps/s.
    "sts3215": MotorSpec(
        key="sts3215", vendor="feetech", stall_torque=_kgcm(30.0), no_load_speed=_rpm(45.0),
        rated_voltage=12.0, stall_current=2.7, idle_current=0.18, ticks_per_turn=4096,
        factory_gains=(32, 0, 32), gain_divisors=_FT_DIVISORS, sample_period=_MS,
        overload_fraction=0.8, overload_time=2.0, temperature_limit=70.0,
        voltage_range=(4.0, 14.0), max_velocity=3400 * 2 * math.pi / 4096,
        moving_threshold=0.1, thermal_rise=90.0, thermal_time_constant=150.0),
    # Feetech STS3250: 50 kg·cm at 12 V, 0.133 s/60° (75 rpm), 4096 ticks,
    # thermal protection 70 °C. Stall current not published here: scaled from
    # the STS3215 by torque (estimate).
    "sts3250": MotorSpec(
        key="sts3250", vendor="feetech", stall_torque=_kgcm(50.0), no_load_speed=math.radians(60.0) / 0.133,
        rated_voltage=12.0, stall_current=4.5, idle_current=0.2, ticks_per_turn=4096,
        factory_gains=(32, 0, 32), gain_divisors=_FT_DIVISORS, sample_period=_MS,
        overload_fraction=0.8, overload_time=2.0, temperature_limit=70.0,
        voltage_range=(4.0, 14.0), max_velocity=3400 * 2 * math.pi / 4096,
        moving_threshold=0.1, thermal_rise=90.0, thermal_time_constant=180.0),
    # Feetech SCS0009 (SCS series, big-endian, potentiometer): 2.3 kg·cm and
    # 0.1 s/60° at 6 V; 1024 steps over 300° (1228.8 ticks per turn).
    # SCS default P 15, D 0, I 0; 80 °C limit. Currents are estimates.
    "scs0009": MotorSpec(
        key="scs0009", vendor="feetech", stall_torque=_kgcm(2.3), no_load_speed=math.radians(60.0) / 0.1,
        rated_voltage=6.0, stall_current=0.9, idle_current=0.1, ticks_per_turn=1024 * 360.0 / 300.0,
        factory_gains=(15, 0, 0), gain_divisors=_FT_DIVISORS, sample_period=_MS,
        overload_fraction=0.8, overload_time=2.0, temperature_limit=80.0,
        voltage_range=(4.0, 8.4), max_velocity=math.radians(60.0) / 0.1,
        moving_threshold=0.1, thermal_rise=90.0, thermal_time_constant=60.0),
    # ROBOTIS XL330-M288: 0.52 N·m at 5 V, 1.47 A; 103 rpm; factory P 400, I 0, D 0;
    # Temperature Limit 70 °C. Overload time not published: 2 s (assumption).
    "xl330-m288": MotorSpec(
        key="xl330-m288", vendor="dynamixel", stall_torque=0.52, no_load_speed=_rpm(103.0),
        rated_voltage=5.0, stall_current=1.47, idle_current=0.1, ticks_per_turn=4096,
        factory_gains=(400, 0, 0), gain_divisors=_DXL_DIVISORS, sample_period=_MS,
        overload_fraction=0.9, overload_time=2.0, temperature_limit=70.0,
        voltage_range=(3.5, 7.0), max_velocity=math.inf,
        moving_threshold=10 * _rpm(0.229), thermal_rise=90.0, thermal_time_constant=60.0),
    # ROBOTIS XL430-W250: 1.4 N·m at 11.1 V, 1.3 A; 57 rpm; factory P 640, I 0,
    # D 4000; Temperature Limit 72 °C; Min/Max Voltage Limit 6.0/14.0 V.
    "xl430-w250": MotorSpec(
        key="xl430-w250", vendor="dynamixel", stall_torque=1.4, no_load_speed=_rpm(57.0),
        rated_voltage=11.1, stall_current=1.3, idle_current=0.15, ticks_per_turn=4096,
        factory_gains=(640, 0, 4000), gain_divisors=_DXL_DIVISORS, sample_period=_MS,
        overload_fraction=0.9, overload_time=2.0, temperature_limit=72.0,
        voltage_range=(6.0, 14.0), max_velocity=math.inf,
        moving_threshold=10 * _rpm(0.229), thermal_rise=90.0, thermal_time_constant=120.0),
    # ROBOTIS XM430-W350: 4.1 N·m at 12 V, 2.3 A; 46 rpm; factory P 800, I 0, D 0;
    # Temperature Limit 80 °C; Min/Max Voltage Limit 9.5/16.0 V.
    "xm430-w350": MotorSpec(
        key="xm430-w350", vendor="dynamixel", stall_torque=4.1, no_load_speed=_rpm(46.0),
        rated_voltage=12.0, stall_current=2.3, idle_current=0.15, ticks_per_turn=4096,
        factory_gains=(800, 0, 0), gain_divisors=_DXL_DIVISORS, sample_period=_MS,
        overload_fraction=0.9, overload_time=2.0, temperature_limit=80.0,
        voltage_range=(9.5, 16.0), max_velocity=math.inf,
        moving_threshold=10 * _rpm(0.229), thermal_rise=90.0, thermal_time_constant=180.0),
}


def motor_spec(model_key: str) -> MotorSpec:
    """The :class:`MotorSpec` of a model key; ``ValueError`` naming the known keys."""
    try:
        return MOTORS[model_key]
    except KeyError:
        raise ValueError(f"unknown servo model {model_key!r}; known models: {', '.join(sorted(MOTORS))}") from None


def gains_from_registers(model_key: str, p_raw: int, i_raw: int, d_raw: int) -> tuple[float, float, float]:
    """Raw control-table PID gains -> (kp [N·m/rad], ki [N·m/(rad·s)], kd [N·m·s/rad]).

    Both vendors' loops compute a PWM duty from the position error in encoder
    ticks: duty = P/dP · e + I/dI · Σe + D/dD · Δe, with Σ and Δ taken per
    loop sample (``sample_period``) and (dP, dI, dD) the spec's
    ``gain_divisors``; a duty of 1 gives stall torque at standstill. So

        kp = P/dP · stall / rad_per_tick
        ki = I/dI · stall / (rad_per_tick · T)
        kd = D/dD · stall · T / rad_per_tick

    Dynamixel X: dP = 128·885, dI = 65536·885, dD = 16·885 (e-Manual: KPP =
    P/128 etc., 885 = full PWM). Feetech STS/SCS: dP = 4000 (measured), with I
    and D on the same scale (assumed). Example: STS3215 factory P = 32 gives
    kp = 15.3 N·m/rad; XM430-W350 factory P = 800 gives kp = 18.9 N·m/rad.
    """
    spec = motor_spec(model_key)
    for name, raw in (("p_raw", p_raw), ("i_raw", i_raw), ("d_raw", d_raw)):
        if raw < 0:
            raise ValueError(f"{name} must be >= 0, got {raw}")
    dp, di, dd = spec.gain_divisors
    scale = spec.stall_torque / spec.rad_per_tick
    t = spec.sample_period
    return (p_raw / dp * scale, i_raw / di * scale / t, d_raw / dd * scale * t)


# --- Pure building blocks ----------------------------------------------------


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
    :func:`gains_from_registers`), ``overload_fraction``, ``overload_time``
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
        b_emf = self.stall / self.no_load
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
