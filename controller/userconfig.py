"""The user's configuration: calibration, settings and saved poses, one file per arm.

The user's own file is written by ``armctl calibrate`` (per-joint zero
offsets, directions and limits), ``armctl pose save`` and the settings; this
module finds it, reads and validates it with one-line messages that name the
file, the key and the value, and writes it back (``controller.tomlwrite``).
The arm it belongs to is described by its arm.toml (``controller.config``).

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
    real_time_factor = 1.0   # the simulation's sim time per wall time (no --port)
    orientation_tolerance_deg = 1.0   # how close an asked tip orientation must be [deg]
    [poses.over_cube]        # armctl pose save over_cube: every servo joint [rad] ([m] on a slide)
    shoulder_pan = 0.12
    gripper = 0.35

``zero_ticks`` is raw encoder data the drivers read and convert
(``drivers.calibration``); nothing here computes with it.
"""

from __future__ import annotations

import json
import math
import os
import re
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

from armctl.controller.tomlcheck import check_direction, check_int, check_keys, check_number, check_str, in_file, read_toml, type_name
from armctl.controller.tomlwrite import write_toml
from armctl.drivers.base import ExitPolicy
from armctl.models.errors import ConfigError

EXIT_POLICIES = tuple(p.value for p in ExitPolicy)

CALIBRATION_KEYS = ("zero_ticks", "direction", "lower", "upper")
SETTINGS_KEYS = ("port", "exit_policy", "rate_hz", "real_time_factor", "orientation_tolerance_deg")
SETTINGS_RENAMED = {"speed": "real_time_factor"}  # the simulation's speed (sim s per wall s), so named before
# The control loop's rate: below 10 Hz the goals step too coarsely to track a trajectory; above
# 1 kHz no serial bus answers a sync read in time (every tick would overrun).
RATE_RANGE_HZ = (10.0, 1000.0)
RATE_HZ_DEFAULT = 100.0
USER_KEYS = ("arm", "calibration", "settings", "poses")
# A saved pose's name: a simple identifier, so it is a bare TOML key and one word on a command line.
POSE_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
POSE_NAME_RULE = "a simple identifier: letters, digits and _, not starting with a digit"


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
    real_time_factor: the simulation's sim time per wall time; orientation_tolerance: how close an
    asked tip orientation must be reached [rad] (the file gives it in degrees)."""

    port: str | None = None
    exit_policy: ExitPolicy | None = None
    rate_hz: float | None = None
    real_time_factor: float | None = None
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



def coerce_calibration(calibration: Calibration | Mapping[str, Any] | None) -> Calibration:
    if calibration is None:
        return Calibration()
    if isinstance(calibration, Calibration):
        return calibration
    if isinstance(calibration, Mapping):
        return Calibration(calibration)
    raise ConfigError(f"calibration: expected a Calibration or a mapping joint -> overrides, got {calibration!r}")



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
    data = read_toml(p)
    for key in data:
        if key not in USER_KEYS:
            raise ConfigError(f"{p}: unknown key {key!r}; allowed keys: {', '.join(USER_KEYS)}")
    if "arm" in data:
        owner = check_str(p, "top level", "arm", data["arm"])
        if owner != arm_name:
            raise ConfigError(f"{p}: key 'arm': this file is for arm {owner!r}, not {arm_name!r}")

    joints: dict[str, JointOverride] = {}
    cal = data.get("calibration", {})
    if not isinstance(cal, dict):
        raise ConfigError(f"{p}: key 'calibration': expected tables [calibration.<joint>], got {cal!r}")
    for joint, entry in cal.items():
        sec = f"[calibration.{joint}]"
        e = check_keys(p, sec, entry, CALIBRATION_KEYS)
        joints[joint] = JointOverride(
            zero_ticks=check_int(p, sec, "zero_ticks", e["zero_ticks"], 0, 65535) if "zero_ticks" in e else None,
            direction=check_direction(p, sec, e["direction"]) if "direction" in e else None,
            lower=check_number(p, sec, "lower", e["lower"]) if "lower" in e else None,
            upper=check_number(p, sec, "upper", e["upper"]) if "upper" in e else None,
        )
    s = check_keys(p, "[settings]", data.get("settings", {}), SETTINGS_KEYS, renamed=SETTINGS_RENAMED)
    settings = Settings(
        port=check_str(p, "[settings]", "port", s["port"]) if "port" in s else None,
        exit_policy=ExitPolicy(check_str(p, "[settings]", "exit_policy", s["exit_policy"], EXIT_POLICIES)) if "exit_policy" in s else None,
        rate_hz=check_number(p, "[settings]", "rate_hz", s["rate_hz"], positive=True) if "rate_hz" in s else None,
        real_time_factor=check_number(p, "[settings]", "real_time_factor", s["real_time_factor"], positive=True)
        if "real_time_factor" in s else None,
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
        raise ConfigError(f"{p}: key 'poses': expected tables [poses.<name>], got {type_name(raw)} {raw!r}")
    poses: dict[str, Mapping[str, float]] = {}
    for name, table in raw.items():
        sec = f"[poses.{_toml_key(name)}]"
        if not POSE_NAME.match(name):
            raise ConfigError(f"{in_file(p, sec)}: a pose name must be {POSE_NAME_RULE}")
        if not isinstance(table, dict):
            raise ConfigError(f"{in_file(p, sec)}: expected a table of joint values, got {type_name(table)} {table!r}")
        poses[name] = MappingProxyType({str(j): check_number(p, sec, j, v) for j, v in table.items()})
    return MappingProxyType(poses)




def _check_rate(file: str | Path, rate_hz: float) -> None:
    lo, hi = RATE_RANGE_HZ
    if not lo <= rate_hz <= hi:
        raise ConfigError(f"{in_file(file, '[settings]')} key 'rate_hz': {rate_hz:g} Hz is outside {lo:g}..{hi:g} Hz")


def _check_orientation_tolerance(file: str | Path, v: object) -> float:
    """The [settings] orientation tolerance [deg] as [rad]: within (0, 180] deg."""
    deg = check_number(file, "[settings]", "orientation_tolerance_deg", v, positive=True)
    if deg > 180.0:
        raise ConfigError(f"{in_file(file, '[settings]')} key 'orientation_tolerance_deg': {deg:g} deg is more than 180 deg")
    return math.radians(deg)


def _settings_items(settings: Settings) -> list[tuple[str, object]]:
    """(key, value) of the settings that are set, as the file writes them (the tolerance in degrees)."""
    values = {
        "port": settings.port,
        "exit_policy": settings.exit_policy,
        "rate_hz": settings.rate_hz,
        "real_time_factor": settings.real_time_factor,
        "orientation_tolerance_deg": None
        if settings.orientation_tolerance is None
        else math.degrees(settings.orientation_tolerance),
    }
    return [(k, values[k]) for k in SETTINGS_KEYS if values[k] is not None]



def _toml_key(k: str) -> str:
    """A key as written in a message's table name ([poses.NAME]): bare where TOML allows it."""
    return k if re.match(r"^[A-Za-z0-9_-]+$", k) else json.dumps(k)


def write_user_config(
    path: str | Path,
    arm_name: str,
    calibration: Calibration | Mapping[str, Any],
    settings: Settings | None = None,
    poses: Mapping[str, Mapping[str, float]] | None = None,
) -> Path:
    """Write a user file atomically (temporary file + rename; makes the folder). Returns the path.

    poses: name -> {joint: value [rad or m]}, written as [poses.NAME] tables."""
    cal = coerce_calibration(calibration)
    data: dict[str, Any] = {"arm": str(arm_name)}
    tables: dict[str, Any] = {}
    for joint, o in cal.joints.items():
        entry = {}
        for key in CALIBRATION_KEYS:
            v = getattr(o, key)
            if v is not None:
                entry[key] = int(v) if key in ("zero_ticks", "direction") else float(v)
        tables[str(joint)] = entry
    if tables:
        data["calibration"] = tables
    items = _settings_items(settings) if settings is not None else []
    if items:
        data["settings"] = {key: v.value if isinstance(v, ExitPolicy) else v for key, v in items}
    if poses:
        for name in poses:
            if not POSE_NAME.match(name):
                raise ConfigError(f"cannot write pose {name!r}: a pose name must be {POSE_NAME_RULE}")
        data["poses"] = {name: {str(j): float(v) for j, v in values.items()} for name, values in poses.items()}
    return write_toml(path, data, header="armctl calibration, settings and poses (written by armctl)")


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
