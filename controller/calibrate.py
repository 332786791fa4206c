"""Interactive calibration: the zero pose, the joints' directions and ranges, by hand.

The user puts the (limp) arm in its model's zero pose and presses Enter; the
raw servo positions there are each joint's ``zero_ticks``. Optionally the user
then moves each joint a little in its positive direction (``direction``) and
each joint through its range of motion (``lower``/``upper``, clipped to the
MJCF range). Nothing here talks to a bus directly: the caller hands in a
function that reads raw Present Position ticks (bus order) and functions to
talk to the user, so the procedure runs the same against a real arm, the
virtual bus or a test's fake.

Units: angles [rad] (a slide joint's "angle" is a displacement [m]). The raw
positions [ticks] read here are the data a calibration is made of (the zero
pose's ticks become ``zero_ticks`` in the user's file), so this step sees
them; every conversion of them to an angle goes through
``drivers.calibration`` (a provisional record around the zero pose), none is
computed here.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import mujoco
import numpy as np

from armctl.controller.config import ArmConfig
from armctl.controller.userconfig import Calibration, JointOverride
from armctl.drivers.calibration import around_zero, in_one_turn
from armctl.models.errors import ArmError, ConfigError

# What the zero pose looks like, for the shipped arms (models/README.md); other
# arms get the automatic description from their MJCF only.
ZERO_POSES: Mapping[str, str] = {
    "so101": (
        "upper arm vertical, forearm horizontal pointing forward, wrist straight (the gripper in line "
        "with the forearm, pointing forward), wrist roll centred with the fixed jaw at the bottom, gripper closed"
    ),
    "koch": (
        "upper arm vertical, forearm horizontal pointing forward, gripper pointing straight down, "
        "wrist roll centred, gripper closed"
    ),
}

DIRECTION_TRIES = 3  # attempts at a joint's direction step before the calibration gives up
MIN_DIRECTION_MOVE = math.radians(5.0)  # a direction step must move the joint at least this much [rad]
MIN_RANGE = math.radians(10.0)  # a range narrower than this is taken as "not moved" [rad]
_WORDS = {(0, 1): "forward (+x)", (0, -1): "back (-x)", (1, 1): "left (+y)", (1, -1): "right (-y)",
          (2, 1): "up (+z)", (2, -1): "down (-z)"}
_SEEN_FROM = {(0, 1): "the front (+x)", (0, -1): "behind (-x)", (1, 1): "the left (+y)", (1, -1): "the right (-y)",
              (2, 1): "above", (2, -1): "below"}


class CalibrationAborted(ArmError):
    """The user ended the calibration (end of input or Ctrl-C); nothing was written."""


@dataclass(frozen=True)
class JointResult:
    """One joint's calibration: zero_ticks [ticks], direction (+1/-1), lower/upper [rad] (None: the
    arm.toml / MJCF range), where the direction came from, and a note for the user (or "")."""

    name: str
    zero_ticks: int
    direction: int
    lower: float | None
    upper: float | None
    direction_source: str
    note: str = ""


# ----------------------------------------------------------- descriptions
def _dominant(v: np.ndarray) -> tuple[int, int]:
    k = int(np.argmax(np.abs(v)))
    return k, 1 if v[k] >= 0 else -1


def _model_at_zero(config: ArmConfig) -> tuple[mujoco.MjModel, mujoco.MjData]:
    m = mujoco.MjModel.from_xml_path(str(config.mjcf))
    d = mujoco.MjData(m)
    for j in config.joint_names:  # every servo joint at 0, anything else at the model's qpos0
        d.qpos[m.jnt_qposadr[m.joint(j).id]] = 0.0
    mujoco.mj_kinematics(m, d)
    return m, d


def _tip_position(m: mujoco.MjModel, d: mujoco.MjData, tip: str) -> tuple[np.ndarray, int]:
    sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, tip)
    if sid >= 0:
        return d.site_xpos[sid].copy(), int(m.site_bodyid[sid])
    bid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, tip)
    return d.xpos[bid].copy(), bid


def _is_ancestor(m: mujoco.MjModel, ancestor: int, body: int) -> bool:
    while body > 0:
        if body == ancestor:
            return True
        body = int(m.body_parentid[body])
    return ancestor == 0


def describe_zero_pose(config: ArmConfig) -> list[str]:
    """Lines describing the zero pose (all servo joints at 0): the shipped arms' own words, then
    which way each link points, from the MJCF (x forward, y left, z up)."""
    lines = []
    if config.name in ZERO_POSES:
        lines.append(ZERO_POSES[config.name])
    m, d = _model_at_zero(config)
    tip, _ = _tip_position(m, d, config.tip)
    anchors = [(j, d.xanchor[m.joint(j).id].copy()) for j in config.joint_names]
    points = [p for _, p in anchors] + [tip]
    names = [j for j, _ in anchors] + [config.tip]
    for k in range(len(anchors)):
        seg = points[k + 1] - points[k]
        if float(np.linalg.norm(seg)) < 0.02:  # offsets inside a joint's bracket say nothing
            continue
        lines.append(f"{names[k]} to {names[k + 1]}: points {_WORDS[_dominant(seg)]}, {np.linalg.norm(seg) * 100:.0f} cm")
    return lines


def positive_direction_hint(config: ArmConfig, joint: str) -> str:
    """How joint ``joint`` moves when its angle increases from the zero pose, in words."""
    m, d = _model_at_zero(config)
    jid = m.joint(joint).id
    axis, anchor = d.xaxis[jid].copy(), d.xanchor[jid].copy()
    body = int(m.jnt_bodyid[jid])
    tip, tip_body = _tip_position(m, d, config.tip)
    moving, what = (tip, "the tip") if _is_ancestor(m, body, tip_body) else (d.xipos[body].copy(), f"the {m.body(body).name}")
    lo, hi = (float(x) for x in m.jnt_range[jid])
    if int(m.jnt_type[jid]) == int(mujoco.mjtJoint.mjJNT_SLIDE):
        text = f"slide it {_WORDS[_dominant(axis)]}"
    else:
        text = f"turn it counter-clockwise as seen from {_SEEN_FROM[_dominant(axis)]}"
        v = np.cross(axis, moving - anchor)
        if float(np.linalg.norm(v)) > 1e-4:
            order = np.argsort(-np.abs(v))
            words = [_WORDS[(int(k), 1 if v[k] >= 0 else -1)].split(" ")[0] for k in order[:2] if abs(v[k]) > 0.35 * np.max(np.abs(v))]
            text += f" ({what} moves {' and '.join(words)})"
    if m.jnt_limited[jid] and hi > 0 and hi > 3.0 * abs(lo):
        text += "; most of its range is on this side"
    return text


# ----------------------------------------------------------- the procedure
@dataclass(frozen=True)
class _Joint:
    name: str
    servo: str  # model key of the drivers' table
    metres_per_turn: float | None  # a slide's travel per servo turn [m]; None on a hinge
    mj_lower: float
    mj_upper: float
    nominal_direction: int

    @property
    def per_turn(self) -> float:
        """Joint travel per servo turn [rad or m]."""
        return 2.0 * math.pi if self.metres_per_turn is None else self.metres_per_turn


def _joints(config: ArmConfig) -> list[_Joint]:
    m = mujoco.MjModel.from_xml_path(str(config.mjcf))
    out = []
    for j in config.joints:
        jid = m.joint(j.name).id
        lo, hi = (float(x) for x in m.jnt_range[jid]) if m.jnt_limited[jid] else (j.lower, j.upper)
        out.append(_Joint(j.name, j.servo, j.metres_per_turn, lo, hi, j.direction))
    return out


def _angle(j: _Joint, ticks: int, zero: int, direction: int) -> float:
    """Raw ticks -> joint angle, the one-turn wrap resolved towards 0 (the zero pose)."""
    return around_zero(j.servo, int(zero), direction, j.metres_per_turn).ticks_to_rad(int(ticks))


class _Sampler:
    """Reads raw positions in the background (every ``period`` [s]) and keeps each joint's extremes."""

    def __init__(self, read: Callable[[], np.ndarray], joints: list[_Joint], zero: np.ndarray,
                 directions: np.ndarray, period: float) -> None:
        self.read, self.joints, self.period = read, joints, period
        self.cals = [around_zero(j.servo, int(z), int(s), j.metres_per_turn) for j, z, s in zip(joints, zero, directions)]
        self.lo = np.full(len(joints), np.inf)
        self.hi = np.full(len(joints), -np.inf)
        self.error: BaseException | None = None
        self.samples = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="calibrate-ranges", daemon=True)

    def _run(self) -> None:
        failures = 0
        while not self._stop.is_set():
            try:
                ticks = self.read()
                failures = 0
            except ArmError as e:  # a lost reply costs one sample; a bus that stays silent ends it
                failures += 1
                if failures >= 5:
                    self.error = e
                    return
                self._stop.wait(self.period)
                continue
            q = np.array([c.ticks_to_rad(int(t)) for c, t in zip(self.cals, ticks)])
            self.lo, self.hi = np.minimum(self.lo, q), np.maximum(self.hi, q)
            self.samples += 1
            self._stop.wait(self.period)

    def __enter__(self) -> "_Sampler":
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)


def run(
    config: ArmConfig,
    read_raw: Callable[[], np.ndarray],
    *,
    ask: Callable[[str], None],
    say: Callable[[str], None],
    ranges: bool = True,
    directions: bool = False,
    sample_period: float = 0.02,
) -> list[JointResult]:
    """The calibration procedure; returns one result per servo joint (bus order).

    read_raw(): raw Present Position of every servo [ticks], bus order (torque
    must already be off). ask(text): show text and wait for Enter (raise
    CalibrationAborted to stop). say(text): show a line.
    """
    joints = _joints(config)
    n = len(joints)
    say(f"Put the {config.name} in its zero pose (every joint at 0):")
    for line in describe_zero_pose(config):
        say(f"  {line}")
    ask("Hold it there, then press Enter.")
    zero = np.array([in_one_turn(j.servo, t) for j, t in zip(joints, read_raw())], dtype=np.int64)
    dirs = np.array([j.nominal_direction for j in joints], dtype=int)
    source = ["arm.toml"] * n
    if directions:
        for i, j in enumerate(joints):
            for attempt in range(1, DIRECTION_TRIES + 1):
                before = np.asarray(read_raw(), dtype=np.int64)
                ask(f"Move {j.name} by 10-30 degrees in its positive direction: "
                    f"{positive_direction_hint(config, j.name)}. Then press Enter.")
                after = np.asarray(read_raw(), dtype=np.int64)
                delta = _angle(j, int(after[i]), int(before[i]), 1)
                if abs(delta) >= MIN_DIRECTION_MOVE * (j.per_turn / (2.0 * math.pi)):
                    dirs[i] = 1 if delta > 0 else -1
                    source[i] = "measured"
                    break
                if attempt < DIRECTION_TRIES:
                    say(f"  {j.name} moved only {math.degrees(delta):+.1f} degrees; move it further "
                        f"(try {attempt + 1} of {DIRECTION_TRIES}).")
            else:
                raise CalibrationAborted(
                    f"{j.name} moved only {math.degrees(delta):+.1f} degrees in each of {DIRECTION_TRIES} tries "
                    f"(at least {math.degrees(MIN_DIRECTION_MOVE):.0f} needed); its direction is unknown: "
                    "nothing was written")
    lower: list[float | None] = [None] * n
    upper: list[float | None] = [None] * n
    notes = [""] * n
    if ranges:
        say("Now move every joint slowly through its whole range of motion, one after the other, to both ends.")
        with _Sampler(read_raw, joints, zero, dirs, sample_period) as sampler:
            ask("When every joint has been to both of its ends, press Enter.")
        if sampler.error is not None:
            raise sampler.error
        if sampler.samples == 0:
            raise CalibrationAborted("no position was read while the joints moved; try again")
        for i, j in enumerate(joints):
            lo, hi = max(float(sampler.lo[i]), j.mj_lower), min(float(sampler.hi[i]), j.mj_upper)
            span = MIN_RANGE * (j.per_turn / (2.0 * math.pi))
            if hi - lo < span:
                notes[i] = "hardly moved: the model's range is kept"
            else:
                lower[i], upper[i] = lo, hi
                if sampler.lo[i] < j.mj_lower - 0.02 or sampler.hi[i] > j.mj_upper + 0.02:
                    notes[i] = "moved beyond the model's range: clipped to it (check the zero pose)"
    return [
        JointResult(j.name, int(zero[i]), int(dirs[i]), lower[i], upper[i], source[i], notes[i])
        for i, j in enumerate(joints)
    ]


def to_calibration(results: list[JointResult]) -> Calibration:
    """The results as the user config's calibration (None limits stay the model's)."""
    return Calibration(
        {r.name: JointOverride(zero_ticks=r.zero_ticks, direction=r.direction, lower=r.lower, upper=r.upper) for r in results}
    )


def _wraps(config: ArmConfig, name: str, override: JointOverride) -> bool:
    """True if this one joint's calibration puts its range across the encoder's wrap."""
    try:
        config.servo_specs(Calibration({name: override}))
    except ConfigError as e:
        return "wrap" in str(e)
    return False


def _flipped(o: JointOverride, nominal: int) -> JointOverride:
    """The same joint turned the other way: direction negated, the measured range mirrored."""
    direction = -(o.direction if o.direction is not None else nominal)
    lower = None if o.upper is None else -o.upper
    upper = None if o.lower is None else -o.lower
    return JointOverride(zero_ticks=o.zero_ticks, direction=direction, lower=lower, upper=upper)


def check(config: ArmConfig, calibration: Calibration, results: list[JointResult] | None = None) -> None:
    """Raise ConfigError (with what to do) if the calibration is unusable, e.g. a range across the encoder wrap.

    results: the calibration's per-joint results; a joint whose direction was
    not measured (taken from arm.toml) and whose range fits the encoder once
    turned the other way is a servo mounted the other way round: the advice
    is ``armctl calibrate --directions``, not re-mounting its horn.
    """
    try:
        config.servo_specs(calibration)
    except ConfigError as e:
        if "wrap" not in str(e):
            raise
        first = str(e).splitlines()[0]
        measured = {r.name for r in results or () if r.direction_source == "measured"}
        nominal = {j.name: j.direction for j in config.joints}
        reversed_ = [
            name for name, o in calibration.joints.items()
            if name not in measured and _wraps(config, name, o) and not _wraps(config, name, _flipped(o, nominal[name]))
        ]
        if reversed_:
            raise ConfigError(
                f"{first}; {', '.join(reversed_)} turns the other way from arm.toml's direction (its servo is "
                "mounted the other way round): calibrate again with `armctl calibrate --directions` to measure "
                "each joint's direction"
            ) from e
        raise ConfigError(
            f"{first}; the servo's horn is mounted so that the joint's range crosses the "
            "encoder's wrap: re-mount the horn about half a turn round, or calibrate with --no-ranges "
            "and narrower limits"
        ) from e
