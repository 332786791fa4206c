"""Dynamixel (Protocol 2.0, X series) firmware behaviour of a virtual servo.

Position registers follow the ROBOTIS e-Manual: ``present = actual + Homing
Offset``; Drive Mode bit 0 (reverse) mirrors the actual position (``tpt -
encoder``) and the velocity/load signs; Min/Max Position Limit bound Goal
Position in position mode (3) only — a goal outside answers Data Limit Error
and is not taken; EEPROM is writable only with torque off (Access Error).
Indirect Address / Indirect Data, the Bus Watchdog and the time-based profile
(Drive Mode bit 2) live here too.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

from armctl.sim.servo_vendor import ServoState, VendorRules, WriteResult, value_in
from armctl.sim.tables import Access, Area, Reg, RegisterSpec

# Dynamixel goal registers: read-only (Data Range Error) while the Bus Watchdog error is set.
_DXL_GOAL_REGS = frozenset({Reg.GOAL_PWM, Reg.GOAL_CURRENT, Reg.GOAL_VELOCITY, Reg.GOAL_POSITION})
# Dynamixel goals bounded by a limit register: |goal| <= limit, else Data Limit Error (as Goal Position).
_DXL_GOAL_LIMITS = ((Reg.GOAL_PWM, Reg.PWM_LIMIT), (Reg.GOAL_CURRENT, Reg.CURRENT_LIMIT),
                    (Reg.GOAL_VELOCITY, Reg.VELOCITY_LIMIT))
DXL_TIME_PROFILE = 0x04  # Drive Mode bit 2: time-based profile (e-Manual "Drive Mode(10)")
DXL_TIME_PROFILE_MAX = 32_737  # [ms] largest Profile Velocity/Acceleration of a time-based profile
BUS_WATCHDOG_UNIT = 0.020  # [s] per Bus Watchdog(98) count
# After the status packet that answers a Reboot instruction (ROBOTIS e-Manual, Protocol 2.0, "Reboot
# (0x08)": the status comes first, then the device restarts) a Dynamixel answers nothing while it
# restarts: "about 0.4 seconds" on XC330 servos (ROBOTIS-GIT/emanual issue 1698, measured; ROBOTIS
# documents no figure). [s] of simulation time, the servo's own clock.
REBOOT_SILENCE_S = 0.4


class DynamixelRules(VendorRules):
    """Dynamixel behaviour of ``servo``: multi-turn base, indirection, watchdog, value checks."""

    shutdown_reg = Reg.SHUTDOWN
    profile_velocity_reg = Reg.PROFILE_VELOCITY
    profile_acceleration_reg = Reg.PROFILE_ACCELERATION

    def persists(self) -> bool:
        # ROBOTIS e-Manual, X-series Control Table ("EEPROM Area"; XL330-M288, XL430-W250): data in the
        # EEPROM area is kept once set, even when the power is turned off; the RAM area starts at its
        # initial values at every power-on. No flag decides it (unlike Feetech's Lock).
        return True

    def __init__(self, servo: ServoState) -> None:
        super().__init__(servo)
        self._specs = servo.table.registers
        self.turns = 0  # multi-turn base chosen at boot
        # Indirect Data byte -> address of its Indirect Address register; the Bus Watchdog byte.
        self._indirect: dict[int, int] = {}
        for reg, spec in self._specs.items():
            if reg.name.startswith("INDIRECT_DATA_"):
                self._indirect[spec.address] = self._specs[Reg["INDIRECT_ADDRESS_" + reg.name[14:]]].address
        self._indirect_span = (min(self._indirect), max(self._indirect) + 1) if self._indirect else (0, 0)
        wd = self._specs.get(Reg.BUS_WATCHDOG)
        self._watchdog_at = wd.address if wd is not None else -1
        self._watchdog_tripped = False

    # ------------------------------------------------------------------ indirection, watchdog
    def _touches_indirect(self, address: int, length: int) -> bool:
        lo, hi = self._indirect_span
        return address < hi and lo < address + length and any(a in self._indirect for a in range(address, address + length))

    def _redirect(self, a: int) -> int:
        """Where byte ``a`` really is: Indirect Data n stands for the byte Indirect Address n names.

        e-Manual "Indirect Address / Indirect Data": the indirect byte inherits
        the size, range and access of the register it points at ("allocating
        65 (LED) to Indirect Address 1, Indirect Data 1 performs exactly as
        LED"). A pointer at another indirect byte is taken as plain memory.
        """
        ptr = self._indirect.get(a)
        if ptr is None:
            return a
        s = self.servo
        target = int.from_bytes(s.mem[ptr : ptr + 2], s.table.endian)
        return a if target in self._indirect or not 0 <= target < s.table.size else target

    def heard(self) -> None:
        """An instruction packet reached this servo: the Bus Watchdog starts counting again.

        e-Manual "Bus Watchdog(98)": "the communication is defined as all the
        Instruction Packet in the DYNAMIXEL Protocol" -- any instruction on the
        bus, whichever id it names (the servo receives them all).
        """
        a = self._watchdog_at
        if a >= 0 and self.servo.mem[a]:
            self.servo.world.feed_watchdog(self.servo.joint)

    def time_based(self) -> bool:
        return bool(self.servo.get(Reg.DRIVE_MODE) & DXL_TIME_PROFILE)

    def _time_profile(self, distance: float) -> tuple[float, float]:
        """Time-based profile (Drive Mode bit 2) as a velocity [rad/s] and acceleration [rad/s²] for a move.

        e-Manual "Profile Velocity(112)": with a time-based profile Profile
        Velocity is the time span of the move t3 [ms] and Profile Acceleration
        the acceleration time t1 [ms], "Profile Acceleration(108) will not
        exceed 50% of Profile Velocity(112)"; 0 is an infinite velocity (a step).
        """
        t3 = self.servo.get(Reg.PROFILE_VELOCITY) * 1e-3
        t1 = min(self.servo.get(Reg.PROFILE_ACCELERATION) * 1e-3, 0.5 * t3)
        if t3 <= 0.0:
            return math.inf, math.inf
        d = max(abs(distance), 1e-9)
        if t1 <= 0.0:
            return d / t3, math.inf
        v = d / (t3 - t1)
        return v, v / t1

    # ------------------------------------------------------------------ position registers
    def reverse(self) -> bool:
        return bool(self.servo.get(Reg.DRIVE_MODE) & 1)

    def present_ticks(self, q: float) -> int:
        s = self.servo
        actual = s.encoder(q) - self.turns * s.steps
        if self.reverse():
            actual = s.steps - actual
        return int(round(actual + s.get(Reg.HOMING_OFFSET)))

    def goal_to_q(self, goal: int) -> float:
        s = self.servo
        actual = goal - s.get(Reg.HOMING_OFFSET)
        if self.reverse():
            actual = s.steps - actual
        return s.q_of_encoder(actual + self.turns * s.steps)

    # ------------------------------------------------------------------ boot, instructions
    def boot(self, q: float) -> None:
        # Dynamixel initialises its multi-turn count so that present lies in one turn at boot.
        self.turns = math.floor(self.servo.encoder(q) / self.servo.steps)

    def boot_command(self) -> dict[str, Any]:
        return {"current_limit": self.current_limit(), "watchdog": 0.0}

    def clear_multi_turn(self) -> bool:
        """Dynamixel CLEAR (multi-turn): present back within one turn; only while stopped with torque off."""
        s = self.servo
        if s.get(Reg.TORQUE_ENABLE):
            return False
        q = float(s.world.snapshot().q[s.joint])
        self.turns = math.floor(s.encoder(q) / s.steps)
        return True

    # ------------------------------------------------------------------ SI figures
    def protection(self) -> dict[str, Any]:
        # e-Manual "Temperature Limit(31)", "Min/Max Voltage Limit(32, 34)": outside them the Overheating /
        # Input Voltage bit of Hardware Error Status is set, and torque goes off if Shutdown(63) names it.
        s = self.servo
        v = s.table.units.voltage
        return {"temperature_limit": float(s.get(Reg.TEMPERATURE_LIMIT)),
                "voltage_limits": (s.get(Reg.MIN_VOLTAGE_LIMIT) * v, s.get(Reg.MAX_VOLTAGE_LIMIT) * v)}

    def duty_limit(self) -> float:
        s = self.servo
        pwm_limit = max(s.get(Reg.PWM_LIMIT), 1)
        frac = min(abs(s.get(Reg.GOAL_PWM)), pwm_limit) / 885.0
        if s.mode() == 0 and Reg.GOAL_CURRENT in s.table:
            amps = min(abs(s.get(Reg.GOAL_CURRENT)), s.get(Reg.CURRENT_LIMIT)) * s.table.units.current
            frac = min(frac, amps / s.stall_current)
        return frac

    def current_limit(self) -> float:
        """Output torque limit as a fraction of stall: Goal Current in current-based position mode (5).

        e-Manual "Operating Mode(11)": current-based position control "controls
        both position and current", Goal Current(102) bounding the current the
        position loop may ask for (LeRobot runs the Koch gripper so, to close on
        an object and hold it with a set force). The current loop bounds the
        torque, not the PWM duty: an unloaded joint still moves at full speed.
        """
        s = self.servo
        if not (s.mode() == 5 and Reg.GOAL_CURRENT in s.table and s.stall_current > 0):
            return 1.0
        amps = min(abs(s.get(Reg.GOAL_CURRENT)), s.get(Reg.CURRENT_LIMIT)) * s.table.units.current
        return min(max(amps / s.stall_current, 0.0), 1.0)

    # ------------------------------------------------------------------ reads
    def refresh(self, snap: Any, want: Callable[[Reg], Any]) -> None:
        """Bus Watchdog reads -1 once it has tripped (e-Manual "Bus Watchdog(98)") until 0 is written.

        The servo then stands where it stopped; the e-Manual does not say what
        Goal Position reads meanwhile: here it reads that held position (an
        assumption), so a host reading it back does not resume the old goal.
        """
        if self._watchdog_at < 0:
            return
        s = self.servo
        tripped = self._tripped(snap)
        self._watchdog_tripped = tripped
        if not tripped:
            return
        if e := want(Reg.BUS_WATCHDOG):
            s.put_present(e, -1)
        if (e := want(Reg.GOAL_POSITION)) and s.mode() in s.table.position_modes:
            s.put_present(e, s.present_ticks(float(snap.goal[s.joint])))

    def _tripped(self, snap: Any) -> bool:
        flags = getattr(snap, "watchdog_tripped", None)
        return flags is not None and bool(flags[self.servo.joint])

    def read(self, address: int, length: int, snap: Any) -> bytes | None:
        if not self._touches_indirect(address, length):
            return None
        s = self.servo
        out = bytearray(s.mem[address : address + length])
        for k in range(length):
            a = self._redirect(address + k)
            if a != address + k:
                s.refresh(snap, a, 1)
                out[k] = s.mem[a]
        return bytes(out)

    # ------------------------------------------------------------------ writes
    def check_write(self, address: int, data: bytes) -> WriteResult:
        s = self.servo
        if address < 0 or address + len(data) > s.table.size or not data:
            return WriteResult.ACCESS
        touched = s.table.overlapping(address, len(data))
        if any(spec.access is Access.R for spec in touched):
            return WriteResult.ACCESS
        if any(spec.area is Area.EEPROM for spec in touched) and s.get(Reg.TORQUE_ENABLE):
            return WriteResult.ACCESS
        trial = bytearray(s.mem)
        trial[address : address + len(data)] = data
        return self._check_values(trial, touched)

    def _check_values(self, mem: bytearray, touched: list[RegisterSpec]) -> WriteResult:
        t = self.servo.table
        limit_error = self._check_ranges(mem, touched)
        if limit_error is not WriteResult.OK:
            return limit_error
        for spec in touched:
            v = value_in(t, mem, spec)
            if spec.reg is Reg.ID and not 0 <= v <= 252:
                return WriteResult.DATA_RANGE
            if spec.reg is Reg.BAUD_RATE and t.baud_of(v) is None:
                return WriteResult.DATA_RANGE
            if spec.reg is Reg.OPERATING_MODE and v not in t.operating_modes:
                return WriteResult.DATA_RANGE
            if spec.reg is Reg.TORQUE_ENABLE and v not in (0, 1):
                return WriteResult.DATA_RANGE
            if spec.reg is Reg.STATUS_RETURN_LEVEL and v not in (0, 1, 2):
                return WriteResult.DATA_RANGE
            if spec.reg is Reg.GOAL_POSITION and value_in(t, mem, t.spec(Reg.OPERATING_MODE)) == 3:
                lo = value_in(t, mem, t.spec(Reg.MIN_POSITION_LIMIT))
                hi = value_in(t, mem, t.spec(Reg.MAX_POSITION_LIMIT))
                if not lo <= v <= hi:
                    return WriteResult.DATA_LIMIT
            if spec.reg is Reg.PROFILE_VELOCITY and not self._drive_bits(mem) & DXL_TIME_PROFILE \
                    and v > value_in(t, mem, t.spec(Reg.VELOCITY_LIMIT)) > 0:
                return WriteResult.DATA_LIMIT
        return WriteResult.OK

    def _drive_bits(self, mem: bytearray) -> int:
        spec = self._specs.get(Reg.DRIVE_MODE)
        return value_in(self.servo.table, mem, spec) if spec is not None else 0

    def _check_ranges(self, mem: bytearray, touched: list[RegisterSpec]) -> WriteResult:
        """Dynamixel value checks from the control table (e-Manual pages of each model, "Range" column).

        Outside a register's own range: Data Range Error (0x04), nothing
        written. A goal beyond the limit register that bounds it (|Goal PWM| >
        PWM Limit, |Goal Current| > Current Limit, |Goal Velocity| > Velocity
        Limit) answers Data Limit Error (0x06), as a Goal Position outside the
        position limits does: Protocol 2.0 defines 0x06 as "data to be written
        is out of the limit value", and DynamixelSDK issue 588 reports Goal
        Current above Current Limit refused with the SDK's message for 0x06
        ("exceeds the limit value"). While the Bus Watchdog error is set every
        goal register is read-only: Data Range Error (e-Manual "Bus Watchdog").
        """
        t = self.servo.table
        regs = {s.reg for s in touched}
        if self._watchdog_tripped and regs & _DXL_GOAL_REGS:
            return WriteResult.DATA_RANGE
        time_based = bool(self._drive_bits(mem) & DXL_TIME_PROFILE)
        for spec in touched:
            v = value_in(t, mem, spec)
            if spec.valid is not None and not spec.valid[0] <= v <= spec.valid[1]:
                return WriteResult.DATA_RANGE
            if time_based and spec.reg in (Reg.PROFILE_VELOCITY, Reg.PROFILE_ACCELERATION) and v > DXL_TIME_PROFILE_MAX:
                return WriteResult.DATA_RANGE
        for goal, limit in _DXL_GOAL_LIMITS:
            if goal in regs and limit in self._specs:
                if abs(value_in(t, mem, self._specs[goal])) > value_in(t, mem, self._specs[limit]):
                    return WriteResult.DATA_LIMIT
        return WriteResult.OK

    def before_write(self, address: int, data: bytes, snap: Any, via: str) -> WriteResult | None:
        self._watchdog_tripped = self._tripped(snap)
        if self._touches_indirect(address, len(data)):
            return self._write_indirect(address, data, snap, via)
        result = self.check_write(address, data)
        if result is WriteResult.OK:
            return None
        if result in (WriteResult.DATA_LIMIT, WriteResult.DATA_RANGE) and self.servo.on_goal is not None:
            self._log_refused_goal(address, data, snap, via)
        return result

    def _write_indirect(self, address: int, data: bytes, snap: Any, via: str) -> WriteResult:
        """A write that covers Indirect Data bytes: each goes where its Indirect Address points.

        The bytes are grouped into runs of consecutive real addresses; every run
        is checked before any is written (one status packet: all or nothing).
        """
        runs: list[tuple[int, bytearray]] = []
        for k, b in enumerate(data):
            a = self._redirect(address + k)
            if runs and runs[-1][0] + len(runs[-1][1]) == a:
                runs[-1][1].append(b)
            else:
                runs.append((a, bytearray([b])))
        for a, chunk in runs:
            result = self.check_write(a, bytes(chunk))
            if result is not WriteResult.OK:
                return result
        for a, chunk in runs:
            if self._touches_indirect(a, len(chunk)):
                self.servo.store(a, bytes(chunk), snap, via)  # plain indirect bytes (pointing at no register)
            else:
                self.servo.write(a, bytes(chunk), snap, via=via)
        return WriteResult.OK

    def _log_refused_goal(self, address: int, data: bytes, snap: Any, via: str) -> None:
        t = self.servo.table
        spec = t.spec(Reg.GOAL_POSITION)
        if address <= spec.address and spec.end <= address + len(data):
            raw = spec.from_raw(int.from_bytes(data[spec.address - address : spec.end - address], t.endian))
            self.servo.emit_goal(snap, raw, None, via)

    def on_write(self, regs: set[Reg], snap: Any, time_based: bool) -> dict[str, Any]:
        s = self.servo
        cmd: dict[str, Any] = {}
        if Reg.DRIVE_MODE in regs and not time_based:
            cmd["profile_velocity"] = s.profile_velocity()
            cmd["profile_acceleration"] = s.profile_acceleration()
        if regs & s.torque_limit_regs:
            cmd["current_limit"] = self.current_limit()
        if Reg.BUS_WATCHDOG in regs:
            # 0 switches the watchdog off and clears its error; 1..127 arm it [20 ms] (e-Manual "Bus Watchdog")
            cmd["watchdog"] = s.get(Reg.BUS_WATCHDOG) * BUS_WATCHDOG_UNIT
            if self._watchdog_tripped and s.mode() in s.table.position_modes:
                s.set(Reg.GOAL_POSITION, s.present_ticks(float(snap.goal[s.joint])))  # where it stopped
        return cmd

    def goal_command(self, raw: int, q_goal: float, q_now: float, snap: Any, cmd: dict[str, Any],
                     time_based: bool) -> float:
        s = self.servo
        q_applied = q_goal
        if time_based and s.mode() in s.table.position_modes:
            v, a = self._time_profile((q_applied - float(snap.trajectory_q[s.joint])) / s.scale)
            cmd["profile_velocity"] = v * s.scale
            cmd["profile_acceleration"] = a * s.scale
        return q_applied
