"""What differs between a Dynamixel and a Feetech servo, behind one small interface.

``VirtualServo`` (``sim.servos``) keeps the register memory, the position
mapping and the SI conversions both vendors share; a ``VendorRules`` object
(``sim.servo_dynamixel.DynamixelRules``, ``sim.servo_feetech.FeetechRules``)
answers where the firmwares part: how Present/Goal Position relate to the
encoder, which writes are refused and with what error, what a write does
beyond setting the World's command. The defaults here are "nothing vendor
specific"; each vendor overrides what its firmware does.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable
from typing import Any, Protocol

from armctl.sim.tables import ControlTable, Reg, RegisterSpec

TWO_PI = 2.0 * math.pi


class WriteResult(enum.Enum):
    """Outcome of a register write, mapped to an error byte by the protocol layer."""

    OK = "ok"
    ACCESS = "access"  # read-only, undefined address, or EEPROM with torque on
    DATA_RANGE = "data_range"  # value outside what the register accepts
    DATA_LIMIT = "data_limit"  # goal outside the position limits
    DATA_LENGTH = "data_length"


class WorldLike(Protocol):
    """The part of ``sim.world.World`` a servo uses."""

    def snapshot(self) -> Any: ...
    def command(self, i: int, **kwargs: Any) -> None: ...
    def reboot(self, i: int) -> None: ...
    def feed_watchdog(self, i: int) -> None: ...


class ServoState(Protocol):
    """The part of ``sim.servos.VirtualServo`` its vendor rules and present registers read and write."""

    table: ControlTable
    world: WorldLike
    joint: int
    mem: bytearray
    steps: int
    tpt: float
    scale: float
    mount_sign: int
    stall_torque: float
    stall_current: float
    booted_at: float  # host time [s] of the last boot (the servo's own clock)
    vendor: VendorRules
    on_goal: Callable[..., None] | None
    torque_limit_regs: frozenset[Reg]

    def get(self, reg: Reg) -> int: ...
    def set(self, reg: Reg, value: int) -> None: ...
    def mode(self) -> int: ...
    def velocity_sign(self) -> int: ...
    def encoder(self, q: float) -> float: ...
    def q_of_encoder(self, e: float) -> float: ...
    def present_ticks(self, q: float) -> int: ...
    def profile_velocity(self) -> float: ...
    def profile_acceleration(self) -> float: ...
    def put_present(self, entry: tuple[RegisterSpec, int, int], value: int) -> None: ...
    def refresh(self, snap: Any, address: int = 0, length: int | None = None) -> None: ...
    def write(self, address: int, data: bytes, snap: Any, *, via: str = "write") -> WriteResult: ...
    def store(self, address: int, data: bytes, snap: Any, via: str) -> None: ...
    def emit_goal(self, snap: Any, raw: int, q_applied: float | None, via: str, q: float | None = None) -> None: ...


def value_in(table: ControlTable, mem: bytearray, spec: RegisterSpec) -> int:
    """Decoded value of register ``spec`` in the memory image ``mem``."""
    return spec.from_raw(int.from_bytes(mem[spec.address : spec.end], table.endian))


class VendorRules:
    """Vendor-specific firmware behaviour of one servo (``servo``); the defaults do nothing special."""

    shutdown_reg: Reg  # the register whose bits name the errors that switch torque off
    profile_velocity_reg: Reg  # the register a velocity profile is set with
    profile_acceleration_reg: Reg

    def __init__(self, servo: ServoState) -> None:
        self.servo = servo

    # ---------------------------------------------------------------- position registers
    def present_ticks(self, q: float) -> int:
        """Present Position register value at joint angle ``q`` [rad]."""
        raise NotImplementedError

    def goal_to_q(self, goal: int) -> float:
        """Joint angle [rad] a Goal Position value drives to (no clamping)."""
        raise NotImplementedError

    def clamp_goal(self, raw: int) -> int:
        """Goal Position the firmware takes for a written ``raw`` (no clamp by default)."""
        return raw

    def reverse(self) -> bool:
        """Whether the position, velocity and load signs are mirrored (Dynamixel Drive Mode bit 0)."""
        return False

    def time_based(self) -> bool:
        """Whether the profile registers are times rather than velocities (Dynamixel Drive Mode bit 2)."""
        return False

    # ---------------------------------------------------------------- boot, instructions
    def boot(self, q: float) -> None:
        """Power-up or reboot at joint position ``q`` [rad]."""

    def boot_command(self) -> dict[str, Any]:
        """World command fields a boot sets beyond those both vendors have."""
        return {}

    def clear_multi_turn(self) -> bool:
        """CLEAR instruction; False where there is none or it is refused."""
        return False

    def heard(self) -> None:
        """An instruction packet reached the servo."""

    # ---------------------------------------------------------------- SI figures
    def protection(self) -> dict[str, Any]:
        """Protection fields beyond the shutdown bits and overload (temperature, voltage)."""
        return {}

    def cap_acceleration(self, a: int) -> int:
        """Profile acceleration register value after any cap the firmware applies."""
        return a

    def duty_limit(self) -> float:
        """Duty limit in [0, 1] of a model without a Torque Limit register."""
        return 1.0

    # ---------------------------------------------------------------- reads and writes
    def refresh(self, snap: Any, want: Callable[[Reg], Any]) -> None:
        """Present registers of the vendor's own beyond those ``VirtualServo.refresh`` fills."""

    def read(self, address: int, length: int, snap: Any) -> bytes | None:
        """The bytes of a read the vendor answers itself (indirect addressing), else None."""
        return None

    def check_write(self, address: int, data: bytes) -> WriteResult:
        """Whether a write would be taken (no side effects)."""
        return WriteResult.OK

    def before_write(self, address: int, data: bytes, snap: Any, via: str) -> WriteResult | None:
        """Outcome of a write the vendor settles before the bytes are stored, else None."""
        return None

    def after_store(self, touched: list[RegisterSpec], old: bytes) -> None:
        """The bytes are stored: undo what the firmware would not take."""

    def persists(self) -> bool:
        """Whether an EEPROM write survives a power cycle."""
        return False

    def torque_enable(self, value: int, q_now: float, snap: Any) -> bool:
        """A Torque Enable value with a meaning of its own; True if it was one (handled here)."""
        return False

    def on_write(self, regs: set[Reg], snap: Any, time_based: bool) -> dict[str, Any]:
        """World command fields the written registers set beyond those both vendors have."""
        return {}

    def goal_command(self, raw: int, q_goal: float, q_now: float, snap: Any, cmd: dict[str, Any],
                     time_based: bool) -> float:
        """Goal Position ``raw`` (decoded ``q_goal`` [rad]) was written: the goal [rad] applied; profile
        fields it sets go into ``cmd``."""
        raise NotImplementedError
