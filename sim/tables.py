"""Control tables of real servo models, as data.

Each table lists, per register: address, size [bytes], memory area (EEPROM
or RAM), access (read-only or read-write), factory default and encoding.
Figures come from the vendors' tables: the ROBOTIS e-Manual for the X series
(XL330-M288, XL330-M077, XL430-W250, XM430-W350; Protocol 2.0, little-endian) and
Feetech's memory tables for the STS series (STS3215, STS3250; little-endian)
and the SCS series (SCS0009; big-endian, 1024 steps over 300°, no homing offset).

This is a copy on purpose. The drivers hold their own table of the same
servos (``drivers/tables.py``, the one the controller uses); the simulation
keeps these tables apart, written from the manuals on their own, as the
independent oracle the drivers are tested against: a fact both shared could
be wrong in both and no bus test would see it. tests/test_servo_facts.py
checks both copies against figures typed from the vendors' manuals (model
numbers, resolution, span, register addresses).

Registers are named by the ``Reg`` enum, never by free strings. Where two
vendors have the same idea under different names the enum uses one name and
the docstring of the member says what the vendor calls it (Feetech's "Min
Angle Limit" is ``Reg.MIN_POSITION_LIMIT``, its "Status" byte is
``Reg.HARDWARE_ERROR_STATUS``). Where the semantics differ the names differ
(Dynamixel ``PROFILE_VELOCITY`` vs Feetech ``GOAL_SPEED``).

Encodings:
- ``UNSIGNED``: plain unsigned integer.
- ``TWOS_COMPLEMENT``: signed, two's complement over the register's size.
- ``SIGN_MAGNITUDE``: Feetech's signed format, magnitude in the bits below
  ``sign_bit`` and the sign in ``sign_bit`` (bit 15 for positions and speeds,
  bit 11 for the homing offset, bit 10 for the load); −100 at bit 11 is 0x0864.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, Literal

Endian = Literal["little", "big"]


class Vendor(enum.Enum):
    DYNAMIXEL = "dynamixel"
    FEETECH = "feetech"


class Area(enum.Enum):
    EEPROM = "eeprom"  # persistent settings; Dynamixel: writable only with torque off
    RAM = "ram"  # volatile; goals, gains, present values


class Access(enum.Enum):
    R = "r"
    RW = "rw"


class Encoding(enum.Enum):
    UNSIGNED = "unsigned"
    TWOS_COMPLEMENT = "twos_complement"
    SIGN_MAGNITUDE = "sign_magnitude"


class Reg(enum.Enum):
    """Register names shared by all tables (a table holds the subset its model has)."""

    __hash__ = object.__hash__  # members are singletons: hashed by identity, not by Enum's hash(name) in Python

    MODEL_NUMBER = "model_number"
    MODEL_INFORMATION = "model_information"
    FIRMWARE_VERSION = "firmware_version"  # Dynamixel
    FIRMWARE_MAJOR = "firmware_major"  # Feetech
    FIRMWARE_MINOR = "firmware_minor"  # Feetech
    ID = "id"
    BAUD_RATE = "baud_rate"
    RETURN_DELAY_TIME = "return_delay_time"  # [2 µs]
    STATUS_RETURN_LEVEL = "status_return_level"  # Dynamixel 0/1/2; Feetech "Response Status Level" 0/1
    DRIVE_MODE = "drive_mode"
    OPERATING_MODE = "operating_mode"
    SECONDARY_ID = "secondary_id"
    PROTOCOL_TYPE = "protocol_type"
    HOMING_OFFSET = "homing_offset"  # Feetech "Position Correction"
    MOVING_THRESHOLD = "moving_threshold"
    TEMPERATURE_LIMIT = "temperature_limit"  # [°C]
    MAX_VOLTAGE_LIMIT = "max_voltage_limit"  # [0.1 V]
    MIN_VOLTAGE_LIMIT = "min_voltage_limit"  # [0.1 V]
    PWM_LIMIT = "pwm_limit"
    CURRENT_LIMIT = "current_limit"
    VELOCITY_LIMIT = "velocity_limit"
    MAX_POSITION_LIMIT = "max_position_limit"  # Feetech "Max Angle Limit"
    MIN_POSITION_LIMIT = "min_position_limit"  # Feetech "Min Angle Limit"
    STARTUP_CONFIGURATION = "startup_configuration"
    SHUTDOWN = "shutdown"
    MAX_TORQUE_LIMIT = "max_torque_limit"  # Feetech EEPROM [0.1 %]
    PHASE = "phase"
    UNLOADING_CONDITION = "unloading_condition"
    LED_ALARM_CONDITION = "led_alarm_condition"
    MINIMUM_STARTUP_FORCE = "minimum_startup_force"
    CW_DEAD_ZONE = "cw_dead_zone"
    CCW_DEAD_ZONE = "ccw_dead_zone"
    PROTECTION_CURRENT = "protection_current"
    ANGULAR_RESOLUTION = "angular_resolution"
    PROTECTIVE_TORQUE = "protective_torque"
    PROTECTION_TIME = "protection_time"
    OVERLOAD_TORQUE = "overload_torque"
    OVER_CURRENT_PROTECTION_TIME = "over_current_protection_time"
    TORQUE_ENABLE = "torque_enable"
    LED = "led"
    REGISTERED_INSTRUCTION = "registered_instruction"
    HARDWARE_ERROR_STATUS = "hardware_error_status"  # Feetech "Status" (address 65)
    VELOCITY_I_GAIN = "velocity_i_gain"
    VELOCITY_P_GAIN = "velocity_p_gain"
    POSITION_D_GAIN = "position_d_gain"  # Feetech "D Coefficient"
    POSITION_I_GAIN = "position_i_gain"  # Feetech "I Coefficient"
    POSITION_P_GAIN = "position_p_gain"  # Feetech "P Coefficient"
    FEEDFORWARD_2ND_GAIN = "feedforward_2nd_gain"
    FEEDFORWARD_1ST_GAIN = "feedforward_1st_gain"
    BUS_WATCHDOG = "bus_watchdog"
    GOAL_PWM = "goal_pwm"
    GOAL_CURRENT = "goal_current"
    GOAL_VELOCITY = "goal_velocity"  # Dynamixel velocity mode
    PROFILE_ACCELERATION = "profile_acceleration"  # Dynamixel [214.577 rev/min²]
    PROFILE_VELOCITY = "profile_velocity"  # Dynamixel [0.229 rev/min]
    ACCELERATION = "acceleration"  # Feetech [100 step/s²]
    GOAL_POSITION = "goal_position"
    GOAL_TIME = "goal_time"  # Feetech [ms]
    GOAL_SPEED = "goal_speed"  # Feetech [step/s]
    TORQUE_LIMIT = "torque_limit"  # Feetech RAM [0.1 %]
    LOCK = "lock"  # Feetech EEPROM lock flag
    REALTIME_TICK = "realtime_tick"
    MOVING = "moving"
    MOVING_STATUS = "moving_status"
    PRESENT_PWM = "present_pwm"
    PRESENT_LOAD = "present_load"  # [0.1 %] of maximum torque
    PRESENT_CURRENT = "present_current"
    PRESENT_VELOCITY = "present_velocity"  # Feetech "Present Speed"
    PRESENT_POSITION = "present_position"
    VELOCITY_TRAJECTORY = "velocity_trajectory"
    POSITION_TRAJECTORY = "position_trajectory"
    PRESENT_INPUT_VOLTAGE = "present_input_voltage"  # [0.1 V]
    PRESENT_TEMPERATURE = "present_temperature"  # [°C]
    BACKUP_READY = "backup_ready"
    MAXIMUM_ACCELERATION = "maximum_acceleration"
    PWM_SLOPE = "pwm_slope"  # Dynamixel XL330 [1.977 mV/ms]
    # Dynamixel Indirect Address n / Indirect Data n (n = 1..56; a model has 20 or 56 of each)
    vars().update({f"INDIRECT_ADDRESS_{n}": f"indirect_address_{n}" for n in range(1, 57)})
    vars().update({f"INDIRECT_DATA_{n}": f"indirect_data_{n}" for n in range(1, 57)})


U, S2C, SM = Encoding.UNSIGNED, Encoding.TWOS_COMPLEMENT, Encoding.SIGN_MAGNITUDE
EE, RAM = Area.EEPROM, Area.RAM
R, RW = Access.R, Access.RW


@dataclass(frozen=True)
class RegisterSpec:
    """One register: address [byte], size [bytes], area, access, factory default, encoding."""

    reg: Reg
    address: int
    size: int
    area: Area
    access: Access
    default: int = 0
    encoding: Encoding = Encoding.UNSIGNED
    sign_bit: int | None = None  # only for SIGN_MAGNITUDE
    valid: tuple[int, int] | None = None  # documented range of a write (decoded); None: what the encoding holds

    def __post_init__(self) -> None:
        if self.size not in (1, 2, 4):
            raise ValueError(f"{self.reg.name}: size must be 1, 2 or 4 bytes, got {self.size}")
        if (self.encoding is Encoding.SIGN_MAGNITUDE) != (self.sign_bit is not None):
            raise ValueError(f"{self.reg.name}: sign_bit is required exactly for sign-magnitude registers")
        if self.sign_bit is not None and not 0 < self.sign_bit < 8 * self.size:
            raise ValueError(f"{self.reg.name}: sign bit {self.sign_bit} outside a {self.size}-byte register")
        if self.valid is not None:
            lo, hi = self.valid
            if not (self.value_range()[0] <= lo <= hi <= self.value_range()[1]):
                raise ValueError(f"{self.reg.name}: valid range {self.valid} does not fit the register")

    @property
    def end(self) -> int:
        """First address after this register."""
        return self.address + self.size

    @property
    def writable(self) -> bool:
        return self.access is Access.RW

    def value_range(self) -> tuple[int, int]:
        """Smallest and largest value this register can hold (decoded)."""
        bits = 8 * self.size
        if self.encoding is Encoding.UNSIGNED:
            return 0, (1 << bits) - 1
        if self.encoding is Encoding.TWOS_COMPLEMENT:
            return -(1 << (bits - 1)), (1 << (bits - 1)) - 1
        assert self.sign_bit is not None
        mag = (1 << self.sign_bit) - 1
        return -mag, mag

    def to_raw(self, value: int) -> int:
        """Signed value -> unsigned register word; raises ``ValueError`` if it does not fit."""
        return encode_value(int(value), self.size, self.encoding, self.sign_bit)

    def from_raw(self, raw: int) -> int:
        """Unsigned register word -> signed value."""
        return decode_value(int(raw), self.size, self.encoding, self.sign_bit)


def encode_value(value: int, size: int, encoding: Encoding, sign_bit: int | None = None) -> int:
    """Encode a signed integer into an unsigned register word of ``size`` bytes."""
    bits = 8 * size
    if encoding is Encoding.UNSIGNED:
        if not 0 <= value < (1 << bits):
            raise ValueError(f"{value} does not fit an unsigned {size}-byte register")
        return value
    if encoding is Encoding.TWOS_COMPLEMENT:
        if not -(1 << (bits - 1)) <= value < (1 << (bits - 1)):
            raise ValueError(f"{value} does not fit a signed {size}-byte register")
        return value & ((1 << bits) - 1)
    if sign_bit is None:
        raise ValueError("sign-magnitude needs a sign bit")
    mag = abs(value)
    if mag >= (1 << sign_bit):
        raise ValueError(f"|{value}| does not fit below sign bit {sign_bit}")
    return mag | ((1 << sign_bit) if value < 0 else 0)


def decode_value(raw: int, size: int, encoding: Encoding, sign_bit: int | None = None) -> int:
    """Decode an unsigned register word of ``size`` bytes into a signed integer.

    Sign-magnitude ignores the bits above the sign bit, as the servo firmware does.
    """
    bits = 8 * size
    raw &= (1 << bits) - 1
    if encoding is Encoding.UNSIGNED:
        return raw
    if encoding is Encoding.TWOS_COMPLEMENT:
        return raw - (1 << bits) if raw & (1 << (bits - 1)) else raw
    if sign_bit is None:
        raise ValueError("sign-magnitude needs a sign bit")
    mag = raw & ((1 << sign_bit) - 1)
    return -mag if raw & (1 << sign_bit) else mag


# Hardware error words (sim.firmware's lower-case names) -> bit in the error byte / register.
DXL_ERROR_BITS: Mapping[str, int] = MappingProxyType(
    {"input_voltage": 0, "overheating": 2, "encoder": 3, "electrical_shock": 4, "overload": 5}
)
# Feetech status bits, as scservo_sdk names them: VOLTAGE 1, ANGLE 2, OVERHEAT 4, OVERELE 8, OVERLOAD 32.
FEETECH_ERROR_BITS: Mapping[str, int] = MappingProxyType(
    {"input_voltage": 0, "encoder": 1, "overheating": 2, "electrical_shock": 3, "overload": 5}
)

# Baud Rate register value -> bit rate [bit/s].
DXL_X_BAUD_RATES: Mapping[int, int] = MappingProxyType(
    {0: 9_600, 1: 57_600, 2: 115_200, 3: 1_000_000, 4: 2_000_000, 5: 3_000_000, 6: 4_000_000, 7: 4_500_000}
)
# Feetech's own SMS/STS/SCS headers: 5 is 76800 (not 57600 as some third-party tables say).
FEETECH_BAUD_RATES: Mapping[int, int] = MappingProxyType(
    {0: 1_000_000, 1: 500_000, 2: 250_000, 3: 128_000, 4: 115_200, 5: 76_800, 6: 57_600, 7: 38_400}
)

RPM = 2.0 * math.pi / 60.0  # rad/s per rev/min


@dataclass(frozen=True)
class Units:
    """SI value of one LSB of the unit-bearing registers of a model.

    velocity [rad/s]; acceleration [rad/s²]; current [A] (0 if the model
    reports load instead); load: fraction of maximum torque; voltage [V].
    """

    velocity: float
    acceleration: float
    current: float = 0.0
    load: float = 0.001
    voltage: float = 0.1
    goal_time: float = 0.001  # Feetech Goal Time [s]


@dataclass(frozen=True)
class ControlTable:
    """Control table of one servo model.

    ``size`` [bytes] is the memory the servo answers reads from (unnamed
    addresses read 0). ``ticks_per_turn`` is the position resolution
    [ticks/turn] (fractional for a potentiometer servo whose 1024 steps span
    300°); ``position_max`` the largest single-turn position [ticks];
    ``wraps``: a magnetic encoder that reads one full turn and wraps at
    ``position_max + 1`` (False: a potentiometer that stops at its ends);
    ``position_modes`` are the Operating Mode values that run the position loop.
    """

    model_key: str
    model_number: int
    vendor: Vendor
    endian: Endian
    size: int
    registers: Mapping[Reg, RegisterSpec]
    ticks_per_turn: float
    position_max: int
    wraps: bool
    units: Units
    baud_rates: Mapping[int, int]
    error_bits: Mapping[str, int]
    operating_modes: frozenset[int]
    position_modes: frozenset[int]
    default_firmware: int = 0
    _by_address: Mapping[int, RegisterSpec] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        by_addr: dict[int, RegisterSpec] = {}
        for spec in self.registers.values():
            if spec.end > self.size:
                raise ValueError(f"{self.model_key}: {spec.reg.name} ends at {spec.end} > table size {self.size}")
            for a in range(spec.address, spec.end):
                if a in by_addr:
                    raise ValueError(f"{self.model_key}: {spec.reg.name} overlaps {by_addr[a].reg.name} at {a}")
                by_addr[a] = spec
        object.__setattr__(self, "_by_address", MappingProxyType(by_addr))

    def __contains__(self, reg: object) -> bool:
        return reg in self.registers

    def spec(self, reg: Reg) -> RegisterSpec:
        """The register's spec; ``KeyError`` naming the model if it has no such register."""
        try:
            return self.registers[reg]
        except KeyError:
            raise KeyError(f"{self.model_key} has no register {reg.name}") from None

    def at(self, address: int) -> RegisterSpec | None:
        """The register that covers ``address``, or None for a reserved byte."""
        return self._by_address.get(address)

    def overlapping(self, address: int, length: int) -> list[RegisterSpec]:
        """Registers touched by the byte range [address, address + length), in address order."""
        seen: dict[Reg, RegisterSpec] = {}
        for a in range(address, address + length):
            spec = self._by_address.get(a)
            if spec is not None:
                seen.setdefault(spec.reg, spec)
        return sorted(seen.values(), key=lambda s: s.address)

    def pack(self, reg: Reg, value: int) -> bytes:
        """Signed value -> register bytes in this model's byte order."""
        spec = self.spec(reg)
        return spec.to_raw(value).to_bytes(spec.size, self.endian)

    def unpack(self, reg: Reg, data: bytes) -> int:
        """Register bytes in this model's byte order -> signed value."""
        spec = self.spec(reg)
        return spec.from_raw(int.from_bytes(data[: spec.size], self.endian))

    def defaults(self) -> bytearray:
        """Factory memory image: every register at its default, reserved bytes 0."""
        mem = bytearray(self.size)
        for spec in self.registers.values():
            mem[spec.address : spec.end] = spec.to_raw(spec.default).to_bytes(spec.size, self.endian)
        return mem

    @property
    def default_baud(self) -> int:
        """Bit rate [bit/s] the model ships at (factory Baud Rate)."""
        return self.baud_rates[self.spec(Reg.BAUD_RATE).default]

    def baud_of(self, value: int) -> int | None:
        """Bit rate [bit/s] of a Baud Rate register value, or None if invalid."""
        return self.baud_rates.get(value)

    def baud_value(self, baud: int) -> int:
        """Baud Rate register value for a bit rate; ``ValueError`` listing the valid ones."""
        for value, rate in self.baud_rates.items():
            if rate == baud:
                return value
        raise ValueError(f"{self.model_key} cannot run at {baud} bit/s; valid: {sorted(self.baud_rates.values())}")


def _table(specs: Iterable[RegisterSpec]) -> Mapping[Reg, RegisterSpec]:
    out: dict[Reg, RegisterSpec] = {}
    for s in specs:
        if s.reg in out:
            raise ValueError(f"duplicate register {s.reg.name}")
        out[s.reg] = s
    return MappingProxyType(out)


def _x_series(
    *,
    model_number: int,
    firmware: int,
    max_voltage: int,
    min_voltage: int,
    voltage_range: tuple[int, int],
    temperature_limit: int,
    velocity_limit: int,
    velocity_limit_max: int,
    pid: tuple[int, int, int],
    velocity_pi: tuple[int, int],
    current_limit: int | None,
    shutdown: int,
    baud_max: int,
    drive_mode_max: int,
    protocol_range: tuple[int, int],
    pwm_slope: int | None,
    indirect: int,
) -> list[RegisterSpec]:
    """Registers common to the X series (e-Manual, Protocol 2.0 control table).

    ``valid`` ranges are the "Range" column of the model's e-Manual page
    (emanual.robotis.com/docs/en/dxl/x/xl330-m288/, .../xl430-w250/,
    .../xm430-w350/); a write outside answers Data Range Error (Protocol 2.0
    status packet, error 0x04) and changes nothing. Ranges bounded by another
    register (Goal PWM by PWM Limit, Goal Position by the position limits...)
    are checked by the servo (sim.servos). ``indirect``: how many Indirect
    Address / Indirect Data pairs the model has (20 on the XL330, 56 on the
    XL430/XM430, whose 29..56 sit at 578..661).
    """
    p, i, d = pid
    vp, vi = velocity_pi
    gain = (0, 16_383)
    regs = [
        # EEPROM
        RegisterSpec(Reg.MODEL_NUMBER, 0, 2, EE, R, model_number),
        RegisterSpec(Reg.MODEL_INFORMATION, 2, 4, EE, R, 0),
        RegisterSpec(Reg.FIRMWARE_VERSION, 6, 1, EE, R, firmware),
        RegisterSpec(Reg.ID, 7, 1, EE, RW, 1, valid=(0, 252)),
        RegisterSpec(Reg.BAUD_RATE, 8, 1, EE, RW, 1, valid=(0, baud_max)),  # 57600: X servos ship at 57600
        RegisterSpec(Reg.RETURN_DELAY_TIME, 9, 1, EE, RW, 250, valid=(0, 254)),  # 500 µs
        RegisterSpec(Reg.DRIVE_MODE, 10, 1, EE, RW, 0, valid=(0, drive_mode_max)),
        RegisterSpec(Reg.OPERATING_MODE, 11, 1, EE, RW, 3, valid=(0, 16)),
        RegisterSpec(Reg.SECONDARY_ID, 12, 1, EE, RW, 255),  # 0..252 an id; 253..255 switch it off
        RegisterSpec(Reg.PROTOCOL_TYPE, 13, 1, EE, RW, 2, valid=protocol_range),
        RegisterSpec(Reg.HOMING_OFFSET, 20, 4, EE, RW, 0, S2C, valid=(-1_044_479, 1_044_479)),
        RegisterSpec(Reg.MOVING_THRESHOLD, 24, 4, EE, RW, 10, valid=(0, 1023)),
        RegisterSpec(Reg.TEMPERATURE_LIMIT, 31, 1, EE, RW, temperature_limit, valid=(0, 100)),
        RegisterSpec(Reg.MAX_VOLTAGE_LIMIT, 32, 2, EE, RW, max_voltage, valid=voltage_range),
        RegisterSpec(Reg.MIN_VOLTAGE_LIMIT, 34, 2, EE, RW, min_voltage, valid=voltage_range),
        RegisterSpec(Reg.PWM_LIMIT, 36, 2, EE, RW, 885, valid=(0, 885)),
        RegisterSpec(Reg.VELOCITY_LIMIT, 44, 4, EE, RW, velocity_limit, valid=(0, velocity_limit_max)),
        RegisterSpec(Reg.MAX_POSITION_LIMIT, 48, 4, EE, RW, 4095, valid=(0, 4095)),
        RegisterSpec(Reg.MIN_POSITION_LIMIT, 52, 4, EE, RW, 0, valid=(0, 4095)),
        RegisterSpec(Reg.STARTUP_CONFIGURATION, 60, 1, EE, RW, 0, valid=(0, 3)),
        # Shutdown bits: 0x20 overload | 0x10 electrical shock | 0x04 overheating (| 0x01 input voltage on the XL330)
        RegisterSpec(Reg.SHUTDOWN, 63, 1, EE, RW, shutdown),
        # RAM
        RegisterSpec(Reg.TORQUE_ENABLE, 64, 1, RAM, RW, 0, valid=(0, 1)),
        RegisterSpec(Reg.LED, 65, 1, RAM, RW, 0, valid=(0, 1)),
        RegisterSpec(Reg.STATUS_RETURN_LEVEL, 68, 1, RAM, RW, 2, valid=(0, 2)),
        RegisterSpec(Reg.REGISTERED_INSTRUCTION, 69, 1, RAM, R, 0),
        RegisterSpec(Reg.HARDWARE_ERROR_STATUS, 70, 1, RAM, R, 0),
        RegisterSpec(Reg.VELOCITY_I_GAIN, 76, 2, RAM, RW, vi, valid=gain),
        RegisterSpec(Reg.VELOCITY_P_GAIN, 78, 2, RAM, RW, vp, valid=gain),
        RegisterSpec(Reg.POSITION_D_GAIN, 80, 2, RAM, RW, d, valid=gain),
        RegisterSpec(Reg.POSITION_I_GAIN, 82, 2, RAM, RW, i, valid=gain),
        RegisterSpec(Reg.POSITION_P_GAIN, 84, 2, RAM, RW, p, valid=gain),
        RegisterSpec(Reg.FEEDFORWARD_2ND_GAIN, 88, 2, RAM, RW, 0, valid=gain),
        RegisterSpec(Reg.FEEDFORWARD_1ST_GAIN, 90, 2, RAM, RW, 0, valid=gain),
        # Bus Watchdog [20 ms]: 0 off (and clears its error), 1..127 on; the servo sets -1 when it trips
        # (e-Manual "Bus Watchdog(98)"), so the register is signed and -1 cannot be written.
        RegisterSpec(Reg.BUS_WATCHDOG, 98, 1, RAM, RW, 0, S2C, valid=(0, 127)),
        RegisterSpec(Reg.GOAL_PWM, 100, 2, RAM, RW, 885, S2C),
        RegisterSpec(Reg.GOAL_VELOCITY, 104, 4, RAM, RW, 0, S2C),
        # 0..32767 with a velocity-based profile, 0..32737 [ms] with a time-based one (checked by the servo)
        RegisterSpec(Reg.PROFILE_ACCELERATION, 108, 4, RAM, RW, 0, valid=(0, 32_767)),
        RegisterSpec(Reg.PROFILE_VELOCITY, 112, 4, RAM, RW, 0, valid=(0, 32_767)),
        # Min..Max Position Limit in position mode (Data Limit Error), ±1,048,575 (256 turns) otherwise
        RegisterSpec(Reg.GOAL_POSITION, 116, 4, RAM, RW, 0, S2C, valid=(-1_048_575, 1_048_575)),
        RegisterSpec(Reg.REALTIME_TICK, 120, 2, RAM, R, 0),
        RegisterSpec(Reg.MOVING, 122, 1, RAM, R, 0),
        RegisterSpec(Reg.MOVING_STATUS, 123, 1, RAM, R, 0),
        RegisterSpec(Reg.PRESENT_PWM, 124, 2, RAM, R, 0, S2C),
        RegisterSpec(Reg.PRESENT_CURRENT if current_limit is not None else Reg.PRESENT_LOAD, 126, 2, RAM, R, 0, S2C),
        RegisterSpec(Reg.PRESENT_VELOCITY, 128, 4, RAM, R, 0, S2C),
        RegisterSpec(Reg.PRESENT_POSITION, 132, 4, RAM, R, 0, S2C),
        RegisterSpec(Reg.VELOCITY_TRAJECTORY, 136, 4, RAM, R, 0, S2C),
        RegisterSpec(Reg.POSITION_TRAJECTORY, 140, 4, RAM, R, 0, S2C),
        RegisterSpec(Reg.PRESENT_INPUT_VOLTAGE, 144, 2, RAM, R, 0),
        RegisterSpec(Reg.PRESENT_TEMPERATURE, 146, 1, RAM, R, 0),
        RegisterSpec(Reg.BACKUP_READY, 147, 1, RAM, R, 0),
    ]
    if current_limit is not None:
        regs += [
            RegisterSpec(Reg.CURRENT_LIMIT, 38, 2, EE, RW, current_limit, valid=(0, current_limit)),
            RegisterSpec(Reg.GOAL_CURRENT, 102, 2, RAM, RW, current_limit, S2C),
        ]
    if pwm_slope is not None:
        regs.append(RegisterSpec(Reg.PWM_SLOPE, 62, 1, EE, RW, pwm_slope, valid=(1, 255)))
    regs += _indirect(indirect)
    return regs


def _indirect(count: int) -> list[RegisterSpec]:
    """Indirect Address n (2 bytes, RW) and Indirect Data n (1 byte, RW), n = 1..count.

    e-Manual (XL330-M288 / XL430-W250 control tables, "Indirect Address"):
    Indirect Address 1 sits at 168 and each one defaults to the address of its
    own Indirect Data; data follow the addresses (208.. on the XL330 with 20
    pairs, 224.. on the XL430/XM430, whose pairs 29..56 sit at 578../634..).
    The address range is RAM: 64 up to the last Indirect Data.
    """
    blocks = [(1, min(count, 28), 168)] + ([(29, count, 578)] if count > 28 else [])
    last_data = 0
    layout = []
    for first, last, at in blocks:
        data_at = at + 2 * (last - first + 1)
        for k in range(last - first + 1):
            layout.append((first + k, at + 2 * k, data_at + k))
            last_data = max(last_data, data_at + k)
    out = []
    for n, addr, data in layout:
        out.append(RegisterSpec(Reg[f"INDIRECT_ADDRESS_{n}"], addr, 2, RAM, RW, data, valid=(64, last_data)))
        out.append(RegisterSpec(Reg[f"INDIRECT_DATA_{n}"], data, 1, RAM, RW, 0))
    return out


def _feetech(
    *,
    model_number: int,
    big_endian: bool,
    max_position: int,
    max_voltage: int,
    min_voltage: int,
    pid: tuple[int, int, int],
    has_offset: bool,
) -> list[RegisterSpec]:
    """Registers of the Feetech STS/SMS (little-endian) and SCS (big-endian) memory tables."""
    p, i, d = pid
    regs = [
        # EEPROM
        RegisterSpec(Reg.FIRMWARE_MAJOR, 0, 1, EE, R, 3),
        RegisterSpec(Reg.FIRMWARE_MINOR, 1, 1, EE, R, 10),
        RegisterSpec(Reg.MODEL_NUMBER, 3, 2, EE, R, model_number),
        RegisterSpec(Reg.ID, 5, 1, EE, RW, 1),
        RegisterSpec(Reg.BAUD_RATE, 6, 1, EE, RW, 0),  # 1 Mbit/s
        RegisterSpec(Reg.RETURN_DELAY_TIME, 7, 1, EE, RW, 0),
        RegisterSpec(Reg.STATUS_RETURN_LEVEL, 8, 1, EE, RW, 1),  # 1: answer every instruction
        RegisterSpec(Reg.MIN_POSITION_LIMIT, 9, 2, EE, RW, 0),
        RegisterSpec(Reg.MAX_POSITION_LIMIT, 11, 2, EE, RW, max_position),
        RegisterSpec(Reg.TEMPERATURE_LIMIT, 13, 1, EE, RW, 70),
        RegisterSpec(Reg.MAX_VOLTAGE_LIMIT, 14, 1, EE, RW, max_voltage),
        RegisterSpec(Reg.MIN_VOLTAGE_LIMIT, 15, 1, EE, RW, min_voltage),
        RegisterSpec(Reg.MAX_TORQUE_LIMIT, 16, 2, EE, RW, 1000),
        RegisterSpec(Reg.PHASE, 18, 1, EE, RW, 12),
        RegisterSpec(Reg.UNLOADING_CONDITION, 19, 1, EE, RW, 44),
        RegisterSpec(Reg.LED_ALARM_CONDITION, 20, 1, EE, RW, 47),
        RegisterSpec(Reg.POSITION_P_GAIN, 21, 1, EE, RW, p),
        RegisterSpec(Reg.POSITION_D_GAIN, 22, 1, EE, RW, d),
        RegisterSpec(Reg.POSITION_I_GAIN, 23, 1, EE, RW, i),
        RegisterSpec(Reg.MINIMUM_STARTUP_FORCE, 24, 2, EE, RW, 16),
        RegisterSpec(Reg.CW_DEAD_ZONE, 26, 1, EE, RW, 1),
        RegisterSpec(Reg.CCW_DEAD_ZONE, 27, 1, EE, RW, 1),
        # RAM
        RegisterSpec(Reg.TORQUE_ENABLE, 40, 1, RAM, RW, 0),
        RegisterSpec(Reg.GOAL_POSITION, 42, 2, RAM, RW, 0, SM, 15),
        RegisterSpec(Reg.GOAL_TIME, 44, 2, RAM, RW, 0),
        RegisterSpec(Reg.GOAL_SPEED, 46, 2, RAM, RW, 0, SM, 15),
        RegisterSpec(Reg.PRESENT_POSITION, 56, 2, RAM, R, 0, SM, 15),
        RegisterSpec(Reg.PRESENT_VELOCITY, 58, 2, RAM, R, 0, SM, 15),
        RegisterSpec(Reg.PRESENT_LOAD, 60, 2, RAM, R, 0, SM, 10),
        RegisterSpec(Reg.PRESENT_INPUT_VOLTAGE, 62, 1, RAM, R, 0),
        RegisterSpec(Reg.PRESENT_TEMPERATURE, 63, 1, RAM, R, 0),
        RegisterSpec(Reg.REGISTERED_INSTRUCTION, 64, 1, RAM, R, 0),
        RegisterSpec(Reg.HARDWARE_ERROR_STATUS, 65, 1, RAM, R, 0),
        RegisterSpec(Reg.MOVING, 66, 1, RAM, R, 0),
        RegisterSpec(Reg.PRESENT_CURRENT, 69, 2, RAM, R, 0, SM, 15),
    ]
    if big_endian:
        # SCS: Lock sits at 48 in place of the STS Torque Limit; no acceleration register.
        regs += [
            RegisterSpec(Reg.LOCK, 48, 1, RAM, RW, 0),
            RegisterSpec(Reg.PROTECTIVE_TORQUE, 37, 1, EE, RW, 20),
            RegisterSpec(Reg.PROTECTION_TIME, 38, 1, EE, RW, 200),
            RegisterSpec(Reg.OVERLOAD_TORQUE, 39, 1, EE, RW, 80),
        ]
    else:
        regs += [
            RegisterSpec(Reg.PROTECTION_CURRENT, 28, 2, EE, RW, 500),
            RegisterSpec(Reg.ANGULAR_RESOLUTION, 30, 1, EE, RW, 1),
            RegisterSpec(Reg.OPERATING_MODE, 33, 1, EE, RW, 0),
            RegisterSpec(Reg.PROTECTIVE_TORQUE, 34, 1, EE, RW, 20),
            RegisterSpec(Reg.PROTECTION_TIME, 35, 1, EE, RW, 200),
            RegisterSpec(Reg.OVERLOAD_TORQUE, 36, 1, EE, RW, 80),
            RegisterSpec(Reg.VELOCITY_P_GAIN, 37, 1, EE, RW, 10),
            RegisterSpec(Reg.OVER_CURRENT_PROTECTION_TIME, 38, 1, EE, RW, 200),
            RegisterSpec(Reg.VELOCITY_I_GAIN, 39, 1, EE, RW, 200),
            RegisterSpec(Reg.ACCELERATION, 41, 1, RAM, RW, 0),
            RegisterSpec(Reg.TORQUE_LIMIT, 48, 2, RAM, RW, 1000),
            RegisterSpec(Reg.LOCK, 55, 1, RAM, RW, 0),
            RegisterSpec(Reg.MAXIMUM_ACCELERATION, 85, 1, RAM, RW, 0),
        ]
    if has_offset:
        regs.append(RegisterSpec(Reg.HOMING_OFFSET, 31, 2, EE, RW, 0, SM, 11))
    return regs


_DXL_UNITS = dict(velocity=0.229 * RPM, acceleration=214.577 * 2.0 * math.pi / 3600.0)
_DXL_POSITION_MODES = frozenset({3, 4, 5})
# What differs between the XL330 and the X430 pages beyond the figures (e-Manual control tables):
# Shutdown default 53 (input voltage too) vs 52, Baud Rate 0..6 vs 0..7, Drive Mode 0..5 vs 0..13,
# Protocol Type 2..22 vs 1..2, PWM Slope (62) on the XL330 only, 20 vs 56 indirect pairs (table end 227 vs 661).
_XL330 = dict(shutdown=53, baud_max=6, drive_mode_max=5, protocol_range=(2, 22), pwm_slope=140, indirect=20, size=228)
_X430 = dict(shutdown=52, baud_max=7, drive_mode_max=13, protocol_range=(1, 2), pwm_slope=None, indirect=56, size=662)
# The XL330-M288 and -M077 pages differ only in model number and Velocity Limit.
_XL330_FIGURES = dict(max_voltage=70, min_voltage=35, voltage_range=(31, 70), temperature_limit=70,
                      velocity_limit_max=2047, pid=(400, 0, 0), velocity_pi=(180, 1600), current_limit=1750)


def _dxl_x(key: str, model_number: int, series: dict[str, Any], *, current: float,
           operating_modes: frozenset[int] = frozenset({0, 1, 3, 4, 5, 16}),
           position_modes: frozenset[int] = _DXL_POSITION_MODES, **figures: Any) -> ControlTable:
    """An X-series servo (Protocol 2.0, little-endian, 4096 steps/turn, firmware 46): they differ in
    model number, the series (``_XL330`` or ``_X430``: table size and what else the pages share), the
    Present Current unit [A] (0: none), the operating modes and the figures of the model's page."""
    return ControlTable(
        model_key=key,
        model_number=model_number,
        vendor=Vendor.DYNAMIXEL,
        endian="little",
        size=series["size"],
        registers=_table(
            _x_series(model_number=model_number, firmware=46, **figures,
                      **{k: v for k, v in series.items() if k != "size"})
        ),
        ticks_per_turn=4096,
        position_max=4095,
        wraps=True,
        units=Units(**_DXL_UNITS, current=current),
        baud_rates=DXL_X_BAUD_RATES,
        error_bits=DXL_ERROR_BITS,
        operating_modes=operating_modes,
        position_modes=position_modes,
        default_firmware=46,
    )


def _sts(key: str, model_number: int, *, max_voltage: int) -> ControlTable:
    """An STS-series servo (little-endian, 4096 steps/turn, homing offset): they differ in model
    number and the Max Input Voltage default [0.1 V]."""
    return ControlTable(
        model_key=key,
        model_number=model_number,
        vendor=Vendor.FEETECH,
        endian="little",
        size=87,
        registers=_table(
            _feetech(model_number=model_number, big_endian=False, max_position=4095, max_voltage=max_voltage,
                     min_voltage=40, pid=(32, 0, 32), has_offset=True)
        ),
        ticks_per_turn=4096,
        position_max=4095,
        wraps=True,
        units=Units(velocity=2.0 * math.pi / 4096, acceleration=100 * 2.0 * math.pi / 4096, current=0.0065),
        baud_rates=FEETECH_BAUD_RATES,
        error_bits=FEETECH_ERROR_BITS,
        operating_modes=frozenset({0, 1, 2, 3}),
        position_modes=frozenset({0, 3}),
    )


def _scs(key: str, model_number: int) -> ControlTable:
    """An SCS-series servo (big-endian, 1024 steps over 300 deg, no homing offset, no sync read)."""
    return ControlTable(
        model_key=key,
        model_number=model_number,
        vendor=Vendor.FEETECH,
        endian="big",
        size=71,
        registers=_table(
            _feetech(model_number=model_number, big_endian=True, max_position=1023, max_voltage=90, min_voltage=40,
                     pid=(15, 0, 0), has_offset=False)
        ),
        ticks_per_turn=1024 * 360.0 / 300.0,  # 1024 steps over 300°
        position_max=1023,
        wraps=False,
        units=Units(velocity=2.0 * math.pi / (1024 * 360.0 / 300.0), acceleration=0.0, current=0.0065),
        baud_rates=FEETECH_BAUD_RATES,
        error_bits=FEETECH_ERROR_BITS,
        operating_modes=frozenset({0}),
        position_modes=frozenset({0}),
    )


TABLES: Mapping[str, ControlTable] = MappingProxyType(
    {
        "xl330-m288": _dxl_x("xl330-m288", 1200, _XL330, current=0.001, velocity_limit=445, **_XL330_FIGURES),
        "xl330-m077": _dxl_x("xl330-m077", 1190, _XL330, current=0.001, velocity_limit=1023, **_XL330_FIGURES),
        "xl430-w250": _dxl_x("xl430-w250", 1060, _X430, current=0.0, operating_modes=frozenset({1, 3, 4, 16}),
                             position_modes=frozenset({3, 4}), max_voltage=140, min_voltage=60,
                             voltage_range=(60, 140), temperature_limit=72, velocity_limit=265,
                             velocity_limit_max=1023, pid=(640, 0, 4000), velocity_pi=(100, 1000), current_limit=None),
        "xm430-w350": _dxl_x("xm430-w350", 1020, _X430, current=0.00269, max_voltage=160, min_voltage=95,
                             voltage_range=(95, 160), temperature_limit=80, velocity_limit=200,
                             velocity_limit_max=1023, pid=(800, 0, 0), velocity_pi=(100, 1920), current_limit=1193),
        # The SO-101 runs the 12 V STS3215 (C018): operating range 4-14 V (datasheet; measured on a
        # bench, TheRobotStudio/SO-ARM100 issue 134), so Max Input Voltage 14.0 V, as on the 12 V
        # STS3250; the 7.4 V part (C001) ships with 8.0 V (Feetech STS memory table default 80).
        "sts3215": _sts("sts3215", 777, max_voltage=140),
        "sts3250": _sts("sts3250", 2825, max_voltage=140),
        "scs0009": _scs("scs0009", 1284),
    }
)

MODEL_KEYS: tuple[str, ...] = tuple(TABLES)


def table(model_key: str) -> ControlTable:
    """The control table of a servo model key (lower case, e.g. ``"sts3215"``)."""
    try:
        return TABLES[model_key.lower()]
    except KeyError:
        raise KeyError(f"unknown servo model {model_key!r}; known: {', '.join(MODEL_KEYS)}") from None
