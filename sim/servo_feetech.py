"""Feetech (STS / SCS) firmware behaviour of a virtual servo.

``present = actual - Homing Offset`` wrapped to one turn in position mode
(0); goals are clamped to the angle limits as the firmware does (no error bit
exists for it); sign-magnitude encodings per table. The Lock flag does not
refuse EEPROM writes: with Lock = 1 the value takes effect but is not kept
over a power cycle (Feetech's memory table: "with the lock on, values written
to EPROM addresses are not saved at power off"). Writes to read-only
registers are ignored without an error bit (a Feetech status byte has none
for it). Torque Enable = 128 stores the present position as the new middle
(offset so that present reads 2048). Goal Time [ms] sets the speed when Goal
Speed is 0. Mode 3 (step) takes goals without wrap or clamp; an Operating
Mode outside 0..3 is not taken. Min/Max Input Voltage and Max Temperature
Limit bound the voltage and overheat bits, CW/CCW Dead Zone and Minimum
Startup Force shape the loop, Maximum Acceleration caps the profile (see
``FeetechRules.limits``; sources and assumptions in sim/README.md).
"""

from __future__ import annotations

from typing import Any

from armctl.sim.servo_vendor import TWO_PI, VendorRules
from armctl.sim.tables import Reg, RegisterSpec

# Feetech registers that set the firmware's limits and loop shaping (see FeetechRules.limits).
_FEETECH_LIMIT_REGS = frozenset({Reg.MAX_VOLTAGE_LIMIT, Reg.MIN_VOLTAGE_LIMIT, Reg.TEMPERATURE_LIMIT,
                                 Reg.CW_DEAD_ZONE, Reg.CCW_DEAD_ZONE, Reg.MINIMUM_STARTUP_FORCE})
_FEETECH_ACCELERATION_REGS = frozenset({Reg.ACCELERATION, Reg.MAXIMUM_ACCELERATION})


class FeetechRules(VendorRules):
    """Feetech behaviour of ``servo``: wrap and clamp, Lock, middle calibration, limits and loop shaping."""

    shutdown_reg = Reg.UNLOADING_CONDITION
    profile_velocity_reg = Reg.GOAL_SPEED
    profile_acceleration_reg = Reg.ACCELERATION

    # ------------------------------------------------------------------ position registers
    def present_ticks(self, q: float) -> int:
        s, t = self.servo, self.servo.table
        e = s.encoder(q)
        if t.wraps:
            actual = round(e) % s.steps
        else:
            actual = min(max(round(e), 0), t.position_max)
        present = actual - s.get(Reg.HOMING_OFFSET)
        if s.mode() == 0 and t.wraps:
            present %= s.steps
        return int(present)

    def goal_to_q(self, goal: int) -> float:
        s = self.servo
        actual = goal + s.get(Reg.HOMING_OFFSET)
        if s.mode() == 0 and s.table.wraps:
            actual %= s.steps
        return s.q_of_encoder(actual)

    def clamp_goal(self, raw: int) -> int:
        s = self.servo
        lo, hi = s.get(Reg.MIN_POSITION_LIMIT), s.get(Reg.MAX_POSITION_LIMIT)
        if lo == 0 and hi == 0:
            return raw  # both limits 0: multi-turn / wheel use, no clamp
        return min(max(raw, lo), hi)

    def _calibrate_middle(self, q_now: float) -> None:
        """Feetech Torque Enable = 128: offset such that the present position reads 2048 (half a turn)."""
        s = self.servo
        if Reg.HOMING_OFFSET not in s.table:
            return
        actual = round(s.encoder(q_now)) % s.steps
        offset = actual - s.steps // 2
        lo, hi = s.table.spec(Reg.HOMING_OFFSET).value_range()
        s.set(Reg.HOMING_OFFSET, min(max(offset, lo), hi))

    # ------------------------------------------------------------------ limits and loop shaping
    def boot_command(self) -> dict[str, Any]:
        return self.limits()

    def limits(self) -> dict[str, Any]:
        """Feetech STS/SCS: voltage and temperature limits, dead zones and Minimum Startup Force.

        Feetech's STS/SCS memory table: Max / Min Input Voltage (14 / 15, 0.1 V) and Max
        Temperature Limit (13, °C) are the bounds of the input-voltage and overheat
        status bits (the Unloading Condition bits decide whether torque goes off);
        CW / CCW Dead Zone (26 / 27, steps) are the insensitive zones about the goal;
        Minimum Startup Force (24, 0.1 % of full output) is the least output outside
        them. CW is taken as decreasing steps (assumption: the table names no sign).
        """
        s, t = self.servo, self.servo.table
        out: dict[str, Any] = {}
        if Reg.MAX_VOLTAGE_LIMIT in t and Reg.MIN_VOLTAGE_LIMIT in t:
            lo = s.get(Reg.MIN_VOLTAGE_LIMIT) * t.units.voltage
            hi = s.get(Reg.MAX_VOLTAGE_LIMIT) * t.units.voltage
            out["voltage_limits"] = (min(lo, hi), max(lo, hi))
        if Reg.TEMPERATURE_LIMIT in t:
            out["temperature_limit"] = float(s.get(Reg.TEMPERATURE_LIMIT))
        if Reg.CW_DEAD_ZONE in t and Reg.CCW_DEAD_ZONE in t:
            step = TWO_PI / s.tpt * s.scale  # joint units per step
            up, down = s.get(Reg.CCW_DEAD_ZONE) * step, s.get(Reg.CW_DEAD_ZONE) * step
            out["dead_zone"] = (up, down) if s.mount_sign > 0 else (down, up)
        if Reg.MINIMUM_STARTUP_FORCE in t:
            out["min_duty"] = min(s.get(Reg.MINIMUM_STARTUP_FORCE), 1000) / 1000.0
        return out

    def cap_acceleration(self, a: int) -> int:
        s = self.servo
        if Reg.MAXIMUM_ACCELERATION in s.table:
            # Feetech Maximum Acceleration (85, 100 steps/s² as Acceleration): a cap on the
            # acceleration the profile uses, 0 = none. Feetech's published STS3215 memory table
            # does not list this address (LeRobot's feetech tables say so and write 254 "to
            # speed up acceleration and deceleration"): the cap is an assumption.
            cap = s.get(Reg.MAXIMUM_ACCELERATION)
            if cap > 0:
                a = cap if a == 0 else min(a, cap)
        return a

    # ------------------------------------------------------------------ writes
    def after_store(self, touched: list[RegisterSpec], old: bytes) -> None:
        """Feetech: a register value outside what the memory table allows is not taken.

        STS Operating Mode is 0..3 (position, constant speed, PWM, step; Feetech's STS
        memory table, address 33). The status byte has no error bit for it, so the servo
        answers as usual and keeps the old value (assumption: the table gives the range,
        not what the firmware does outside it).
        """
        s = self.servo
        for spec in touched:
            if spec.reg is Reg.OPERATING_MODE and s.get(Reg.OPERATING_MODE) not in s.table.operating_modes:
                s.mem[spec.address : spec.end] = old[spec.address : spec.end]

    def persists(self) -> bool:
        # Lock = 0: the value is saved; Lock = 1: it only lives until power off.
        return self.servo.get(Reg.LOCK) == 0

    def torque_enable(self, value: int, q_now: float, snap: Any) -> bool:
        if value != 128:
            return False
        s = self.servo
        self._calibrate_middle(q_now)
        s.set(Reg.TORQUE_ENABLE, 1 if snap.torque_enabled[s.joint] else 0)
        return True

    def on_write(self, regs: set[Reg], snap: Any, time_based: bool) -> dict[str, Any]:
        cmd: dict[str, Any] = {}
        if regs & _FEETECH_LIMIT_REGS:
            cmd.update(self.limits())
        if regs & _FEETECH_ACCELERATION_REGS:
            cmd["profile_acceleration"] = self.servo.profile_acceleration()
        return cmd

    def goal_command(self, raw: int, q_goal: float, q_now: float, snap: Any, cmd: dict[str, Any],
                     time_based: bool) -> float:
        s, t = self.servo, self.servo.table
        clamped = self.clamp_goal(raw)
        if clamped != raw:
            s.set(Reg.GOAL_POSITION, clamped)
        q_applied = self.goal_to_q(clamped)
        if Reg.GOAL_TIME in t and s.get(Reg.GOAL_TIME) > 0 and s.get(Reg.GOAL_SPEED) == 0:
            dt = s.get(Reg.GOAL_TIME) * t.units.goal_time
            cmd["profile_velocity"] = max(abs(q_applied - q_now) / dt, 1e-6)
        return q_applied
