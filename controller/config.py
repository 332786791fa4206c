"""Arm configuration: ``models/<arm>/arm.toml`` + the MJCF limits, validated.

An arm is described by its ``arm.toml`` (which servo drives which MJCF joint,
the bus, IK defaults; see models/README.md). This module validates what the
one reader (``armctl.models.armtoml``) returns, every key with one-line
messages that name the file, the key and the value, and hands the drivers
their ``ServoSpec`` records, with the user's calibration
(``controller.userconfig``) laid over arm.toml's nominal one. The servo
models' facts (resolution, speed, torque) come from the drivers' table
(``drivers.tables.servo_model``), and the records that turn raw ticks into
SI from ``drivers.calibration``.

Units: joint values in rad (hinges) or m (slides); velocities [rad/s] or
[m/s]; accelerations [rad/s^2] or [m/s^2]; torques [N·m]; ``zero_ticks`` is
raw encoder data, passed to the drivers as it is.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any, Literal

import mujoco
import numpy as np

from armctl import models
from armctl.controller.tomlcheck import (
    check_direction,
    check_int,
    check_keys,
    check_number,
    check_str,
    check_vector,
    in_file,
    read_toml,
)
from armctl.controller.userconfig import CALIBRATION_KEYS, Calibration, JointOverride, coerce_calibration
from armctl.drivers.base import ServoSpec
from armctl.drivers.calibration import for_servo
from armctl.models.errors import ConfigError
from armctl.drivers.tables import DYNAMIXEL_BAUD, FEETECH_BAUD, servo_model
from armctl.models import armtoml

IKMode = Literal["position", "axis", "pose"]
Vendor = Literal["feetech", "dynamixel"]

VELOCITY_FRACTION = 0.8  # default max velocity: this fraction of the no-load speed
ACCELERATION_TIME = 0.2  # [s] default max acceleration reaches max velocity in this time

PROTOCOLS: Mapping[str, tuple[str, ...]] = MappingProxyType({"feetech": ("sts", "scs"), "dynamixel": ("2.0",)})
# The rates the servos' Baud Rate register can hold (the drivers' table).
BAUDS: Mapping[str, tuple[int, ...]] = MappingProxyType(
    {"feetech": tuple(FEETECH_BAUD), "dynamixel": tuple(DYNAMIXEL_BAUD)}
)
IK_MODES = ("position", "axis", "pose")

ARM_KEYS = ("name", "mjcf", "tip", "base", "vendor", "protocol", "baud", "ik_mode", "tool_axis",
            "approach", "home", "rest", "example_target")
ARM_REQUIRED = ("name", "mjcf", "tip", "vendor", "protocol", "baud", "home", "rest")
JOINT_KEYS = ("name", "id", "servo", "direction", "zero_ticks", "lower", "upper", "max_velocity",
              "max_acceleration", "metres_per_turn")
JOINT_REQUIRED = ("name", "id", "servo", "direction", "zero_ticks")
GRIPPER_KEYS = ("joint", "fixed_jaw", "moving_jaw", "grasp_site")
GRIPPER_REQUIRED = ("joint", "fixed_jaw", "moving_jaw")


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
        cal = coerce_calibration(calibration)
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
            check_int(file, sec, "zero_ticks", zero, 0, servo_model(j.servo).positions - 1)
            check_direction(file, sec, direction)
            for key, v in (("lower", lower), ("upper", upper)):
                check_number(file, sec, key, v)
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

    def keyframe(self, name: str) -> np.ndarray:
        """The servo joints' values in an MJCF keyframe (e.g. ``home``, ``rest``), shape (n,)."""
        m = _load_mjcf(self.mjcf, self.path)
        kid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_KEY, name)
        if kid < 0:
            raise ConfigError(f"{self.mjcf}: no keyframe {name!r}")
        qpos = m.key_qpos[kid]
        return np.array([qpos[m.jnt_qposadr[m.joint(j.name).id]] for j in self.joints])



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
    try:
        return armtoml.locate(name_or_path)
    except FileNotFoundError as e:
        raise ConfigError(str(e)) from None
    except KeyError:
        known = ", ".join(models.available()) or "none"
        raise ConfigError(f"unknown arm {str(name_or_path)!r}; known arms: {known} (or give a path to an arm.toml)") from None


def load_arm(name_or_path: str | Path) -> ArmConfig:
    """Load and validate an arm: a shipped arm's name (``models.available()``) or a path
    to any ``arm.toml`` (or its folder). Raises ConfigError naming file, key and value."""
    path = _resolve_arm_path(name_or_path).resolve()
    data = read_toml(path)

    for key in data:
        if key not in ("arm", "joint", "gripper"):
            raise ConfigError(f"{path}: unknown key {key!r}; allowed keys: arm, joint, gripper")
    if "arm" not in data:
        raise ConfigError(f"{path}: missing table [arm]")
    a = check_keys(path, "[arm]", data["arm"], ARM_KEYS, ARM_REQUIRED)
    name = check_str(path, "[arm]", "name", a["name"])
    mjcf = path.parent / check_str(path, "[arm]", "mjcf", a["mjcf"])
    tip = check_str(path, "[arm]", "tip", a["tip"])
    base = check_str(path, "[arm]", "base", a.get("base", ""))
    vendor = check_str(path, "[arm]", "vendor", a["vendor"], tuple(PROTOCOLS))
    protocol = check_str(path, "[arm]", "protocol", a["protocol"], PROTOCOLS[vendor])
    baud = a["baud"]
    if isinstance(baud, bool) or not isinstance(baud, int) or baud not in BAUDS[vendor]:
        raise ConfigError(
            f"{path}: [arm] key 'baud': {baud!r} is not a {vendor} baud rate; one of {', '.join(map(str, BAUDS[vendor]))}"
        )
    ik_mode = check_str(path, "[arm]", "ik_mode", a.get("ik_mode", "position"), IK_MODES)
    tool_axis = check_vector(path, "[arm]", "tool_axis", a.get("tool_axis", [1.0, 0.0, 0.0]), unit=True)
    approach = check_vector(path, "[arm]", "approach", a.get("approach", [0.0, 0.0, -1.0]), unit=True)
    home = check_str(path, "[arm]", "home", a["home"])
    rest = check_str(path, "[arm]", "rest", a["rest"])
    example = check_vector(path, "[arm]", "example_target", a.get("example_target", [0.0, 0.0, 0.0]), unit=False)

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
    g = check_keys(path, sec, raw, GRIPPER_KEYS, GRIPPER_REQUIRED)
    joint = check_str(path, sec, "joint", g["joint"])
    names = [j.name for j in joints]
    if joint not in names:
        raise ConfigError(f"{in_file(path, sec)} key 'joint': {joint!r} is not a servo joint; joints: {', '.join(names)}")
    capsule = int(mujoco.mjtGeom.mjGEOM_CAPSULE)
    jaws = []
    for key in ("fixed_jaw", "moving_jaw"):
        name = check_str(path, sec, key, g[key])
        gid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)
        if gid < 0:
            raise ConfigError(f"{in_file(path, sec)} key {key!r}: no geom {name!r} in {mjcf.name}")
        if int(m.geom_type[gid]) != capsule:
            raise ConfigError(f"{in_file(path, sec)} key {key!r}: geom {name!r} in {mjcf.name} is not a capsule (the jaw's shape)")
        jaws.append(gid)
    jid = m.joint(joint).id
    if int(m.geom_bodyid[jaws[1]]) != int(m.jnt_bodyid[jid]) or int(m.geom_bodyid[jaws[0]]) == int(m.jnt_bodyid[jid]):
        raise ConfigError(
            f"{in_file(path, sec)}: the moving jaw {g['moving_jaw']!r} must be on the body {joint!r} turns, "
            f"the fixed jaw {g['fixed_jaw']!r} on another"
        )
    site = check_str(path, sec, "grasp_site", g.get("grasp_site", tip))
    if mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, site) < 0:
        raise ConfigError(f"{in_file(path, sec)} key 'grasp_site': no site {site!r} in {mjcf.name}")
    return GripperConfig(joint, g["fixed_jaw"], g["moving_jaw"], site)


def _parse_joint(path: Path, i: int, raw: object, m: mujoco.MjModel, mjcf: Path, vendor: str, protocol: str) -> JointConfig:
    sec = f"[[joint]] #{i + 1}"
    if isinstance(raw, dict) and isinstance(raw.get("name"), str):
        sec = f"[[joint]] {raw['name']!r}"
    j = check_keys(path, sec, raw, JOINT_KEYS, JOINT_REQUIRED)
    name = check_str(path, sec, "name", j["name"])
    jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)
    if jid < 0:
        known = ", ".join(m.joint(k).name for k in range(m.njnt))
        raise ConfigError(f"{in_file(path, sec)} key 'name': no joint {name!r} in {mjcf.name}; joints there: {known}")
    kind = int(m.jnt_type[jid])
    hinge, slide = int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)
    if kind not in (hinge, slide):
        what = {int(mujoco.mjtJoint.mjJNT_BALL): "ball", int(mujoco.mjtJoint.mjJNT_FREE): "free"}.get(kind, "other")
        raise ConfigError(
            f"{in_file(path, sec)} key 'name': {name!r} is a {what} joint in {mjcf.name}; "
            "servos drive hinge or slide joints only (leave it out: it is kinematic-only)"
        )
    sid = check_int(path, sec, "id", j["id"], 0, 252)
    servo = check_str(path, sec, "servo", j["servo"])
    try:
        spec = servo_model(servo)
    except ConfigError as e:
        raise ConfigError(f"{in_file(path, sec)} key 'servo': {e}") from None
    if spec.vendor != vendor:
        raise ConfigError(f"{in_file(path, sec)} key 'servo': {servo!r} is a {spec.vendor} servo, but the arm's vendor is {vendor!r}")
    if spec.protocol != protocol:
        raise ConfigError(
            f"{in_file(path, sec)} key 'servo': {servo!r} speaks protocol {spec.protocol!r}, but the arm's protocol is {protocol!r}"
        )
    direction = check_direction(path, sec, j["direction"])
    zero = check_int(path, sec, "zero_ticks", j["zero_ticks"], 0, spec.positions - 1)

    mpt: float | None = None
    if kind == slide:
        if "metres_per_turn" not in j:
            raise ConfigError(f"{in_file(path, sec)}: missing key 'metres_per_turn' ({name!r} is a slide joint: travel per servo turn [m])")
        mpt = check_number(path, sec, "metres_per_turn", j["metres_per_turn"], positive=True)
    elif "metres_per_turn" in j:
        raise ConfigError(f"{in_file(path, sec)} key 'metres_per_turn': {name!r} is a hinge joint; metres_per_turn is for slide joints only")

    limited = bool(m.jnt_limited[jid])
    mj_lo, mj_hi = (float(x) for x in m.jnt_range[jid]) if limited else (-math.inf, math.inf)
    lower = check_number(path, sec, "lower", j["lower"]) if "lower" in j else mj_lo
    upper = check_number(path, sec, "upper", j["upper"]) if "upper" in j else mj_hi
    if not (math.isfinite(lower) and math.isfinite(upper)):
        raise ConfigError(f"{in_file(path, sec)}: joint {name!r} is unlimited in {mjcf.name}: give it a range there or set lower and upper")
    if not lower < upper:
        raise ConfigError(f"{in_file(path, sec)}: needs lower < upper, got lower = {lower}, upper = {upper}")
    if lower < mj_lo - 1e-9 or upper > mj_hi + 1e-9:
        raise ConfigError(
            f"{in_file(path, sec)}: limits [{lower}, {upper}] go beyond the range [{mj_lo:.6g}, {mj_hi:.6g}] of {name!r} in {mjcf.name}"
        )

    per_turn = 2.0 * math.pi if mpt is None else mpt  # joint units per servo turn
    v_default = VELOCITY_FRACTION * spec.no_load_speed * per_turn / (2.0 * math.pi)
    vmax = check_number(path, sec, "max_velocity", j["max_velocity"], positive=True) if "max_velocity" in j else v_default
    amax = (
        check_number(path, sec, "max_acceleration", j["max_acceleration"], positive=True)
        if "max_acceleration" in j
        else vmax / ACCELERATION_TIME
    )
    return JointConfig(name, sid, servo, direction, zero, lower, upper, vmax, amax, mpt)

