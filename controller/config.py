"""Arm configuration: ``models/<arm>/arm.toml`` + the MJCF limits + the user's calibration.

An arm is described by its ``arm.toml`` (which servo drives which MJCF joint,
the bus, IK defaults; see models/README.md) and the user's own file written by
``armctl calibrate`` (per-joint zero offsets, directions and limits, plus a few
settings). This module parses both, validates every key with one-line
messages that name the file, the key and the value, and hands the drivers
their ``ServoSpec`` records.

Units: joint values in rad (hinges) or m (slides); velocities [rad/s] or
[m/s]; accelerations [rad/s^2] or [m/s^2]; torques [N·m]. The servo models'
facts (resolution, speed, torque) come from the drivers' table
(``drivers.tables.servo_model``) and the records that turn raw ticks into SI
from ``drivers.calibration``; ``zero_ticks`` is raw encoder data, passed to
the drivers as it is.

User config lookup: ``$ARMCTL_CONFIG`` (one file) if set, else
``$XDG_CONFIG_HOME/armctl/<arm>.toml``, else ``~/.config/armctl/<arm>.toml``.
A missing file at the default place is an empty configuration (nothing
calibrated yet); a file named by ``--config`` or ``$ARMCTL_CONFIG`` must exist
(a typo must not silently drop the calibration), except for the command that
writes it (``armctl calibrate``)::

    arm = "so101"
    [calibration.shoulder_pan]
    zero_ticks = 2047        # raw ticks at q = 0
    direction = -1           # +1 / -1
    lower = -1.9             # [rad] (optional; default the model's limit)
    upper = 1.9
    [settings]
    port = "/dev/ttyACM0"
    exit_policy = "hold"     # "hold" | "torque-off" | "rest"
    rate_hz = 100.0          # control-loop rate [Hz], within RATE_RANGE_HZ
    speed = 1.0              # simulation speed (sim time per wall time)
    orientation_tolerance_deg = 1.0   # how close an asked tip orientation must be [deg]
    [poses.over_cube]        # armctl pose save over_cube: every servo joint [rad] ([m] on a slide)
    shoulder_pan = 0.12
    gripper = 0.35
"""

from __future__ import annotations

import functools
import json
import math
import os
import re
import tempfile
import tomllib
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any, Literal

import mujoco
import numpy as np

from armctl import models
from armctl.drivers.base import ExitPolicy, ServoSpec
from armctl.drivers.calibration import for_servo
from armctl.drivers.errors import ConfigError
from armctl.drivers.tables import servo_model

IKMode = Literal["position", "axis", "pose"]
Vendor = Literal["feetech", "dynamixel"]

VELOCITY_FRACTION = 0.8  # default max velocity: this fraction of the no-load speed
ACCELERATION_TIME = 0.2  # [s] default max acceleration reaches max velocity in this time

PROTOCOLS: Mapping[str, tuple[str, ...]] = MappingProxyType({"feetech": ("sts", "scs"), "dynamixel": ("2.0",)})
BAUDS: Mapping[str, tuple[int, ...]] = MappingProxyType(
    {
        "feetech": (1_000_000, 500_000, 250_000, 128_000, 115_200, 76_800, 57_600, 38_400, 19_200),
        "dynamixel": (9_600, 57_600, 115_200, 1_000_000, 2_000_000, 3_000_000, 4_000_000, 4_500_000),
    }
)
IK_MODES = ("position", "axis", "pose")
EXIT_POLICIES = tuple(p.value for p in ExitPolicy)

ARM_KEYS = ("name", "mjcf", "tip", "base", "vendor", "protocol", "baud", "ik_mode", "tool_axis",
            "approach", "home", "rest", "example_target")
ARM_REQUIRED = ("name", "mjcf", "tip", "vendor", "protocol", "baud", "home", "rest")
JOINT_KEYS = ("name", "id", "servo", "direction", "zero_ticks", "lower", "upper", "max_velocity",
              "max_acceleration", "metres_per_turn")
JOINT_REQUIRED = ("name", "id", "servo", "direction", "zero_ticks")
CALIBRATION_KEYS = ("zero_ticks", "direction", "lower", "upper")
GRIPPER_KEYS = ("joint", "fixed_jaw", "moving_jaw", "grasp_site")
GRIPPER_REQUIRED = ("joint", "fixed_jaw", "moving_jaw")
SETTINGS_KEYS = ("port", "exit_policy", "rate_hz", "speed", "orientation_tolerance_deg")
# The control loop's rate: below 10 Hz the goals step too coarsely to track a trajectory; above
# 1 kHz no serial bus answers a sync read in time (every tick would overrun).
RATE_RANGE_HZ = (10.0, 1000.0)
RATE_HZ_DEFAULT = 100.0
USER_KEYS = ("arm", "calibration", "settings", "poses")
# A saved pose's name: a simple identifier, so it is a bare TOML key and one word on a command line.
POSE_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
POSE_NAME_RULE = "a simple identifier: letters, digits and _, not starting with a digit"


# ---------------------------------------------------------------- records
@dataclass(frozen=True)
class JointConfig:
    """One servo joint of an arm.

    name: MJCF joint; id: servo id on the bus (0..252); servo: model key;
    direction: +1/-1 (sign of joint motion per tick); zero_ticks: raw ticks at
    q = 0; lower/upper: limits [rad] ([m] for a slide); max_velocity [rad/s]
    ([m/s]); max_acceleration [rad/s^2] ([m/s^2]); metres_per_turn: slide
    travel per servo turn [m], None for a hinge.
    """

    name: str
    id: int
    servo: str
    direction: int
    zero_ticks: int
    lower: float
    upper: float
    max_velocity: float
    max_acceleration: float
    metres_per_turn: float | None = None

    @property
    def is_slide(self) -> bool:
        return self.metres_per_turn is not None


@dataclass(frozen=True)
class JointOverride:
    """A user's calibration of one joint; None keeps the arm.toml / MJCF value.

    zero_ticks: raw ticks at q = 0; direction: +1/-1; lower/upper [rad] ([m] for a slide).
    """

    zero_ticks: int | None = None
    direction: int | None = None
    lower: float | None = None
    upper: float | None = None


@dataclass(frozen=True)
class Calibration:
    """Per-joint calibration overrides, keyed by joint name.

    Values may be given as ``JointOverride`` or as anything with ``zero_ticks``,
    ``direction``, ``lower``, ``upper`` attributes (e.g. the
    ``drivers.calibration.JointCalibration`` records that ``from_lerobot``
    returns), or as plain mappings of those keys. ``source`` is the file it
    came from (for messages), if any.
    """

    joints: Mapping[str, JointOverride] = field(default_factory=dict)
    source: Path | None = None

    def __post_init__(self) -> None:
        converted = {str(k): _as_override(k, v) for k, v in dict(self.joints).items()}
        object.__setattr__(self, "joints", MappingProxyType(converted))

    def __getitem__(self, joint: str) -> JointOverride:
        return self.joints[joint]

    def __contains__(self, joint: object) -> bool:
        return joint in self.joints

    def __iter__(self) -> Iterator[str]:
        return iter(self.joints)

    def __len__(self) -> int:
        return len(self.joints)

    def get(self, joint: str, default: JointOverride | None = None) -> JointOverride | None:
        return self.joints.get(joint, default)


def _as_override(joint: object, value: object) -> JointOverride:
    if isinstance(value, JointOverride):
        return value
    if isinstance(value, Mapping):
        unknown = sorted(set(value) - set(CALIBRATION_KEYS))
        if unknown:
            raise ConfigError(
                f"calibration of {joint!r}: unknown key {unknown[0]!r}; allowed: {', '.join(CALIBRATION_KEYS)}"
            )
        return JointOverride(**{k: value.get(k) for k in CALIBRATION_KEYS})
    if all(hasattr(value, k) for k in CALIBRATION_KEYS):
        return JointOverride(**{k: getattr(value, k) for k in CALIBRATION_KEYS})
    raise ConfigError(f"calibration of {joint!r}: expected zero_ticks/direction/lower/upper, got {value!r}")


@dataclass(frozen=True)
class Settings:
    """User settings; None = not set. port: serial device; rate_hz: loop rate [Hz];
    speed: simulation speed [sim s per wall s]; orientation_tolerance: how close an
    asked tip orientation must be reached [rad] (the file gives it in degrees)."""

    port: str | None = None
    exit_policy: ExitPolicy | None = None
    rate_hz: float | None = None
    speed: float | None = None
    orientation_tolerance: float | None = None


@dataclass(frozen=True)
class UserConfig:
    """The user's file for one arm: calibration, settings, saved poses, and where it is (or would be).

    poses: name -> {joint: value [rad] ([m] on a slide)}, as ``armctl pose save`` wrote them
    (checked against the arm's joints where they are used)."""

    calibration: Calibration
    settings: Settings
    path: Path
    poses: Mapping[str, Mapping[str, float]] = field(default_factory=lambda: MappingProxyType({}))

    @property
    def exists(self) -> bool:
        return self.path.is_file()


@dataclass(frozen=True)
class GripperConfig:
    """The ``[gripper]`` table of arm.toml: which servo joint opens the jaws and which MJCF geoms the jaws are.

    joint: the servo joint of the moving jaw; fixed_jaw / moving_jaw: the jaws' capsule geoms in the MJCF
    (the angle -> width map is computed from their shapes, ``controller.gripper``); grasp_site: the site
    between the jaws where a held object's width is measured (default: the arm's tip site).
    """

    joint: str
    fixed_jaw: str
    moving_jaw: str
    grasp_site: str


@dataclass(frozen=True)
class ArmConfig:
    """A validated arm: its files, bus, IK defaults and servo joints (in bus order).

    tool_axis (tip frame) and approach (world) are unit vectors; example_target [m];
    home / rest are MJCF keyframe names.
    """

    name: str
    path: Path
    mjcf: Path
    tip: str
    base: str
    vendor: Vendor
    protocol: str
    baud: int
    ik_mode: IKMode
    tool_axis: tuple[float, float, float]
    approach: tuple[float, float, float]
    home: str
    rest: str
    example_target: tuple[float, float, float]
    joints: tuple[JointConfig, ...]
    gripper: GripperConfig | None = None

    @property
    def joint_names(self) -> tuple[str, ...]:
        return tuple(j.name for j in self.joints)

    @property
    def max_velocity(self) -> np.ndarray:
        """Per-joint velocity limits, shape (n,) [rad/s or m/s]."""
        return np.array([j.max_velocity for j in self.joints])

    @property
    def max_acceleration(self) -> np.ndarray:
        """Per-joint acceleration limits, shape (n,) [rad/s^2 or m/s^2]."""
        return np.array([j.max_acceleration for j in self.joints])

    def joint(self, name: str) -> JointConfig:
        for j in self.joints:
            if j.name == name:
                return j
        raise ConfigError(f"{self.path}: arm {self.name!r} has no servo joint {name!r}; joints: {', '.join(self.joint_names)}")

    def servo_specs(self, calibration: Calibration | Mapping[str, Any] | None = None) -> list[ServoSpec]:
        """The drivers' servo records, in bus order; ``calibration`` overrides
        zero_ticks / direction / limits per joint (the rest from arm.toml)."""
        cal = _coerce_calibration(calibration)
        where = str(cal.source) if cal.source is not None else "calibration"
        unknown = [k for k in cal if k not in self.joint_names]
        if unknown:
            raise ConfigError(
                f"{where}: joint {unknown[0]!r} is not a servo joint of {self.name!r}; joints: {', '.join(self.joint_names)}"
            )
        mj_lower, mj_upper = _mjcf_limits(self)
        specs = []
        for j in self.joints:
            o = cal.get(j.name) or JointOverride()
            zero = j.zero_ticks if o.zero_ticks is None else o.zero_ticks
            direction = j.direction if o.direction is None else o.direction
            lower = j.lower if o.lower is None else o.lower
            upper = j.upper if o.upper is None else o.upper
            # name the file a bad value came from: the user's calibration or arm.toml
            overridden = any(getattr(o, k) is not None for k in CALIBRATION_KEYS)
            file, sec = (where, f"[calibration.{j.name}]") if overridden else (str(self.path), f"[[joint]] {j.name!r}")
            _check_int(file, sec, "zero_ticks", zero, 0, servo_model(j.servo).positions - 1)
            _check_direction(file, sec, direction)
            for key, v in (("lower", lower), ("upper", upper)):
                _check_number(file, sec, key, v)
            if not lower < upper:
                raise ConfigError(f"{file}: {sec} needs lower < upper, got lower = {lower}, upper = {upper}")
            lo_m, hi_m = mj_lower[j.name], mj_upper[j.name]
            if lower < lo_m - 1e-9 or upper > hi_m + 1e-9:
                raise ConfigError(
                    f"{file}: {sec} limits [{lower}, {upper}] go beyond the model's range "
                    f"[{lo_m:.6g}, {hi_m:.6g}] in {self.mjcf.name}"
                )
            jc = for_servo(j.servo, zero, direction, lower, upper, j.metres_per_turn)
            try:
                jc.check_no_wrap()
            except ConfigError as e:
                raise ConfigError(f"{file}: {sec}: {e}") from None
            specs.append(ServoSpec(joint=j.name, id=j.id, model=j.servo, calibration=jc))
        return specs

    def limits(self, calibration: Calibration | Mapping[str, Any] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(lower, upper) per joint after calibration, shapes (n,) [rad or m]."""
        specs = self.servo_specs(calibration)
        return (np.array([s.calibration.lower for s in specs]), np.array([s.calibration.upper for s in specs]))

    def keyframe(self, name: str) -> np.ndarray:
        """The servo joints' values in an MJCF keyframe (e.g. ``home``, ``rest``), shape (n,)."""
        m = _load_mjcf(self.mjcf, self.path)
        kid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_KEY, name)
        if kid < 0:
            raise ConfigError(f"{self.mjcf}: no keyframe {name!r}")
        qpos = m.key_qpos[kid]
        return np.array([qpos[m.jnt_qposadr[m.joint(j.name).id]] for j in self.joints])


def _coerce_calibration(calibration: Calibration | Mapping[str, Any] | None) -> Calibration:
    if calibration is None:
        return Calibration()
    if isinstance(calibration, Calibration):
        return calibration
    if isinstance(calibration, Mapping):
        return Calibration(calibration)
    raise ConfigError(f"calibration: expected a Calibration or a mapping joint -> overrides, got {calibration!r}")


# ---------------------------------------------------------------- value checks
def _where(file: str | Path, section: str) -> str:
    """``section`` is the table as written: "[arm]", "[[joint]] 'elbow_flex'", "[settings]"."""
    return f"{file}: {section}"


def _type_name(v: object) -> str:
    return {bool: "a boolean", int: "an integer", float: "a number", str: "a string", list: "a list", dict: "a table"}.get(
        type(v), type(v).__name__
    )


def _check_number(file: str | Path, section: str, key: str, v: object, *, positive: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ConfigError(f"{_where(file, section)} key {key!r}: expected a number, got {_type_name(v)} {v!r}")
    if not math.isfinite(v):
        raise ConfigError(f"{_where(file, section)} key {key!r}: expected a finite number, got {v!r}")
    if positive and not v > 0:
        raise ConfigError(f"{_where(file, section)} key {key!r}: expected a positive number, got {v!r}")
    return float(v)


def _check_int(file: str | Path, section: str, key: str, v: object, lo: int, hi: int) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise ConfigError(f"{_where(file, section)} key {key!r}: expected an integer, got {_type_name(v)} {v!r}")
    if not lo <= v <= hi:
        raise ConfigError(f"{_where(file, section)} key {key!r}: {v} is outside {lo}..{hi}")
    return v


def _check_str(file: str | Path, section: str, key: str, v: object, choices: tuple[str, ...] | None = None) -> str:
    if not isinstance(v, str):
        raise ConfigError(f"{_where(file, section)} key {key!r}: expected a string, got {_type_name(v)} {v!r}")
    if choices is not None and v not in choices:
        raise ConfigError(f"{_where(file, section)} key {key!r}: expected one of {', '.join(map(repr, choices))}, got {v!r}")
    return v


def _check_direction(file: str | Path, section: str, v: object) -> int:
    if isinstance(v, bool) or v not in (1, -1) or not isinstance(v, int):
        raise ConfigError(f"{_where(file, section)} key 'direction': expected 1 or -1, got {v!r}")
    return int(v)


def _check_vector(file: str | Path, section: str, key: str, v: object, *, unit: bool) -> tuple[float, float, float]:
    if not isinstance(v, list) or len(v) != 3 or any(isinstance(x, bool) or not isinstance(x, (int, float)) for x in v):
        raise ConfigError(f"{_where(file, section)} key {key!r}: expected a list of 3 numbers, got {v!r}")
    a = np.array(v, dtype=float)
    if not np.all(np.isfinite(a)):
        raise ConfigError(f"{_where(file, section)} key {key!r}: expected finite numbers, got {v!r}")
    if unit:
        n = float(np.linalg.norm(a))
        if n < 1e-9:
            raise ConfigError(f"{_where(file, section)} key {key!r}: a direction must not be zero, got {v!r}")
        a = a / n
    return (float(a[0]), float(a[1]), float(a[2]))


def _check_keys(file: str | Path, section: str, table: object, allowed: tuple[str, ...], required: tuple[str, ...] = ()) -> dict:
    if not isinstance(table, dict):
        raise ConfigError(f"{_where(file, section)}: expected a table, got {_type_name(table)} {table!r}")
    for key in table:
        if key not in allowed:
            raise ConfigError(f"{_where(file, section)}: unknown key {key!r}; allowed keys: {', '.join(allowed)}")
    for key in required:
        if key not in table:
            raise ConfigError(f"{_where(file, section)}: missing key {key!r}")
    return table


# ---------------------------------------------------------------- MJCF
def _load_mjcf(mjcf: Path, toml_path: Path) -> mujoco.MjModel:
    if not mjcf.is_file():
        raise ConfigError(f"{toml_path}: [arm] key 'mjcf': file {mjcf} does not exist")
    try:
        return mujoco.MjModel.from_xml_path(str(mjcf))
    except ValueError as e:
        # MuJoCo's message spans lines ("XML parse error 14:" then the reason): keep it all, on one line
        reason = " ".join(str(e).split()) or "unknown error"
        raise ConfigError(f"{mjcf}: MuJoCo cannot load this MJCF: {reason}") from e


def _mjcf_limits(arm: ArmConfig) -> tuple[dict[str, float], dict[str, float]]:
    """The model's range of every servo joint [rad or m] (±inf where unlimited)."""
    ranges = _joint_ranges(str(arm.mjcf), arm.mjcf.stat().st_mtime_ns if arm.mjcf.exists() else 0, str(arm.path))
    return ({j.name: ranges[j.name][0] for j in arm.joints}, {j.name: ranges[j.name][1] for j in arm.joints})


@functools.lru_cache(maxsize=16)
def _joint_ranges(mjcf: str, mtime_ns: int, toml_path: str) -> Mapping[str, tuple[float, float]]:
    m = _load_mjcf(Path(mjcf), Path(toml_path))
    out = {}
    for k in range(m.njnt):
        lo, hi = (float(x) for x in m.jnt_range[k]) if m.jnt_limited[k] else (-math.inf, math.inf)
        out[m.joint(k).name] = (lo, hi)
    return MappingProxyType(out)


# ---------------------------------------------------------------- arm.toml
def _resolve_arm_path(name_or_path: str | Path) -> Path:
    p = Path(name_or_path)
    if isinstance(name_or_path, Path) or p.suffix == ".toml" or os.sep in str(name_or_path) or p.is_dir():
        p = p / "arm.toml" if p.is_dir() else p
        if not p.is_file():
            raise ConfigError(f"arm file {p} does not exist")
        return p
    try:
        return models.arm_dir(str(name_or_path)) / "arm.toml"
    except KeyError:
        known = ", ".join(models.available()) or "none"
        raise ConfigError(f"unknown arm {str(name_or_path)!r}; known arms: {known} (or give a path to an arm.toml)") from None


def load_arm(name_or_path: str | Path) -> ArmConfig:
    """Load and validate an arm: a shipped arm's name (``models.available()``) or a path
    to any ``arm.toml`` (or its folder). Raises ConfigError naming file, key and value."""
    path = _resolve_arm_path(name_or_path).resolve()
    data = _read_toml(path)

    for key in data:
        if key not in ("arm", "joint", "gripper"):
            raise ConfigError(f"{path}: unknown key {key!r}; allowed keys: arm, joint, gripper")
    if "arm" not in data:
        raise ConfigError(f"{path}: missing table [arm]")
    a = _check_keys(path, "[arm]", data["arm"], ARM_KEYS, ARM_REQUIRED)
    name = _check_str(path, "[arm]", "name", a["name"])
    mjcf = path.parent / _check_str(path, "[arm]", "mjcf", a["mjcf"])
    tip = _check_str(path, "[arm]", "tip", a["tip"])
    base = _check_str(path, "[arm]", "base", a.get("base", ""))
    vendor = _check_str(path, "[arm]", "vendor", a["vendor"], tuple(PROTOCOLS))
    protocol = _check_str(path, "[arm]", "protocol", a["protocol"], PROTOCOLS[vendor])
    baud = a["baud"]
    if isinstance(baud, bool) or not isinstance(baud, int) or baud not in BAUDS[vendor]:
        raise ConfigError(
            f"{path}: [arm] key 'baud': {baud!r} is not a {vendor} baud rate; one of {', '.join(map(str, BAUDS[vendor]))}"
        )
    ik_mode = _check_str(path, "[arm]", "ik_mode", a.get("ik_mode", "position"), IK_MODES)
    tool_axis = _check_vector(path, "[arm]", "tool_axis", a.get("tool_axis", [1.0, 0.0, 0.0]), unit=True)
    approach = _check_vector(path, "[arm]", "approach", a.get("approach", [0.0, 0.0, -1.0]), unit=True)
    home = _check_str(path, "[arm]", "home", a["home"])
    rest = _check_str(path, "[arm]", "rest", a["rest"])
    example = _check_vector(path, "[arm]", "example_target", a.get("example_target", [0.0, 0.0, 0.0]), unit=False)

    m = _load_mjcf(mjcf, path)
    if mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, tip) < 0 and mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, tip) < 0:
        raise ConfigError(f"{path}: [arm] key 'tip': no site or body {tip!r} in {mjcf.name}")
    if base and mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, base) < 0:
        raise ConfigError(f"{path}: [arm] key 'base': no body {base!r} in {mjcf.name}")
    for key, kf in (("home", home), ("rest", rest)):
        if mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_KEY, kf) < 0:
            known = ", ".join(m.key(k).name for k in range(m.nkey)) or "none"
            raise ConfigError(f"{path}: [arm] key {key!r}: no keyframe {kf!r} in {mjcf.name}; keyframes: {known}")

    raw_joints = data.get("joint")
    if not isinstance(raw_joints, list) or not raw_joints:
        raise ConfigError(f"{path}: needs at least one [[joint]] table (one per servo)")
    joints = tuple(_parse_joint(path, i, j, m, mjcf, vendor, protocol) for i, j in enumerate(raw_joints))
    seen_names: dict[str, int] = {}
    seen_ids: dict[int, str] = {}
    for j in joints:
        if j.name in seen_names:
            raise ConfigError(f"{path}: [[joint]] key 'name': joint {j.name!r} is listed twice")
        seen_names[j.name] = j.id
        if j.id in seen_ids:
            raise ConfigError(f"{path}: [[joint]] {j.name!r} key 'id': duplicate id {j.id} (also {seen_ids[j.id]!r})")
        seen_ids[j.id] = j.name

    arm = ArmConfig(
        name=name, path=path, mjcf=mjcf, tip=tip, base=base, vendor=vendor, protocol=protocol, baud=baud,  # type: ignore[arg-type]
        ik_mode=ik_mode, tool_axis=tool_axis, approach=approach, home=home, rest=rest,  # type: ignore[arg-type]
        example_target=example, joints=joints,
        gripper=_parse_gripper(path, data["gripper"], m, mjcf, joints, tip) if "gripper" in data else None,
    )
    arm.servo_specs()  # the nominal calibration must be usable as it stands
    return arm


def _parse_gripper(path: Path, raw: object, m: mujoco.MjModel, mjcf: Path, joints: tuple[JointConfig, ...],
                   tip: str) -> GripperConfig:
    sec = "[gripper]"
    g = _check_keys(path, sec, raw, GRIPPER_KEYS, GRIPPER_REQUIRED)
    joint = _check_str(path, sec, "joint", g["joint"])
    names = [j.name for j in joints]
    if joint not in names:
        raise ConfigError(f"{_where(path, sec)} key 'joint': {joint!r} is not a servo joint; joints: {', '.join(names)}")
    capsule = int(mujoco.mjtGeom.mjGEOM_CAPSULE)
    jaws = []
    for key in ("fixed_jaw", "moving_jaw"):
        name = _check_str(path, sec, key, g[key])
        gid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)
        if gid < 0:
            raise ConfigError(f"{_where(path, sec)} key {key!r}: no geom {name!r} in {mjcf.name}")
        if int(m.geom_type[gid]) != capsule:
            raise ConfigError(f"{_where(path, sec)} key {key!r}: geom {name!r} in {mjcf.name} is not a capsule (the jaw's shape)")
        jaws.append(gid)
    jid = m.joint(joint).id
    if int(m.geom_bodyid[jaws[1]]) != int(m.jnt_bodyid[jid]) or int(m.geom_bodyid[jaws[0]]) == int(m.jnt_bodyid[jid]):
        raise ConfigError(
            f"{_where(path, sec)}: the moving jaw {g['moving_jaw']!r} must be on the body {joint!r} turns, "
            f"the fixed jaw {g['fixed_jaw']!r} on another"
        )
    site = _check_str(path, sec, "grasp_site", g.get("grasp_site", tip))
    if mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, site) < 0:
        raise ConfigError(f"{_where(path, sec)} key 'grasp_site': no site {site!r} in {mjcf.name}")
    return GripperConfig(joint, g["fixed_jaw"], g["moving_jaw"], site)


def _parse_joint(path: Path, i: int, raw: object, m: mujoco.MjModel, mjcf: Path, vendor: str, protocol: str) -> JointConfig:
    sec = f"[[joint]] #{i + 1}"
    if isinstance(raw, dict) and isinstance(raw.get("name"), str):
        sec = f"[[joint]] {raw['name']!r}"
    j = _check_keys(path, sec, raw, JOINT_KEYS, JOINT_REQUIRED)
    name = _check_str(path, sec, "name", j["name"])
    jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)
    if jid < 0:
        known = ", ".join(m.joint(k).name for k in range(m.njnt))
        raise ConfigError(f"{_where(path, sec)} key 'name': no joint {name!r} in {mjcf.name}; joints there: {known}")
    kind = int(m.jnt_type[jid])
    hinge, slide = int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)
    if kind not in (hinge, slide):
        what = {int(mujoco.mjtJoint.mjJNT_BALL): "ball", int(mujoco.mjtJoint.mjJNT_FREE): "free"}.get(kind, "other")
        raise ConfigError(
            f"{_where(path, sec)} key 'name': {name!r} is a {what} joint in {mjcf.name}; "
            "servos drive hinge or slide joints only (leave it out: it is kinematic-only)"
        )
    sid = _check_int(path, sec, "id", j["id"], 0, 252)
    servo = _check_str(path, sec, "servo", j["servo"])
    try:
        spec = servo_model(servo)
    except ConfigError as e:
        raise ConfigError(f"{_where(path, sec)} key 'servo': {e}") from None
    if spec.vendor != vendor:
        raise ConfigError(f"{_where(path, sec)} key 'servo': {servo!r} is a {spec.vendor} servo, but the arm's vendor is {vendor!r}")
    if spec.protocol != protocol:
        raise ConfigError(
            f"{_where(path, sec)} key 'servo': {servo!r} speaks protocol {spec.protocol!r}, but the arm's protocol is {protocol!r}"
        )
    direction = _check_direction(path, sec, j["direction"])
    zero = _check_int(path, sec, "zero_ticks", j["zero_ticks"], 0, spec.positions - 1)

    mpt: float | None = None
    if kind == slide:
        if "metres_per_turn" not in j:
            raise ConfigError(f"{_where(path, sec)}: missing key 'metres_per_turn' ({name!r} is a slide joint: travel per servo turn [m])")
        mpt = _check_number(path, sec, "metres_per_turn", j["metres_per_turn"], positive=True)
    elif "metres_per_turn" in j:
        raise ConfigError(f"{_where(path, sec)} key 'metres_per_turn': {name!r} is a hinge joint; metres_per_turn is for slide joints only")

    limited = bool(m.jnt_limited[jid])
    mj_lo, mj_hi = (float(x) for x in m.jnt_range[jid]) if limited else (-math.inf, math.inf)
    lower = _check_number(path, sec, "lower", j["lower"]) if "lower" in j else mj_lo
    upper = _check_number(path, sec, "upper", j["upper"]) if "upper" in j else mj_hi
    if not (math.isfinite(lower) and math.isfinite(upper)):
        raise ConfigError(f"{_where(path, sec)}: joint {name!r} is unlimited in {mjcf.name}: give it a range there or set lower and upper")
    if not lower < upper:
        raise ConfigError(f"{_where(path, sec)}: needs lower < upper, got lower = {lower}, upper = {upper}")
    if lower < mj_lo - 1e-9 or upper > mj_hi + 1e-9:
        raise ConfigError(
            f"{_where(path, sec)}: limits [{lower}, {upper}] go beyond the range [{mj_lo:.6g}, {mj_hi:.6g}] of {name!r} in {mjcf.name}"
        )

    per_turn = 2.0 * math.pi if mpt is None else mpt  # joint units per servo turn
    v_default = VELOCITY_FRACTION * spec.no_load_speed * per_turn / (2.0 * math.pi)
    vmax = _check_number(path, sec, "max_velocity", j["max_velocity"], positive=True) if "max_velocity" in j else v_default
    amax = (
        _check_number(path, sec, "max_acceleration", j["max_acceleration"], positive=True)
        if "max_acceleration" in j
        else vmax / ACCELERATION_TIME
    )
    return JointConfig(name, sid, servo, direction, zero, lower, upper, vmax, amax, mpt)


# ---------------------------------------------------------------- user config
def user_config_path(arm_name: str) -> Path:
    """Where the user's file for ``arm_name`` is (or would be written):
    ``$ARMCTL_CONFIG``, else ``$XDG_CONFIG_HOME/armctl/<arm>.toml``, else ``~/.config/armctl/<arm>.toml``."""
    env = os.environ.get("ARMCTL_CONFIG")
    if env:
        return Path(env).expanduser()
    base = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    return Path(base).expanduser() / "armctl" / f"{arm_name}.toml"


def load_user_config(arm_name: str, path: str | Path | None = None, *, missing_ok: bool = False) -> UserConfig:
    """The user's calibration and settings for ``arm_name`` (from ``path`` or
    ``user_config_path``).

    A missing file at the default place gives an empty configuration; a file
    named by ``path`` or ``$ARMCTL_CONFIG`` that does not exist is a
    ConfigError, unless ``missing_ok`` (the caller is about to write it).
    """
    named = path is not None or bool(os.environ.get("ARMCTL_CONFIG"))
    p = Path(path).expanduser() if path is not None else user_config_path(arm_name)
    if not p.exists():
        if named and not missing_ok:
            given = "--config" if path is not None else "$ARMCTL_CONFIG"
            raise ConfigError(
                f"user config file {p} ({given}) does not exist: give an existing file, or run "
                "armctl calibrate to write it"
            )
        return UserConfig(Calibration(source=p), Settings(), p)
    data = _read_toml(p)
    for key in data:
        if key not in USER_KEYS:
            raise ConfigError(f"{p}: unknown key {key!r}; allowed keys: {', '.join(USER_KEYS)}")
    if "arm" in data:
        owner = _check_str(p, "top level", "arm", data["arm"])
        if owner != arm_name:
            raise ConfigError(f"{p}: key 'arm': this file is for arm {owner!r}, not {arm_name!r}")

    joints: dict[str, JointOverride] = {}
    cal = data.get("calibration", {})
    if not isinstance(cal, dict):
        raise ConfigError(f"{p}: key 'calibration': expected tables [calibration.<joint>], got {cal!r}")
    for joint, entry in cal.items():
        sec = f"[calibration.{joint}]"
        e = _check_keys(p, sec, entry, CALIBRATION_KEYS)
        joints[joint] = JointOverride(
            zero_ticks=_check_int(p, sec, "zero_ticks", e["zero_ticks"], 0, 65535) if "zero_ticks" in e else None,
            direction=_check_direction(p, sec, e["direction"]) if "direction" in e else None,
            lower=_check_number(p, sec, "lower", e["lower"]) if "lower" in e else None,
            upper=_check_number(p, sec, "upper", e["upper"]) if "upper" in e else None,
        )
    s = _check_keys(p, "[settings]", data.get("settings", {}), SETTINGS_KEYS)
    settings = Settings(
        port=_check_str(p, "[settings]", "port", s["port"]) if "port" in s else None,
        exit_policy=ExitPolicy(_check_str(p, "[settings]", "exit_policy", s["exit_policy"], EXIT_POLICIES)) if "exit_policy" in s else None,
        rate_hz=_check_number(p, "[settings]", "rate_hz", s["rate_hz"], positive=True) if "rate_hz" in s else None,
        speed=_check_number(p, "[settings]", "speed", s["speed"], positive=True) if "speed" in s else None,
        orientation_tolerance=_check_orientation_tolerance(p, s["orientation_tolerance_deg"])
        if "orientation_tolerance_deg" in s
        else None,
    )
    if settings.rate_hz is not None:
        _check_rate(p, settings.rate_hz)
    return UserConfig(Calibration(joints, source=p), settings, p, _read_poses(p, data.get("poses", {})))


def _read_poses(p: Path, raw: object) -> Mapping[str, Mapping[str, float]]:
    """The [poses.NAME] tables: simple-identifier names, joint -> finite number [rad or m]."""
    if not isinstance(raw, dict):
        raise ConfigError(f"{p}: key 'poses': expected tables [poses.<name>], got {_type_name(raw)} {raw!r}")
    poses: dict[str, Mapping[str, float]] = {}
    for name, table in raw.items():
        sec = f"[poses.{_toml_key(name)}]"
        if not POSE_NAME.match(name):
            raise ConfigError(f"{_where(p, sec)}: a pose name must be {POSE_NAME_RULE}")
        if not isinstance(table, dict):
            raise ConfigError(f"{_where(p, sec)}: expected a table of joint values, got {_type_name(table)} {table!r}")
        poses[name] = MappingProxyType({str(j): _check_number(p, sec, j, v) for j, v in table.items()})
    return MappingProxyType(poses)


def _read_toml(path: Path) -> dict[str, Any]:
    """A TOML file's tables; ConfigError naming the file when it cannot be read or is not UTF-8 TOML."""
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except OSError as e:
        raise ConfigError(f"cannot read {path}: {e.strerror or e}") from e
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {' '.join(str(e).split())}") from e
    except UnicodeDecodeError as e:  # tomllib decodes the whole file as UTF-8 first
        raise ConfigError(
            f"{path}: not a UTF-8 text file (byte 0x{e.object[e.start]:02x} at offset {e.start}): "
            "a TOML file must be UTF-8 text"
        ) from e


def _check_rate(file: str | Path, rate_hz: float) -> None:
    lo, hi = RATE_RANGE_HZ
    if not lo <= rate_hz <= hi:
        raise ConfigError(f"{_where(file, '[settings]')} key 'rate_hz': {rate_hz:g} Hz is outside {lo:g}..{hi:g} Hz")


def _check_orientation_tolerance(file: str | Path, v: object) -> float:
    """The [settings] orientation tolerance [deg] as [rad]: within (0, 180] deg."""
    deg = _check_number(file, "[settings]", "orientation_tolerance_deg", v, positive=True)
    if deg > 180.0:
        raise ConfigError(f"{_where(file, '[settings]')} key 'orientation_tolerance_deg': {deg:g} deg is more than 180 deg")
    return math.radians(deg)


def _settings_items(settings: Settings) -> list[tuple[str, object]]:
    """(key, value) of the settings that are set, as the file writes them (the tolerance in degrees)."""
    values = {
        "port": settings.port,
        "exit_policy": settings.exit_policy,
        "rate_hz": settings.rate_hz,
        "speed": settings.speed,
        "orientation_tolerance_deg": None
        if settings.orientation_tolerance is None
        else math.degrees(settings.orientation_tolerance),
    }
    return [(k, values[k]) for k in SETTINGS_KEYS if values[k] is not None]


_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")


def _toml_key(k: str) -> str:
    return k if _BARE_KEY.match(k) else json.dumps(k)


def _toml_value(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ConfigError(f"cannot write a non-finite number {v!r}")
        return repr(v)
    if isinstance(v, ExitPolicy):
        return json.dumps(v.value)
    return json.dumps(str(v))


def write_user_config(
    path: str | Path,
    arm_name: str,
    calibration: Calibration | Mapping[str, Any],
    settings: Settings | None = None,
    poses: Mapping[str, Mapping[str, float]] | None = None,
) -> Path:
    """Write a user file atomically (temporary file + rename; makes the folder). Returns the path.

    poses: name -> {joint: value [rad or m]}, written as [poses.NAME] tables."""
    p = Path(path).expanduser()
    cal = _coerce_calibration(calibration)
    lines = ["# armctl calibration, settings and poses (written by armctl)", f"arm = {_toml_value(arm_name)}", ""]
    for joint, o in cal.joints.items():
        lines.append(f"[calibration.{_toml_key(joint)}]")
        for key in CALIBRATION_KEYS:
            v = getattr(o, key)
            if v is not None:
                lines.append(f"{key} = {_toml_value(int(v) if key in ('zero_ticks', 'direction') else float(v))}")
        lines.append("")
    items = _settings_items(settings) if settings is not None else []
    if items:
        lines.append("[settings]")
        lines.extend(f"{key} = {_toml_value(v)}" for key, v in items)
        lines.append("")
    for name, values in (poses or {}).items():
        if not POSE_NAME.match(name):
            raise ConfigError(f"cannot write pose {name!r}: a pose name must be {POSE_NAME_RULE}")
        lines.append(f"[poses.{name}]")
        lines.extend(f"{_toml_key(j)} = {_toml_value(float(v))}" for j, v in values.items())
        lines.append("")
    text = "\n".join(lines)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=p.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, p)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    return p


def write_calibration(path: str | Path, arm_name: str, calibration: Calibration | Mapping[str, Any]) -> Path:
    """Write ``calibration`` for ``arm_name`` to ``path`` atomically, keeping the file's
    existing [settings] and [poses] (a file for another arm or an unreadable one is refused)."""
    p = Path(path).expanduser()
    old = load_user_config(arm_name, p, missing_ok=True) if p.exists() else None
    return write_user_config(p, arm_name, calibration, old.settings if old else None, old.poses if old else None)


def write_poses(path: str | Path, arm_name: str, poses: Mapping[str, Mapping[str, float]]) -> Path:
    """Write the saved ``poses`` for ``arm_name`` to ``path`` atomically (all of them: the file's
    [poses] become these), keeping its calibration and [settings]."""
    p = Path(path).expanduser()
    old = load_user_config(arm_name, p, missing_ok=True)
    return write_user_config(p, arm_name, old.calibration, old.settings, poses)
