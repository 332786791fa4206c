"""The servo models' motors and firmware constants, as data: datasheet figures with their sources.

This is the simulation's own copy of the servo facts (the drivers keep
theirs): the independent oracle the drivers are tested against.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

Vendor = Literal["feetech", "dynamixel"]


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

def _feetech_sts(key: str, **figures: Any) -> MotorSpec:
    """An STS-series servo: 4096 ticks per turn, the STS gain scaling and what the series shares
    (Overload Torque 80 %, Protection Time 2 s, 70 °C limit, 4-14 V, factory P/I/D 32/0/32, a speed
    cap at Goal Speed 0 of 3400 steps/s), with the model's own ``figures``."""
    return MotorSpec(key=key, vendor="feetech", rated_voltage=12.0, ticks_per_turn=4096, factory_gains=(32, 0, 32),
                     gain_divisors=_FT_DIVISORS, sample_period=_MS, overload_fraction=0.8, overload_time=2.0,
                     temperature_limit=70.0, voltage_range=(4.0, 14.0), max_velocity=3400 * 2 * math.pi / 4096,
                     moving_threshold=0.1, thermal_rise=90.0, **figures)


def _dynamixel_x(key: str, **figures: Any) -> MotorSpec:
    """An X-series servo: 4096 ticks per turn, the e-Manual's gain scaling and what the series shares
    (no speed cap: Profile Velocity 0 is a step; Moving Threshold 10 x 0.229 rpm; overload time not
    published: 2 s (assumption)), with the model's own ``figures``."""
    return MotorSpec(key=key, vendor="dynamixel", ticks_per_turn=4096, gain_divisors=_DXL_DIVISORS,
                     sample_period=_MS, overload_fraction=0.9, overload_time=2.0, max_velocity=math.inf,
                     moving_threshold=10 * _rpm(0.229), thermal_rise=90.0, **figures)


MOTORS: dict[str, MotorSpec] = {
    # Feetech STS3215 12 V (C018): 30 kg·cm, 45 rpm (0.222 s/60°), 2.7 A stall,
    # 180 mA no load; 4096 ticks. Factory P/I/D 32/0/32 (LeRobot writes 16/0/32).
    # Overload: Feetech Overload Torque 80 %, Protection Time 2 s; 70 °C limit.
    # Thermal: +23 K steady at ~50 % stall after 10 min (bench test) -> ~90 K at
    # stall, ~150 s time constant. Speed cap at Goal Speed 0: 3400 steps/s.
    "sts3215": _feetech_sts("sts3215", stall_torque=_kgcm(30.0), no_load_speed=_rpm(45.0), stall_current=2.7,
                            idle_current=0.18, thermal_time_constant=150.0),
    # Feetech STS3250: 50 kg·cm at 12 V, 0.133 s/60° (75 rpm), 4096 ticks,
    # thermal protection 70 °C. Stall current not published here: scaled from
    # the STS3215 by torque (estimate).
    "sts3250": _feetech_sts("sts3250", stall_torque=_kgcm(50.0), no_load_speed=math.radians(60.0) / 0.133,
                            stall_current=4.5, idle_current=0.2, thermal_time_constant=180.0),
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
    "xl330-m288": _dynamixel_x("xl330-m288", stall_torque=0.52, no_load_speed=_rpm(103.0), rated_voltage=5.0,
                               stall_current=1.47, idle_current=0.1, factory_gains=(400, 0, 0),
                               temperature_limit=70.0, voltage_range=(3.5, 7.0), thermal_time_constant=60.0),
    # ROBOTIS XL430-W250: 1.4 N·m at 11.1 V, 1.3 A; 57 rpm; factory P 640, I 0,
    # D 4000; Temperature Limit 72 °C; Min/Max Voltage Limit 6.0/14.0 V.
    "xl430-w250": _dynamixel_x("xl430-w250", stall_torque=1.4, no_load_speed=_rpm(57.0), rated_voltage=11.1,
                               stall_current=1.3, idle_current=0.15, factory_gains=(640, 0, 4000),
                               temperature_limit=72.0, voltage_range=(6.0, 14.0), thermal_time_constant=120.0),
    # ROBOTIS XM430-W350: 4.1 N·m at 12 V, 2.3 A; 46 rpm; factory P 800, I 0, D 0;
    # Temperature Limit 80 °C; Min/Max Voltage Limit 9.5/16.0 V.
    "xm430-w350": _dynamixel_x("xm430-w350", stall_torque=4.1, no_load_speed=_rpm(46.0), rated_voltage=12.0,
                               stall_current=2.3, idle_current=0.15, factory_gains=(800, 0, 0),
                               temperature_limit=80.0, voltage_range=(9.5, 16.0), thermal_time_constant=180.0),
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
