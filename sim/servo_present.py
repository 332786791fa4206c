"""The present registers of a virtual servo, filled from a World snapshot when read.

Present position, velocity, load/current, PWM, voltage, temperature, moving
and hardware error come from the physics at read time, quantized to the
register's resolution (rounded, never truncated); a read refreshes only the
registers it touches.
"""

from __future__ import annotations

import time
from typing import Any

from armctl.sim.servo_vendor import ServoState
from armctl.sim.tables import Reg, RegisterSpec

# Registers filled from the physics when read (the rest of the memory is what was written or the defaults).
PRESENT_REGS = (
    Reg.TORQUE_ENABLE, Reg.PRESENT_POSITION, Reg.PRESENT_VELOCITY, Reg.PRESENT_LOAD, Reg.PRESENT_CURRENT,
    Reg.PRESENT_PWM, Reg.PRESENT_INPUT_VOLTAGE, Reg.PRESENT_TEMPERATURE, Reg.MOVING, Reg.MOVING_STATUS,
    Reg.HARDWARE_ERROR_STATUS, Reg.REALTIME_TICK, Reg.POSITION_TRAJECTORY, Reg.VELOCITY_TRAJECTORY,
    Reg.BUS_WATCHDOG, Reg.GOAL_POSITION,  # Dynamixel: only while the Bus Watchdog has tripped (see refresh)
)


class PresentRegisters:
    """Fills ``servo``'s present registers from World snapshots (the windows read are cached)."""

    def __init__(self, servo: ServoState) -> None:
        self.servo = servo
        self._windows: dict[tuple[int, int], dict[Reg, tuple[RegisterSpec, int, int]]] = {}

    def refresh(self, snap: Any, address: int = 0, length: int | None = None) -> None:
        """Fill the present registers from a World snapshot: every one, or those overlapping
        [address, address + length) (a read or write refreshes only what it touches)."""
        s = self.servo
        want = self._present_window(address, s.table.size if length is None else address + length).get
        i, t, put = s.joint, s.table, s.put_present
        sign = s.velocity_sign()
        if e := want(Reg.TORQUE_ENABLE):
            put(e, 1 if bool(snap.torque_enabled[i]) else 0)
        if e := want(Reg.PRESENT_POSITION):
            put(e, s.present_ticks(float(snap.q[i])))
        if e := want(Reg.PRESENT_VELOCITY):
            put(e, round(sign * float(snap.qd[i]) / s.scale / t.units.velocity))
        if e := want(Reg.PRESENT_LOAD):
            # effort is in joint units (N·m, or N on a slide): the shaft torque is effort * scale
            frac = float(snap.effort[i]) * s.scale / s.stall_torque if s.stall_torque > 0 else 0.0
            put(e, round(sign * max(-1.0, min(1.0, frac)) * 1000))
        if t.units.current > 0 and (e := want(Reg.PRESENT_CURRENT)):
            put(e, round(sign * float(snap.current[i]) / t.units.current))
        if e := want(Reg.PRESENT_PWM):
            put(e, round(sign * max(-1.0, min(1.0, float(snap.duty[i]))) * 885))
        if e := want(Reg.PRESENT_INPUT_VOLTAGE):
            put(e, round(float(snap.voltage[i]) / t.units.voltage))
        if e := want(Reg.PRESENT_TEMPERATURE):
            put(e, round(float(snap.temperature[i])))
        moving = bool(snap.moving[i])
        if e := want(Reg.MOVING):
            put(e, 1 if moving else 0)
        if e := want(Reg.MOVING_STATUS):
            put(e, (0 if moving else 1) | (2 if moving else 0))
        if e := want(Reg.HARDWARE_ERROR_STATUS):
            put(e, self.hardware_error(snap))
        if e := want(Reg.REALTIME_TICK):
            put(e, int((time.monotonic() - s.booted_at) * 1000) % 32768)
        if e := want(Reg.POSITION_TRAJECTORY):
            put(e, s.present_ticks(float(snap.trajectory_q[i])))
        if e := want(Reg.VELOCITY_TRAJECTORY):
            put(e, round(sign * float(snap.trajectory_qd[i]) / s.scale / t.units.velocity))
        s.vendor.refresh(snap, want)

    def _present_window(self, lo: int, hi: int) -> dict[Reg, tuple[RegisterSpec, int, int]]:
        """Present registers of this model overlapping bytes [lo, hi): reg -> (spec, min, max), cached."""
        window = self._windows.get((lo, hi))
        if window is None:
            window = {}
            table = self.servo.table
            for reg in PRESENT_REGS:
                if reg in table:
                    spec = table.spec(reg)
                    if spec.address < hi and lo < spec.end:
                        window[reg] = (spec, *spec.value_range())
            if len(self._windows) < 256:  # the windows clients read are few; never grow without bound
                self._windows[(lo, hi)] = window
        return window

    def hardware_error(self, snap: Any) -> int:
        """Hardware error bits (Dynamixel Hardware Error Status / Feetech status) from a snapshot."""
        bits = 0
        for word in snap.errors[self.servo.joint]:
            bit = self.servo.table.error_bits.get(word)
            if bit is not None:
                bits |= 1 << bit
        return bits
