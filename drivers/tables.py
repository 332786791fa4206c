"""The servo models armctl knows: one table of their facts, for the drivers and the controller.

Data beside the vendor modules, written from the vendors' manuals (ROBOTIS
e-Manual X-series control table; Feetech STS/SMS and SCS memory tables) and
datasheets: model number, resolution and angle span, register map, raw units,
speed and torque figures and position stiffness. This is the one place above
the simulation that holds them: the controller asks :func:`servo_model`.
(``sim/tables.py`` and ``sim/firmware.py`` keep their own copy on purpose, as
the independent oracle the drivers are tested against; tests/test_servo_facts.py
checks both against the manuals.)

Registers are named by the :class:`Reg` enum, never by free strings. Each
servo model carries its encodings (two's complement on Dynamixel,
sign-magnitude with a per-register sign bit on Feetech), its byte order and
the raw units of the registers the drivers convert to SI.

Nothing here does I/O; :func:`encode` / :func:`decode` are pure functions with
range checks, used instead of the SDKs' byte helpers (the Feetech ones depend
on a module-global byte order that the last ``PacketHandler`` created sets).
"""

from __future__ import annotations

import enum
import math
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Literal

from armctl.models.errors import ConfigError

RPM = 2.0 * math.pi / 60.0  # [rad/s] per rev/min


class Reg(enum.Enum):
    """Registers the drivers use (the same name on every brand)."""

    MODEL_NUMBER = "model number"
    FIRMWARE = "firmware version"
    ID = "id"
    BAUD_RATE = "baud rate"
    RETURN_DELAY = "return delay time"
    STATUS_RETURN_LEVEL = "status return level"
    DRIVE_MODE = "drive mode"
    OPERATING_MODE = "operating mode"
    HOMING_OFFSET = "homing offset"
    MIN_POSITION_LIMIT = "min position limit"
    MAX_POSITION_LIMIT = "max position limit"
    TORQUE_ENABLE = "torque enable"
    HARDWARE_ERROR = "hardware error status"
    ACCELERATION = "acceleration"  # Feetech goal acceleration
    PROFILE_ACCELERATION = "profile acceleration"  # Dynamixel
    PROFILE_VELOCITY = "profile velocity"  # Dynamixel
    GOAL_POSITION = "goal position"
    GOAL_SPEED = "goal speed"  # Feetech
    TORQUE_LIMIT = "torque limit"
    LOCK = "lock"
    MOVING = "moving"
    REALTIME_TICK = "realtime tick"  # Dynamixel [ms], modulo 32768
    BUS_WATCHDOG = "bus watchdog"  # Dynamixel [20 ms]: 0 off, 1..127 armed, -1 tripped
    PRESENT_LOAD = "present load"  # signed fraction of max torque (XL430, Feetech)
    PRESENT_CURRENT = "present current"  # XL330, XM430
    GOAL_CURRENT = "goal current"  # Dynamixel with a current sensor (XL330, XM430); raw unit = the load unit
    PRESENT_VELOCITY = "present velocity"
    PRESENT_POSITION = "present position"
    PRESENT_VOLTAGE = "present input voltage"
    PRESENT_TEMPERATURE = "present temperature"


class Encoding(enum.Enum):
    UNSIGNED = "unsigned"
    TWOS_COMPLEMENT = "two's complement"
    SIGN_MAGNITUDE = "sign-magnitude"


@dataclass(frozen=True)
class Register:
    """One control-table entry: address, size [bytes], encoding (sign bit for sign-magnitude)."""

    address: int
    size: int
    encoding: Encoding = Encoding.UNSIGNED
    sign_bit: int | None = None
    eeprom: bool = False

    def __post_init__(self) -> None:
        if self.size not in (1, 2, 4):
            raise ValueError(f"register size must be 1, 2 or 4 bytes, got {self.size}")
        if (self.encoding is Encoding.SIGN_MAGNITUDE) != (self.sign_bit is not None):
            raise ValueError("sign_bit is given exactly for sign-magnitude registers")


@dataclass(frozen=True)
class ServoModel:
    """A servo model's facts: control table, raw units, datasheet figures.

    positions: raw positions the encoder reports (4096; 1024 on the SCS
    potentiometer) over span_deg [deg] (a whole turn; 300 on the SCS);
    protocol: the wire protocol it speaks ("2.0", "sts", "scs");
    stall_torque [N·m] and no_load_speed [rad/s] at the nominal voltage;
    stiffness: position stiffness at the factory PID gains [N·m/rad].
    velocity_unit: [rad/s] per raw Present Velocity unit; load_unit: fraction of
    the maximum torque per raw unit of ``load_reg``; voltage_unit: [V] per raw;
    profile_velocity_unit [rad/s] and profile_acceleration_unit [rad/s^2] per raw
    (Dynamixel Profile Velocity/Acceleration; Feetech Goal Speed/Acceleration).
    error_bits: bit -> error word of the hardware error register / status byte.
    """

    key: str
    vendor: Literal["dynamixel", "feetech"]
    model_number: int
    protocol: str
    positions: int
    span_deg: float
    stall_torque: float
    no_load_speed: float
    stiffness: float
    registers: Mapping[Reg, Register]
    big_endian: bool
    velocity_unit: float
    load_reg: Reg | None
    load_unit: float
    voltage_unit: float
    profile_velocity_unit: float
    profile_acceleration_unit: float
    error_bits: Mapping[int, str]
    position_mode: int  # value of Operating Mode for (single-turn) position control

    @property
    def ticks_per_turn(self) -> float:
        """Encoder resolution [ticks/turn]: 4096, or 1228.8 for 1024 steps over 300 deg."""
        tpt = self.positions * 360.0 / self.span_deg
        return int(tpt) if float(tpt).is_integer() else tpt

    def reg(self, name: Reg) -> Register:
        try:
            return self.registers[name]
        except KeyError:
            raise ConfigError(f"servo model {self.key!r} has no register {name.value!r}") from None

    def has(self, name: Reg) -> bool:
        return name in self.registers

    def decode_errors(self, bits: int) -> tuple[str, ...]:
        """Error register / status byte -> error words, in bit order; unknown bits as 'bit N'."""
        words = []
        for b in range(8):
            if bits & (1 << b):
                words.append(self.error_bits.get(b, f"error bit {b}"))
        return tuple(words)


# ------------------------------------------------------------------ encodings
def to_raw(reg: Register, value: int) -> int:
    """Signed value -> unsigned register content (range-checked)."""
    value = int(value)
    bits = 8 * reg.size
    if reg.encoding is Encoding.UNSIGNED:
        if not 0 <= value < (1 << bits):
            raise ValueError(f"value {value} does not fit an unsigned {reg.size}-byte register")
        return value
    if reg.encoding is Encoding.TWOS_COMPLEMENT:
        lo, hi = -(1 << (bits - 1)), (1 << (bits - 1)) - 1
        if not lo <= value <= hi:
            raise ValueError(f"value {value} does not fit a signed {reg.size}-byte register [{lo}, {hi}]")
        return value & ((1 << bits) - 1)
    assert reg.sign_bit is not None
    limit = (1 << reg.sign_bit) - 1
    if abs(value) > limit:
        raise ValueError(f"value {value} does not fit a sign-magnitude register (bit {reg.sign_bit}: ±{limit})")
    return (-value | (1 << reg.sign_bit)) if value < 0 else value


def from_raw(reg: Register, raw: int) -> int:
    """Unsigned register content -> signed value."""
    bits = 8 * reg.size
    raw = int(raw) & ((1 << bits) - 1)
    if reg.encoding is Encoding.UNSIGNED:
        return raw
    if reg.encoding is Encoding.TWOS_COMPLEMENT:
        return raw - (1 << bits) if raw & (1 << (bits - 1)) else raw
    assert reg.sign_bit is not None
    magnitude = raw & ((1 << reg.sign_bit) - 1)
    return -magnitude if raw & (1 << reg.sign_bit) else magnitude


def encode(model: ServoModel, reg: Register, value: int) -> bytes:
    """Signed value -> register bytes in the model's byte order."""
    return to_raw(reg, value).to_bytes(reg.size, "big" if model.big_endian else "little")


def decode(model: ServoModel, reg: Register, data: bytes | bytearray | list[int]) -> int:
    """Register bytes (exactly ``reg.size`` of them) -> signed value."""
    if len(data) != reg.size:
        raise ValueError(f"expected {reg.size} bytes, got {len(data)}")
    return from_raw(reg, int.from_bytes(bytes(data), "big" if model.big_endian else "little"))


# ------------------------------------------------------------------ Dynamixel
_U, _S2 = Encoding.UNSIGNED, Encoding.TWOS_COMPLEMENT


def _r(address: int, size: int, encoding: Encoding = _U, sign_bit: int | None = None, eeprom: bool = False) -> Register:
    return Register(address, size, encoding, sign_bit, eeprom)


def _x_series(load_reg: Reg) -> Mapping[Reg, Register]:
    """ROBOTIS X-series (Protocol 2.0) control table, little-endian."""
    return MappingProxyType(
        {
            Reg.MODEL_NUMBER: _r(0, 2, eeprom=True),
            Reg.FIRMWARE: _r(6, 1, eeprom=True),
            Reg.ID: _r(7, 1, eeprom=True),
            Reg.BAUD_RATE: _r(8, 1, eeprom=True),
            Reg.RETURN_DELAY: _r(9, 1, eeprom=True),
            Reg.DRIVE_MODE: _r(10, 1, eeprom=True),
            Reg.OPERATING_MODE: _r(11, 1, eeprom=True),
            Reg.HOMING_OFFSET: _r(20, 4, _S2, eeprom=True),
            Reg.MAX_POSITION_LIMIT: _r(48, 4, eeprom=True),
            Reg.MIN_POSITION_LIMIT: _r(52, 4, eeprom=True),
            Reg.TORQUE_ENABLE: _r(64, 1),
            Reg.STATUS_RETURN_LEVEL: _r(68, 1),
            Reg.HARDWARE_ERROR: _r(70, 1),
            Reg.BUS_WATCHDOG: _r(98, 1, _S2),  # e-Manual "Bus Watchdog(98)"
            Reg.PROFILE_ACCELERATION: _r(108, 4),
            Reg.PROFILE_VELOCITY: _r(112, 4),
            Reg.GOAL_POSITION: _r(116, 4, _S2),
            Reg.REALTIME_TICK: _r(120, 2),
            Reg.MOVING: _r(122, 1),
            load_reg: _r(126, 2, _S2),
            # e-Manual "Goal Current(102)": the current bound of current-based position mode (5)
            **({Reg.GOAL_CURRENT: _r(102, 2, _S2)} if load_reg is Reg.PRESENT_CURRENT else {}),
            Reg.PRESENT_VELOCITY: _r(128, 4, _S2),
            Reg.PRESENT_POSITION: _r(132, 4, _S2),
            Reg.PRESENT_VOLTAGE: _r(144, 2),
            Reg.PRESENT_TEMPERATURE: _r(146, 1),
        }
    )


DYNAMIXEL_ERROR_BITS = MappingProxyType(
    {0: "input_voltage", 2: "overheating", 3: "encoder", 4: "electrical_shock", 5: "overload"}
)

_DXL_VELOCITY = 0.229 * RPM  # Present/Profile Velocity unit [rad/s]
_DXL_ACCELERATION = 214.577 * 2.0 * math.pi / 3600.0  # Profile Acceleration unit [rad/s^2]


def _dynamixel(key: str, number: int, load_reg: Reg, load_unit: float, figures: tuple[float, float, float]) -> ServoModel:
    stall, speed, stiffness = figures
    return ServoModel(
        key=key,
        vendor="dynamixel",
        model_number=number,
        protocol="2.0",
        positions=4096,
        span_deg=360.0,
        stall_torque=stall,
        no_load_speed=speed,
        stiffness=stiffness,
        registers=_x_series(load_reg),
        big_endian=False,
        velocity_unit=_DXL_VELOCITY,
        load_reg=load_reg,
        load_unit=load_unit,
        voltage_unit=0.1,
        profile_velocity_unit=_DXL_VELOCITY,
        profile_acceleration_unit=_DXL_ACCELERATION,
        error_bits=DYNAMIXEL_ERROR_BITS,
        position_mode=3,
    )


KGCM = 9.80665e-2  # [N·m] per kg·cm

# Figures per model: (stall torque [N·m], no-load speed [rad/s], stiffness [N·m/rad]) at the nominal
# voltage (datasheets). Stiffness: position stiffness at the factory PID gains: P-only servos hold a
# load tau short of the goal by tau / stiffness, which the control loop feeds forward. Figures from
# the vendors' gain scaling (Dynamixel KPP = P/128 per tick at 885 = full PWM; Feetech STS duty =
# P * error_ticks / 4000) times the stall torque: STS3215 P=32, SCS0009 P=15, XL330 P=400, XL430
# P=640, XM430 P=800.
# Present Load (XL430) is 0.1 % of the maximum torque; Present Current is in
# model-specific mA units, divided here by the stall current to give a fraction.
DYNAMIXEL_MODELS: Mapping[str, ServoModel] = MappingProxyType(
    {
        "xl330-m288": _dynamixel("xl330-m288", 1200, Reg.PRESENT_CURRENT, 1.0e-3 / 1.47, (0.52, 103.0 * RPM, 1.20)),  # 5 V
        "xl330-m077": _dynamixel("xl330-m077", 1190, Reg.PRESENT_CURRENT, 1.0e-3 / 1.47, (0.228, 383.0 * RPM, 0.52)),  # 5 V
        "xl430-w250": _dynamixel("xl430-w250", 1060, Reg.PRESENT_LOAD, 1.0e-3, (1.4, 57.0 * RPM, 5.16)),  # 11.1 V
        "xm430-w350": _dynamixel("xm430-w350", 1020, Reg.PRESENT_CURRENT, 2.69e-3 / 2.3, (4.1, 46.0 * RPM, 18.9)),  # 12 V
    }
)

# Baud Rate(8) of the X series: value per rate [bit/s] (ROBOTIS e-Manual, XL430-W250 / XL330-M288).
DYNAMIXEL_BAUD = MappingProxyType(
    {9600: 0, 57600: 1, 115200: 2, 1_000_000: 3, 2_000_000: 4, 3_000_000: 5, 4_000_000: 6, 4_500_000: 7}
)


# -------------------------------------------------------------------- Feetech
_SM = Encoding.SIGN_MAGNITUDE


def _sts_series() -> Mapping[Reg, Register]:
    """Feetech STS/SMS memory table (little-endian, sign-magnitude signed values)."""
    return MappingProxyType(
        {
            Reg.FIRMWARE: _r(0, 1, eeprom=True),
            Reg.MODEL_NUMBER: _r(3, 2, eeprom=True),
            Reg.ID: _r(5, 1, eeprom=True),
            Reg.BAUD_RATE: _r(6, 1, eeprom=True),
            Reg.RETURN_DELAY: _r(7, 1, eeprom=True),
            Reg.STATUS_RETURN_LEVEL: _r(8, 1, eeprom=True),
            Reg.MIN_POSITION_LIMIT: _r(9, 2, eeprom=True),
            Reg.MAX_POSITION_LIMIT: _r(11, 2, eeprom=True),
            Reg.HOMING_OFFSET: _r(31, 2, _SM, 11, eeprom=True),
            Reg.OPERATING_MODE: _r(33, 1, eeprom=True),
            Reg.TORQUE_ENABLE: _r(40, 1),
            Reg.ACCELERATION: _r(41, 1),
            Reg.GOAL_POSITION: _r(42, 2, _SM, 15),
            Reg.GOAL_SPEED: _r(46, 2, _SM, 15),
            Reg.TORQUE_LIMIT: _r(48, 2),
            Reg.LOCK: _r(55, 1),
            Reg.PRESENT_POSITION: _r(56, 2, _SM, 15),
            Reg.PRESENT_VELOCITY: _r(58, 2, _SM, 15),
            Reg.PRESENT_LOAD: _r(60, 2, _SM, 10),
            Reg.PRESENT_VOLTAGE: _r(62, 1),
            Reg.PRESENT_TEMPERATURE: _r(63, 1),
            Reg.HARDWARE_ERROR: _r(65, 1),
            Reg.MOVING: _r(66, 1),
        }
    )


def _scs_series() -> Mapping[Reg, Register]:
    """Feetech SCS memory table: the STS one without Homing Offset, Operating Mode, Torque Limit and
    Acceleration, and Lock at 48 (big-endian on the wire; the packets layer orders the bytes). Feetech's
    SCSCL.h lists Torque Enable 40, Goal Position 42, Goal Time 44, Goal Speed 46, Lock 48 and nothing at
    41 (its WritePosEx takes an acceleration and sends none)."""
    sts = dict(_sts_series())
    for reg in (Reg.HOMING_OFFSET, Reg.OPERATING_MODE, Reg.TORQUE_LIMIT, Reg.ACCELERATION):
        del sts[reg]
    sts[Reg.LOCK] = _r(48, 1)
    return MappingProxyType(sts)


# Status register (65) and the status byte of every reply share these bits.
FEETECH_ERROR_BITS = MappingProxyType(
    {0: "input_voltage", 1: "encoder", 2: "overheating", 3: "electrical_shock", 5: "overload"}
)


def _feetech(key: str, number: int, scs: bool, figures: tuple[float, float, float]) -> ServoModel:
    # SCS series (SCS0009): a potentiometer, 1024 steps over 300 deg (Feetech SCS0009 datasheet
    # "0-300 deg, 1024 steps"), so 1228.8 steps would make a whole turn; STS: 4096 steps per turn
    # (12-bit magnetic encoder).
    positions, span_deg = (1024, 300.0) if scs else (4096, 360.0)
    step = math.radians(span_deg) / positions
    stall, speed, stiffness = figures
    return ServoModel(
        key=key,
        vendor="feetech",
        model_number=number,
        protocol="scs" if scs else "sts",
        positions=positions,
        span_deg=span_deg,
        stall_torque=stall,
        no_load_speed=speed,
        stiffness=stiffness,
        registers=_scs_series() if scs else _sts_series(),
        big_endian=scs,
        velocity_unit=step,  # Present/Goal Speed in steps/s
        load_reg=Reg.PRESENT_LOAD,
        load_unit=1.0e-3,  # 0.1 % of the maximum torque
        voltage_unit=0.1,
        profile_velocity_unit=step,
        profile_acceleration_unit=100.0 * step,  # Acceleration in 100 steps/s^2
        error_bits=FEETECH_ERROR_BITS,
        position_mode=0,
    )


FEETECH_MODELS: Mapping[str, ServoModel] = MappingProxyType(
    {
        "sts3215": _feetech("sts3215", 777, False, (2.94, 45.0 * RPM, 15.3)),  # 12 V (C018): 30 kg·cm
        "sts3250": _feetech("sts3250", 2825, False, (50.0 * KGCM, math.radians(60.0) / 0.133, 25.6)),  # 12 V
        "scs0009": _feetech("scs0009", 1284, True, (2.3 * KGCM, math.radians(60.0) / 0.1, 0.16)),  # 6 V
    }
)

# Baud rate (address 6) of the STS/SCS series: value per rate [bit/s] (Feetech STS3215 memory table).
FEETECH_BAUD = MappingProxyType(
    {1_000_000: 0, 500_000: 1, 250_000: 2, 128_000: 3, 115200: 4, 76800: 5, 57600: 6, 38400: 7}
)

ALL_MODELS: Mapping[str, ServoModel] = MappingProxyType({**DYNAMIXEL_MODELS, **FEETECH_MODELS})


def servo_model(key: str, vendor: Literal["dynamixel", "feetech"] | None = None) -> ServoModel:
    """Look up a servo model by its lower-case key; ConfigError lists the known keys."""
    table = {"dynamixel": DYNAMIXEL_MODELS, "feetech": FEETECH_MODELS, None: ALL_MODELS}[vendor]
    try:
        return table[key]
    except KeyError:
        raise ConfigError(
            f"unknown {vendor + ' ' if vendor else ''}servo model {key!r}; known: {', '.join(sorted(table))}"
        ) from None


def model_key_by_number(vendor: Literal["dynamixel", "feetech"], number: int) -> str | None:
    table = DYNAMIXEL_MODELS if vendor == "dynamixel" else FEETECH_MODELS
    for key, model in table.items():
        if model.model_number == number:
            return key
    return None


def block(model: ServoModel, first: Reg, last: Reg) -> tuple[int, int]:
    """(start address, length [bytes]) of the contiguous span from ``first`` to the end of ``last``."""
    a, b = model.reg(first), model.reg(last)
    start, end = a.address, b.address + b.size
    if end <= start:
        raise ValueError(f"{last.value} does not follow {first.value} on {model.key}")
    return start, end - start


def field_of(model: ServoModel, reg: Reg, start: int, data: bytes) -> int:
    """Decode register ``reg`` out of a block read from ``start`` (as ``decode``, with the register's
    place and encoding looked up once per model, register and start: this runs for every field of every
    servo's reply on every control tick)."""
    key = (model.key, id(reg), start)  # Enum's own hash is Python code; a member's id is fixed
    f = _FIELDS.get(key)
    if f is None:
        f = _FIELDS[key] = _field(model, reg, start)
    off, end, order, signed, sign_bit = f
    if end > len(data):
        raise ValueError(f"{reg.value} is not inside the block read from {start} ({len(data)} bytes)")
    raw = int.from_bytes(data[off:end], order)
    if sign_bit is None:
        return raw - signed if signed and raw >= signed >> 1 else raw
    magnitude = raw & ((1 << sign_bit) - 1)
    return -magnitude if raw >> sign_bit & 1 else magnitude


#: (model key, id of the Reg, block start) -> _field's answer
_FIELDS: dict[tuple[str, int, int], tuple[int, int, str, int, int | None]] = {}


def _field(model: ServoModel, reg: Reg, start: int) -> tuple[int, int, str, int, int | None]:
    """Where ``reg`` lies in a block read from ``start`` and how it decodes: (offset, end, byte order,
    2**bits for two's complement or 0, sign bit for sign-magnitude or None) -- ``from_raw``'s rules."""
    r = model.reg(reg)
    off = r.address - start
    if off < 0:
        raise ValueError(f"{reg.value} is not inside the block read from {start}")
    bits = 8 * r.size
    signed = 1 << bits if r.encoding is Encoding.TWOS_COMPLEMENT else 0
    sign_bit = r.sign_bit if r.encoding is Encoding.SIGN_MAGNITUDE else None
    return off, off + r.size, "big" if model.big_endian else "little", signed, sign_bit
