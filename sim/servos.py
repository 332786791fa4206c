"""VirtualServo: one servo's register memory on top of a World joint.

The servo holds a bytearray laid out like its model's control table
(``sim.tables``). Writes that matter to the motor (Torque Enable, Goal
Position, profile/speed/acceleration, torque limit, gains, operating mode)
are turned into SI commands on ``World.command``; the present registers
(position, velocity, load/current, voltage, temperature, moving, hardware
error) are filled from a ``World.snapshot()`` at read time, quantized to the
register's resolution (rounded, never truncated).

Raw encoder ticks are ``factory_zero + mount_sign * q * ticks_per_turn / 2π``
with ``q`` the physics joint angle [rad] (a slide joint: ``q / metres_per_turn
* ticks_per_turn``): the factory zero and the mount sign are properties of the
assembled arm that a user must calibrate away.

At power-on (and after a reboot) Goal Position holds the present position and
torque is off; enabling torque holds whatever Goal Position says (the drivers
write goal = present first).

Where the two vendors' firmwares part (position registers, refused writes,
what a write does besides), a ``VendorRules`` object answers
(``sim.servo_dynamixel``, ``sim.servo_feetech``; the interface in
``sim.servo_vendor``).

Velocity (Dynamixel 1), current (0) and PWM (16) modes go through the
World's position interface: a goal beyond the joint's range at the set
speed, or with the set torque as the limit (see ``_open_loop_goal``).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from armctl.sim import motors
from armctl.sim.servo_dynamixel import REBOOT_SILENCE_S, DynamixelRules
from armctl.sim.servo_feetech import FeetechRules
from armctl.sim.servo_present import PresentRegisters
from armctl.sim.servo_vendor import TWO_PI, VendorRules, WorldLike, WriteResult
from armctl.sim.tables import Access, Area, ControlTable, Encoding, Reg, RegisterSpec, Vendor

# Registers whose write changes a World command (sets built once: a set literal hashes every member per write).
_PROFILE_VELOCITY_REGS = frozenset({Reg.PROFILE_VELOCITY, Reg.GOAL_SPEED, Reg.GOAL_VELOCITY})
_PROFILE_ACCELERATION_REGS = frozenset({Reg.PROFILE_ACCELERATION, Reg.ACCELERATION})
_TORQUE_LIMIT_REGS = frozenset({Reg.TORQUE_LIMIT, Reg.GOAL_PWM, Reg.GOAL_CURRENT, Reg.PWM_LIMIT, Reg.CURRENT_LIMIT,
                                Reg.MAX_TORQUE_LIMIT, Reg.OPERATING_MODE})
_GAIN_REGS = frozenset({Reg.POSITION_P_GAIN, Reg.POSITION_I_GAIN, Reg.POSITION_D_GAIN})
_PROTECTION_REGS = frozenset({Reg.SHUTDOWN, Reg.UNLOADING_CONDITION, Reg.OVERLOAD_TORQUE, Reg.PROTECTION_TIME,
                              Reg.TEMPERATURE_LIMIT, Reg.MAX_VOLTAGE_LIMIT, Reg.MIN_VOLTAGE_LIMIT})


@dataclass(frozen=True)
class GoalEvent:
    """A goal position written on the wire: raw register value and what it means physically.

    t: simulation time [s]; wall: host time [s]; q: goal of the physics joint
    [rad] the raw value decodes to (before any clamping); q_applied: the
    goal commanded after clamping [rad] or None if refused.
    """

    t: float
    wall: float
    servo_id: int
    joint: int
    raw: int
    q: float
    q_applied: float | None
    via: str


class VirtualServo:
    """A servo on the virtual bus, bound to joint ``joint_index`` of ``world``.

    factory_zero: raw encoder ticks at q = 0; mount_sign: +1/-1, the sign of
    ticks per joint radian as assembled; servo_id / baud [bit/s]: the
    EEPROM's ID and baud rate at power-on (a brand-new servo would be id 1 at
    the model's default baud); travel_per_turn: joint motion per servo turn
    (2π [rad] for a hinge; the pinion's metres per turn [m] for a slide).
    """

    def __init__(
        self,
        table: ControlTable,
        world: WorldLike,
        joint_index: int,
        *,
        servo_id: int,
        baud: int,
        factory_zero: float,
        mount_sign: int = 1,
        travel_per_turn: float = 2.0 * math.pi,
        on_goal: Callable[[GoalEvent], None] | None = None,
    ) -> None:
        if mount_sign not in (1, -1):
            raise ValueError(f"mount_sign must be +1 or -1, got {mount_sign!r}")
        self.table = table
        self.world = world
        self.joint = joint_index
        self.factory_zero = float(factory_zero)
        self.mount_sign = mount_sign
        if not travel_per_turn > 0:
            raise ValueError(f"travel_per_turn must be > 0, got {travel_per_turn!r}")
        self.scale = travel_per_turn / TWO_PI  # joint units per servo-shaft radian
        motor = motors.motor_spec(table.model_key)
        self.stall_torque = float(motor.stall_torque)  # [N·m]
        self.stall_current = float(motor.stall_current)  # [A]
        self.on_goal = on_goal
        # looked up on every register access: the table's own dict, each register's range, the byte order
        self._specs = table.registers
        self._ranges = {reg: spec.value_range() for reg, spec in table.registers.items()}
        self._endian = table.endian
        self._id_at = self._byte_address(Reg.ID)
        self._baud_at = self._byte_address(Reg.BAUD_RATE)
        self._delay_at = self._byte_address(Reg.RETURN_DELAY_TIME)
        self._level_at = self._byte_address(Reg.STATUS_RETURN_LEVEL)
        self.torque_limit_regs = _TORQUE_LIMIT_REGS
        self.vendor: VendorRules = DynamixelRules(self) if table.vendor is Vendor.DYNAMIXEL else FeetechRules(self)
        self.tpt = table.ticks_per_turn  # [ticks/turn] for rad <-> ticks
        self.steps = table.position_max + 1  # one turn of register positions (wrap / mirror)
        self.present = PresentRegisters(self)
        # EEPROM as it would survive a power cycle (factory image with this servo's id and baud).
        mem = table.defaults()
        self._put(mem, Reg.ID, servo_id)
        self._put(mem, Reg.BAUD_RATE, table.baud_value(baud))
        self._eeprom_end = max(s.end for s in table.registers.values() if s.area is Area.EEPROM)
        self.persisted = bytes(mem[: self._eeprom_end])
        self.mem = mem
        self.pending: tuple[int, bytes] | None = None  # registered (REG WRITE) instruction
        self.booting_until = -math.inf  # simulation time [s] until which the servo restarts and hears nothing
        self._t0 = time.monotonic()
        self.power_on()

    # ------------------------------------------------------------------ memory helpers
    def _put(self, mem: bytearray, reg: Reg, value: int) -> None:
        spec = self.table.spec(reg)
        mem[spec.address : spec.end] = spec.to_raw(value).to_bytes(spec.size, self.table.endian)

    def set(self, reg: Reg, value: int) -> None:
        """Store a decoded value into the register memory (no side effects)."""
        spec = self._specs.get(reg)
        if spec is not None:
            lo, hi = self._ranges[reg]
            raw = spec.to_raw(min(max(int(value), lo), hi))
            self.mem[spec.address : spec.end] = raw.to_bytes(spec.size, self._endian)

    def get(self, reg: Reg) -> int:
        """Decoded value of a register in memory (0 if the model lacks it)."""
        spec = self._specs.get(reg)
        if spec is None:
            return 0
        return spec.from_raw(int.from_bytes(self.mem[spec.address : spec.end], self._endian))

    def _byte_address(self, reg: Reg) -> int:
        """Address of a one-byte unsigned register (its value is the byte itself), else -1."""
        spec = self._specs.get(reg)
        return spec.address if spec is not None and spec.size == 1 and spec.encoding is Encoding.UNSIGNED else -1

    def heard(self) -> None:
        """An instruction packet reached this servo (the Dynamixel Bus Watchdog starts counting again)."""
        self.vendor.heard()

    # Asked for every packet and every servo: read straight from the byte when the register is one.
    @property
    def id(self) -> int:
        a = self._id_at
        return self.mem[a] if a >= 0 else self.get(Reg.ID)

    @property
    def baud(self) -> int | None:
        """Bit rate [bit/s] the servo listens at, from its Baud Rate register."""
        a = self._baud_at
        return self.table.baud_of(self.mem[a] if a >= 0 else self.get(Reg.BAUD_RATE))

    @property
    def return_delay(self) -> float:
        """Return Delay Time [s] (register unit 2 µs)."""
        a = self._delay_at
        return 2e-6 * (self.mem[a] if a >= 0 else self.get(Reg.RETURN_DELAY_TIME))

    @property
    def status_return_level(self) -> int:
        a = self._level_at
        return self.mem[a] if a >= 0 else self.get(Reg.STATUS_RETURN_LEVEL)

    # ------------------------------------------------------------------ position mapping
    def encoder(self, q: float) -> float:
        """Raw single-turn encoder ticks (unwrapped, float) at joint position ``q`` [rad or m]."""
        return self.factory_zero + self.mount_sign * (q / self.scale) * self.tpt / TWO_PI

    def q_of_encoder(self, e: float) -> float:
        """Joint position [rad or m] at raw encoder ticks ``e``."""
        return self.mount_sign * (e - self.factory_zero) * TWO_PI / self.tpt * self.scale

    def mode(self) -> int:
        """Operating Mode register (0 where the model has none)."""
        return self.get(Reg.OPERATING_MODE) if Reg.OPERATING_MODE in self.table else 0

    def present_ticks(self, q: float) -> int:
        """Present Position register value at joint angle ``q`` [rad]."""
        return self.vendor.present_ticks(q)

    def goal_to_q(self, goal: int) -> float:
        """Joint angle [rad] a Goal Position register value drives to (no clamping)."""
        return self.vendor.goal_to_q(goal)

    def velocity_sign(self) -> int:
        return -self.mount_sign if self.vendor.reverse() else self.mount_sign

    # ------------------------------------------------------------------ power / reboot
    def power_on(self) -> None:
        """Power-up: EEPROM from what was persisted, RAM at defaults, goal = present, torque off."""
        mem = self.table.defaults()
        mem[: self._eeprom_end] = self.persisted
        self.mem = mem
        self.pending = None
        self.booting_until = -math.inf
        self._boot_from_snapshot()

    def reboot(self) -> None:
        """Reboot instruction: clears latched errors (World.reboot), RAM back to defaults (torque off,
        goal = present), then ``REBOOT_SILENCE_S`` of silence while the firmware restarts."""
        self.world.reboot(self.joint)
        self.booting_until = float(self.world.snapshot().t) + REBOOT_SILENCE_S
        eeprom = bytes(self.mem[: self._eeprom_end])
        mem = self.table.defaults()
        mem[: self._eeprom_end] = eeprom
        self.mem = mem
        self.pending = None
        self._boot_from_snapshot()

    def booting(self, t: float) -> bool:
        """True while the servo restarts after a Reboot instruction (it hears no packet); t: simulation time [s]."""
        return t < self.booting_until

    def factory_reset(self, keep_id: bool, keep_baud: bool) -> None:
        """Factory Reset: every register to its default (optionally keeping ID / baud)."""
        sid, baud = self.get(Reg.ID), self.get(Reg.BAUD_RATE)
        mem = self.table.defaults()
        self.mem = mem
        if keep_id:
            self._put(mem, Reg.ID, sid)
        if keep_baud:
            self._put(mem, Reg.BAUD_RATE, baud)
        self.persisted = bytes(mem[: self._eeprom_end])
        self.world.reboot(self.joint)
        self._boot_from_snapshot()

    def clear_multi_turn(self) -> bool:
        """CLEAR (Dynamixel multi-turn): present back within one turn; False where refused or absent."""
        return self.vendor.clear_multi_turn()

    def _boot_from_snapshot(self) -> None:
        snap = self.world.snapshot()
        # Realtime Tick counts the servo's own milliseconds from boot (e-Manual, XL330 "Realtime Tick(120)":
        # 0..32767, back to 0 after 32767): a clock of its own, in real time even when the physics lags.
        self.booted_at = time.monotonic() + max(0.0, self.booting_until - float(snap.t))
        q = float(snap.q[self.joint])
        self.vendor.boot(q)
        if Reg.MAX_TORQUE_LIMIT in self.table and Reg.TORQUE_LIMIT in self.table:
            self.set(Reg.TORQUE_LIMIT, self.get(Reg.MAX_TORQUE_LIMIT))
        present = self.present_ticks(q)
        self.set(Reg.GOAL_POSITION, present)
        self.world.command(
            self.joint,
            torque_enabled=False,
            goal=q,
            profile_velocity=self.profile_velocity(),
            profile_acceleration=self.profile_acceleration(),
            torque_limit=self._torque_limit(),
            gains=self._gains_si(),
            **self._protection(),
            **self.vendor.boot_command(),
        )

    def _protection(self) -> dict[str, Any]:
        """Overload threshold/time and the errors that switch torque off, from the registers.

        Dynamixel: Shutdown(63) bits. Feetech: Unloading Condition bits,
        Overload Torque [%] and Protection Time [10 ms].
        """
        t = self.table
        reg = self.vendor.shutdown_reg
        out: dict[str, Any] = {}
        if reg in t:
            bits = self.get(reg)
            out["shutdown"] = [w for w, b in t.error_bits.items() if bits & (1 << b)]
        out.update(self.vendor.protection())
        if Reg.OVERLOAD_TORQUE in t and Reg.PROTECTION_TIME in t:
            frac = self.get(Reg.OVERLOAD_TORQUE) / 100.0
            seconds = self.get(Reg.PROTECTION_TIME) * 0.01
            if 0.0 < frac <= 1.0:
                out["overload_torque"] = frac
            if seconds > 0.0:
                out["overload_time"] = seconds
        return out

    # ------------------------------------------------------------------ SI conversions
    def profile_velocity(self) -> float:
        """Profile velocity [rad/s]; register 0 means as fast as the motor goes (inf)."""
        reg = self.vendor.profile_velocity_reg
        if reg not in self.table or self.vendor.time_based():
            return math.inf  # time-based: worked out per move when a goal arrives
        v = abs(self.get(reg))
        return math.inf if v == 0 else v * self.table.units.velocity * self.scale

    def profile_acceleration(self) -> float:
        """Profile acceleration [rad/s²]; register 0 means unlimited (inf)."""
        reg = self.vendor.profile_acceleration_reg
        if reg not in self.table or self.vendor.time_based():
            return math.inf
        a = self.vendor.cap_acceleration(abs(self.get(reg)))
        if a == 0 or self.table.units.acceleration == 0:
            return math.inf
        return a * self.table.units.acceleration * self.scale

    def _torque_limit(self) -> float:
        """Duty (torque) limit in [0, 1] from the registers that bound the motor's effort."""
        frac = 1.0
        if Reg.TORQUE_LIMIT in self.table:
            frac = min(self.get(Reg.TORQUE_LIMIT), 1000) / 1000.0
        else:
            frac = self.vendor.duty_limit()
        return min(max(0.0, frac), 1.0)

    def _gains_si(self) -> tuple[float, float, float]:
        return motors.gains_from_registers(
            self.table.model_key,
            self.get(Reg.POSITION_P_GAIN),
            self.get(Reg.POSITION_I_GAIN),
            self.get(Reg.POSITION_D_GAIN),
        )

    # ------------------------------------------------------------------ reads
    def refresh(self, snap: Any, address: int = 0, length: int | None = None) -> None:
        """Fill the present registers from a World snapshot: every one, or those overlapping
        [address, address + length) (a read or write refreshes only what it touches)."""
        self.present.refresh(snap, address, length)

    def put_present(self, entry: tuple[RegisterSpec, int, int], value: int) -> None:
        spec, lo, hi = entry
        raw = spec.to_raw(min(max(int(value), lo), hi))
        self.mem[spec.address : spec.end] = raw.to_bytes(spec.size, self.table.endian)

    def hardware_error(self, snap: Any) -> int:
        """Hardware error bits (Dynamixel Hardware Error Status / Feetech status) from a snapshot."""
        return self.present.hardware_error(snap)

    def read(self, address: int, length: int, snap: Any) -> bytes | None:
        """Bytes [address, address+length) with present values from ``snap``; None if out of the table."""
        if address < 0 or length < 0 or address + length > self.table.size:
            return None
        self.refresh(snap, address, length)
        redirected = self.vendor.read(address, length, snap)
        if redirected is not None:
            return redirected
        return bytes(self.mem[address : address + length])

    # ------------------------------------------------------------------ writes
    def check_write(self, address: int, data: bytes) -> WriteResult:
        """Whether a write would be taken (no side effects)."""
        return self.vendor.check_write(address, data)

    def write(self, address: int, data: bytes, snap: Any, *, via: str = "write") -> WriteResult:
        """Write bytes as the firmware would; returns the outcome for the status packet."""
        te = self.table.spec(Reg.TORQUE_ENABLE)
        self.refresh(snap, te.address, te.size)  # Torque Enable may have dropped (shutdown) since the last read
        settled = self.vendor.before_write(address, data, snap, via)
        if settled is not None:
            return settled
        if address < 0 or address + len(data) > self.table.size or not data:
            return WriteResult.OK  # Feetech: outside the table, nothing happens
        touched = self.table.overlapping(address, len(data))
        old = bytes(self.mem)
        for a, b in zip(range(address, address + len(data)), data):
            spec = self.table.at(a)
            if spec is None or spec.access is Access.R:
                continue  # reserved or read-only bytes keep their value (Feetech ignores them)
            self.mem[a] = b
        self.vendor.after_store(touched, old)
        self._apply(touched, old, snap, via)
        return WriteResult.OK

    def store(self, address: int, data: bytes, snap: Any, via: str) -> None:
        """Store bytes as they are and apply what they change (no checks)."""
        touched = self.table.overlapping(address, len(data))
        old = bytes(self.mem)
        self.mem[address : address + len(data)] = data
        self._apply(touched, old, snap, via)

    def emit_goal(self, snap: Any, raw: int, q_applied: float | None, via: str, q: float | None = None) -> None:
        """Tell ``on_goal`` of a Goal Position written (``q_applied`` None: refused)."""
        if self.on_goal is None:
            return
        self.on_goal(
            GoalEvent(
                t=float(snap.t), wall=time.time(), servo_id=self.id, joint=self.joint,
                raw=int(raw), q=self.goal_to_q(raw) if q is None else q, q_applied=q_applied, via=via,
            )
        )

    def _apply(self, touched: list[RegisterSpec], old: bytes, snap: Any, via: str) -> None:
        regs = {s.reg for s in touched}
        t = self.table
        persist = any(s.area is Area.EEPROM for s in touched) and self.vendor.persists()
        cmd: dict[str, Any] = {}
        q_now = float(snap.q[self.joint])

        if Reg.TORQUE_ENABLE in regs:
            te = self.get(Reg.TORQUE_ENABLE)
            if self.vendor.torque_enable(te, q_now, snap):  # Feetech 128: the present position as the middle
                persist = self.vendor.persists()
            else:
                cmd["torque_enabled"] = bool(te)
                if te:
                    # Torque on holds the Goal Position register (the drivers set it to present first).
                    cmd["goal"] = self._goal_q_from_register(q_now)
        time_based = self.vendor.time_based()
        if regs & _PROFILE_VELOCITY_REGS and not time_based:
            cmd["profile_velocity"] = self.profile_velocity()
        if regs & _PROFILE_ACCELERATION_REGS and not time_based:
            cmd["profile_acceleration"] = self.profile_acceleration()
        if regs & _TORQUE_LIMIT_REGS:
            if Reg.MAX_TORQUE_LIMIT in regs and Reg.TORQUE_LIMIT in t:
                self.set(Reg.TORQUE_LIMIT, self.get(Reg.MAX_TORQUE_LIMIT))
            cmd["torque_limit"] = self._torque_limit()
        if regs & _GAIN_REGS:
            cmd["gains"] = self._gains_si()
        if regs & _PROTECTION_REGS:
            cmd.update(self._protection())
        cmd.update(self.vendor.on_write(regs, snap, time_based))
        if Reg.GOAL_POSITION in regs:
            raw = self.get(Reg.GOAL_POSITION)
            q_goal = self.goal_to_q(raw)
            q_applied = self.vendor.goal_command(raw, q_goal, q_now, snap, cmd, time_based)
            if self.mode() in t.position_modes:
                cmd["goal"] = q_applied
            self.emit_goal(snap, raw, q_applied, via, q_goal)
        if Reg.GOAL_VELOCITY in regs or (Reg.GOAL_CURRENT in regs and self.mode() == 0) or \
                (Reg.GOAL_PWM in regs and self.mode() == 16):
            cmd.update(self._open_loop_goal(q_now))
        if cmd:
            self.world.command(self.joint, **cmd)
        if persist:
            self.persisted = bytes(self.mem[: self._eeprom_end])

    def _goal_q_from_register(self, q_now: float) -> float:
        if self.mode() not in self.table.position_modes:
            return q_now
        raw = self.get(Reg.GOAL_POSITION)
        return self.goal_to_q(self.vendor.clamp_goal(raw))

    def _open_loop_goal(self, q_now: float) -> dict[str, Any]:
        """Velocity / current / PWM modes through the position interface.

        The World only takes position goals; a servo turning at a set speed
        (or pushing with a set torque) is a goal far ahead at that profile
        velocity (or torque limit); the joint's range stops it, as it would
        stop a wheel-mode servo on a real arm.
        """
        mode = self.mode()
        far = 2.0 * TWO_PI * self.scale  # two servo turns: beyond any joint's range
        if mode == 1:
            v = self.get(Reg.GOAL_VELOCITY)
            if v == 0:
                return {"goal": q_now}
            return {"goal": q_now + math.copysign(far, v * self.velocity_sign()),
                    "profile_velocity": abs(v) * self.table.units.velocity * self.scale}
        if mode in (0, 16):
            reg = Reg.GOAL_CURRENT if mode == 0 else Reg.GOAL_PWM
            v = self.get(reg)
            if v == 0:
                return {"goal": q_now, "torque_limit": 0.0}
            return {"goal": q_now + math.copysign(far, v * self.velocity_sign()), "torque_limit": self._torque_limit()}
        return {}

    # ------------------------------------------------------------------ registered instruction
    def reg_write(self, address: int, data: bytes) -> WriteResult:
        """REG WRITE: check now, apply on ACTION."""
        result = self.check_write(address, data)
        if result is WriteResult.OK:
            self.pending = (address, bytes(data))
            self.set(Reg.REGISTERED_INSTRUCTION, 1)
        return result

    def action(self, snap: Any) -> bool:
        """ACTION: apply the registered write; False if there was none."""
        if self.pending is None:
            return False
        address, data = self.pending
        self.pending = None
        self.set(Reg.REGISTERED_INSTRUCTION, 0)
        self.write(address, data, snap, via="action")
        return True
