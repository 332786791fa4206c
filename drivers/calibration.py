"""Per-joint calibration records and the pure tick <-> SI conversions: the one place they happen.

A joint's raw servo position ``ticks`` maps to its angle ``q`` [rad] by

    q = direction * (ticks - zero_ticks) * 2*pi / ticks_per_turn

and a slide joint's displacement [m] by the same with ``metres_per_turn`` in
place of 2*pi (:class:`SlideCalibration`). Round, never truncate; wrap at one
turn is resolved towards the calibrated range; anything outside the range is
refused, never wrapped silently. :func:`for_servo` builds the record of a
servo model from the drivers' table, so nothing above the drivers needs its
resolution.

Also here: the import of LeRobot calibration files (``from_lerobot``; its
docstring states the mapping).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from armctl.models.errors import ConfigError, LimitError
from armctl.drivers.tables import servo_model


@dataclass(frozen=True)
class JointCalibration:
    """Calibration of one joint.

    zero_ticks: raw position [ticks] at q = 0; direction: +1 or -1 (sign of
    rad per tick); ticks_per_turn: encoder resolution [ticks/turn];
    lower/upper: joint limits [rad]; positions: raw positions the servo
    reports (None: one whole turn, as a magnetic encoder; 1024 over 300 deg
    on a potentiometer servo).
    """

    zero_ticks: int
    direction: int
    lower: float
    upper: float
    ticks_per_turn: float = 4096
    positions: int | None = None

    def __post_init__(self) -> None:
        if self.direction not in (1, -1):
            raise ConfigError(f"direction must be 1 or -1, got {self.direction!r}")
        if self.ticks_per_turn <= 0:
            raise ConfigError(f"ticks_per_turn must be positive, got {self.ticks_per_turn!r}")
        if not (math.isfinite(self.lower) and math.isfinite(self.upper) and self.lower < self.upper):
            raise ConfigError(f"limits must be finite with lower < upper, got [{self.lower}, {self.upper}]")

    @property
    def per_turn(self) -> float:
        """Joint travel per servo turn [rad]."""
        return 2.0 * math.pi

    @property
    def rad_per_tick(self) -> float:  # [m] per tick on a slide
        return self.per_turn / self.ticks_per_turn

    @property
    def max_ticks(self) -> int:
        """The largest raw position the servo reports [ticks]."""
        return (self.positions if self.positions is not None else math.ceil(self.ticks_per_turn)) - 1

    def ticks_to_rad(self, ticks: int) -> float:
        """Raw ticks -> angle [rad], taking the one-turn wrap nearest the calibrated range."""
        q = self.direction * (int(ticks) - self.zero_ticks) * self.rad_per_tick
        mid = 0.5 * (self.lower + self.upper)
        return q - self.per_turn * round((q - mid) / self.per_turn)

    def rad_to_ticks(self, q: float) -> int:
        """Angle [rad] -> raw ticks in [0, max_ticks], rounded; refuses out-of-range angles."""
        if not math.isfinite(q):
            raise LimitError(f"angle must be finite, got {q!r}")
        half_tick = 0.5 * self.rad_per_tick
        if q < self.lower - half_tick or q > self.upper + half_tick:
            raise LimitError(f"angle {q:.5f} rad is outside the limits [{self.lower:.5f}, {self.upper:.5f}] rad")
        raw = self.zero_ticks + self.direction * q / self.rad_per_tick
        ticks = int(np.rint(raw))
        if not 0 <= ticks <= self.max_ticks:
            raise LimitError(
                f"angle {q:.5f} rad maps to raw position {ticks}, outside 0..{self.max_ticks}: "
                "recalibrate (the joint's range crosses the encoder wrap)"
            )
        return ticks

    def check_no_wrap(self) -> None:
        """ConfigError if a limit maps outside the raw positions 0..max_ticks (the range crosses the wrap)."""
        for q in (self.lower, self.upper):
            raw = self.zero_ticks + self.direction * q / self.rad_per_tick
            if not -0.5 <= raw < self.max_ticks + 0.5:
                raise ConfigError(
                    f"limit {q:.6g} maps to raw position {raw:.0f} with zero_ticks = "
                    f"{self.zero_ticks}, direction = {self.direction}: outside 0..{self.max_ticks} (the range "
                    "crosses the encoder wrap); recalibrate or narrow the limits"
                )


@dataclass(frozen=True)
class SlideCalibration(JointCalibration):
    """Calibration of a servo driving a slide joint: the "angle" is a displacement [m].

    ``q = direction * (ticks - zero_ticks) * metres_per_turn / ticks_per_turn``;
    lower/upper [m]; the one-turn wrap is one ``metres_per_turn`` of travel.
    """

    metres_per_turn: float = 0.0

    def __post_init__(self) -> None:
        super().__post_init__()
        if not (math.isfinite(self.metres_per_turn) and self.metres_per_turn > 0):
            raise ConfigError(f"metres_per_turn must be a positive length [m], got {self.metres_per_turn!r}")

    @property
    def per_turn(self) -> float:
        """Slide travel per servo turn [m]."""
        return self.metres_per_turn


def for_servo(model: str, zero_ticks: int, direction: int, lower: float, upper: float,
              metres_per_turn: float | None = None) -> JointCalibration:
    """The calibration of a joint driven by servo ``model`` (a key of the drivers' table): its
    resolution and raw range from the table; a slide's record where ``metres_per_turn`` [m] is given."""
    m = servo_model(model)
    positions = m.positions if m.span_deg < 360.0 else None  # None: the whole turn
    if metres_per_turn is not None:
        return SlideCalibration(int(zero_ticks), int(direction), float(lower), float(upper), m.ticks_per_turn,
                                positions, float(metres_per_turn))
    return JointCalibration(int(zero_ticks), int(direction), float(lower), float(upper), m.ticks_per_turn, positions)


def around_zero(model: str, zero_ticks: int, direction: int, metres_per_turn: float | None = None) -> JointCalibration:
    """A provisional calibration (while calibrating) that reads any raw position as the travel from
    ``zero_ticks``, the one-turn wrap resolved towards q = 0 (half a turn either side)."""
    half = 0.5 * (2.0 * math.pi if metres_per_turn is None else metres_per_turn)
    return for_servo(model, zero_ticks, direction, -half, half, metres_per_turn)


def in_one_turn(model: str, ticks: int) -> int:
    """A raw position [ticks] as its place within one encoder turn of servo ``model``."""
    return int(int(ticks) % servo_model(model).ticks_per_turn)


# ------------------------------------------------------------ LeRobot import
ZeroConvention = Literal["half_turn", "range_mid"]


@dataclass(frozen=True)
class LeRobotMotorCalibration:
    """One motor's entry of a LeRobot calibration file (raw servo units, as LeRobot stores them)."""

    name: str
    id: int
    drive_mode: int
    homing_offset: int  # [ticks], already written to the servo's Homing Offset register
    range_min: int  # [ticks] of Present Position (homing offset included)
    range_max: int


def read_lerobot(path: str | Path) -> dict[str, LeRobotMotorCalibration]:
    """Parse a LeRobot calibration JSON: ``{motor: {id, drive_mode, homing_offset, range_min, range_max}}``."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except OSError as e:
        raise ConfigError(f"cannot read LeRobot calibration {path}: {e.strerror or e}") from e
    except json.JSONDecodeError as e:
        raise ConfigError(f"LeRobot calibration {path} is not valid JSON: {e}") from e
    if not isinstance(data, dict) or not data:
        raise ConfigError(f"LeRobot calibration {path}: expected an object of motors, got {type(data).__name__}")
    motors: dict[str, LeRobotMotorCalibration] = {}
    for name, entry in data.items():
        if not isinstance(entry, dict):
            raise ConfigError(f"LeRobot calibration {path}: motor {name!r} must be an object, got {entry!r}")
        values: dict[str, int] = {}
        for key in ("id", "drive_mode", "homing_offset", "range_min", "range_max"):
            v = entry.get(key)
            if isinstance(v, bool) or not isinstance(v, int):
                raise ConfigError(
                    f"LeRobot calibration {path}: motor {name!r} key {key!r} must be an integer, got {v!r}"
                )
            values[key] = v
        if values["drive_mode"] not in (0, 1):
            raise ConfigError(
                f"LeRobot calibration {path}: motor {name!r} drive_mode must be 0 or 1, got {values['drive_mode']}"
            )
        if values["range_min"] >= values["range_max"]:
            raise ConfigError(
                f"LeRobot calibration {path}: motor {name!r} has range_min {values['range_min']} >= "
                f"range_max {values['range_max']}; recalibrate that joint through its full range"
            )
        motors[name] = LeRobotMotorCalibration(name=name, **values)
    return motors


def joint_from_lerobot(
    motor: LeRobotMotorCalibration,
    *,
    direction: int = 1,
    lower: float | None = None,
    upper: float | None = None,
    zero: ZeroConvention = "half_turn",
    ticks_per_turn: int = 4096,
    drive_mode_in_servo: bool = False,
) -> JointCalibration:
    """One LeRobot motor entry -> a JointCalibration (see ``from_lerobot`` for the mapping)."""
    if not 0 <= motor.range_min < motor.range_max <= ticks_per_turn - 1:
        raise ConfigError(
            f"LeRobot motor {motor.name!r}: range {motor.range_min}..{motor.range_max} is outside "
            f"0..{ticks_per_turn - 1} ticks; recalibrate (the homing offset should centre the range)"
        )
    if direction not in (1, -1):
        raise ConfigError(f"direction of {motor.name!r} must be 1 or -1, got {direction!r}")
    if zero == "half_turn":
        zero_ticks = (ticks_per_turn - 1) // 2
    elif zero == "range_mid":
        zero_ticks = int(np.rint(0.5 * (motor.range_min + motor.range_max)))
    else:
        raise ConfigError(f"zero must be 'half_turn' or 'range_mid', got {zero!r}")
    if motor.drive_mode and not drive_mode_in_servo:
        direction = -direction
    rad_per_tick = 2.0 * math.pi / ticks_per_turn
    ends = sorted(direction * (t - zero_ticks) * rad_per_tick for t in (motor.range_min, motor.range_max))
    lo = ends[0] if lower is None else max(ends[0], lower)
    hi = ends[1] if upper is None else min(ends[1], upper)
    if not lo < hi:
        raise ConfigError(
            f"LeRobot motor {motor.name!r}: its recorded range [{ends[0]:.4f}, {ends[1]:.4f}] rad does not "
            f"overlap the joint limits [{lower}, {upper}] rad; check the joint's direction or recalibrate"
        )
    return JointCalibration(
        zero_ticks=zero_ticks, direction=direction, lower=lo, upper=hi, ticks_per_turn=ticks_per_turn
    )


def from_lerobot(
    path: str | Path,
    joint_names: Sequence[str] | Mapping[str, str],
    lower: Mapping[str, float] | Sequence[float] | None = None,
    upper: Mapping[str, float] | Sequence[float] | None = None,
    *,
    directions: Mapping[str, int] | Sequence[int] | None = None,
    zero: ZeroConvention = "half_turn",
    ticks_per_turn: int = 4096,
    drive_mode_in_servo: bool = False,
) -> dict[str, JointCalibration]:
    """Import a LeRobot calibration file as armctl calibrations, keyed by joint name.

    Mapping (raw Present Position ``p`` [ticks] -> joint angle ``q`` [rad])::

        q = direction * (p - zero_ticks) * 2*pi / ticks_per_turn

    LeRobot writes each servo's Homing Offset so that the pose the arm held
    during calibration reads half a turn (``(ticks_per_turn - 1) // 2`` = 2047);
    Present Position already includes that offset, so ``homing_offset`` itself
    does not enter the mapping. Assumption (``zero="half_turn"``, the default):
    that calibration pose is the MJCF zero pose (q = 0), as for the SO-101
    models that follow LeRobot's calibration pose. ``zero="range_mid"`` puts
    q = 0 at the middle of range_min..range_max instead, which is where
    LeRobot's own degree normalisation has its zero.

    ``direction`` is the arm's nominal sign of rad per tick (arm.toml), flipped
    when ``drive_mode`` is 1 unless the servo applies its drive mode itself
    (``drive_mode_in_servo=True``, e.g. a Dynamixel whose Drive Mode register
    has the reverse bit set: its Present Position is already reversed).
    Limits are the recorded range_min..range_max in radians, intersected with
    ``lower``/``upper`` (e.g. the MJCF joint range) where given.

    ``joint_names`` lists the joints to import (names as in the file), or maps
    joint name -> LeRobot motor name where they differ.
    """
    motors = read_lerobot(path)
    names = dict(joint_names) if isinstance(joint_names, Mapping) else {j: j for j in joint_names}
    order = list(names)

    def per_joint(values: Mapping[str, Any] | Sequence[Any] | None, what: str) -> dict[str, Any]:
        if values is None:
            return {}
        if isinstance(values, Mapping):
            return dict(values)
        values = list(values)
        if len(values) != len(order):
            raise ConfigError(f"{what}: expected {len(order)} values (one per joint), got {len(values)}")
        return dict(zip(order, values))

    lo, hi, dirs = per_joint(lower, "lower"), per_joint(upper, "upper"), per_joint(directions, "directions")
    missing = [m for m in names.values() if m not in motors]
    if missing:
        raise ConfigError(
            f"LeRobot calibration {path} has no motor {', '.join(map(repr, missing))}; "
            f"it has {', '.join(map(repr, motors))}"
        )
    out: dict[str, JointCalibration] = {}
    for joint, motor_name in names.items():
        out[joint] = joint_from_lerobot(
            motors[motor_name],
            direction=int(dirs.get(joint, 1)),
            lower=lo.get(joint),
            upper=hi.get(joint),
            zero=zero,
            ticks_per_turn=ticks_per_turn,
            drive_mode_in_servo=drive_mode_in_servo,
        )
    return out
