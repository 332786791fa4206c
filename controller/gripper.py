"""The gripper: jaw angle <-> width from the MJCF jaws, and open / close / width commands on a bus.

Geometry (``JawGeometry``): arm.toml's ``[gripper]`` names the gripper joint, the two jaw capsules
and a grasp site between the jaws. The width at a jaw angle q [rad] is the gap between the two
capsules' surfaces at the grasp site's depth along the fixed jaw, measured perpendicular to it (to the
moving jaw's surface at that depth, or its nearest end): what a flat object held there measures
across. An object round in the jaws' plane (a peg, a ball) of radius r centred at that depth reads
r (1 + 1/cos a) for the angle a between the jaws, its diameter to within r (1/cos a - 1). The map is sampled once over the joint's range; "open" is the
widest angle, "closed" the angle where the jaws meet (or the closing limit if they never do).

Gripping (``grip``): the jaw's goal is ramped towards closed while the other joints hold their goals,
watching the servo's load; where the load reaches the grip torque (the jaws have stopped on
something, or on each other) the goal is held short of the jaw by grip torque / servo stiffness, so
the servo presses with that torque and no more (a P-only position servo pushes kp x error: the
STS3215 way, held well below the 80 % overload threshold Feetech's protection watches). Where the
bus has a current loop (Dynamixel current-based position mode, Operating Mode 5, as LeRobot runs the
Koch's gripper) its Goal Current bounds the torque as well, whatever the goal. The grip torque is at
most ``MAX_GRIP_FRACTION`` of stall, so the overload protection never latches from gripping.

Units: angles [rad], widths [m] (the CLI prints mm), forces [N], torques [N·m].
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import mujoco
import numpy as np

from armctl.controller.config import ArmConfig, GripperConfig
from armctl.drivers.base import ServoBus
from armctl.models.errors import ConfigError
from armctl.drivers.tables import servo_model

Action = Literal["open", "close", "width"]

MAX_GRIP_FRACTION = 0.5  # grip torque at most half the stall torque: below STS3215 (80 %) and XL330 (90 %) overload
DEFAULT_GRIP_FRACTION = 0.25  # the default --force, as a fraction of the gripper servo's stall torque
CONTACT_FRACTION = 0.8  # the jaw is on something once the load reaches this share of the grip torque
HOLDING_MARGIN = 0.002  # [m] a stop this much wider than "closed" holds an object; narrower: the jaws met
RATE_HZ = 50.0  # goal updates while the jaw moves
JAW_SPEED_FRACTION = 0.25  # of the gripper joint's velocity limit
SETTLE_TIMEOUT = 2.0  # [s] after the last goal, at most, for the jaw to come to rest
STILL_SPEED = 0.05  # [rad/s] a jaw slower than this has stopped
STILL_TICKS = 3  # consecutive reads (at RATE_HZ) that make "stopped"
_SAMPLES = 721


if TYPE_CHECKING:
    from armctl.controller.arm import Arm


@dataclass(frozen=True)
class JawGeometry:
    """The gripper's angle -> width map, from the MJCF jaws.

    angles: shape (k,) [rad], increasing, over the monotonic part of the map (closed .. open);
    widths: shape (k,) [m]; lever: distance from the gripper axis to the grasp point on the moving
    jaw [m] (a force there is lever x torque); closed / open: the angles [rad] where the jaws meet
    (or the closing limit) and where they are widest.
    """

    joint: str
    angles: np.ndarray
    widths: np.ndarray
    lever: float
    closed: float
    open: float

    def width(self, q: float) -> float:
        """The gap between the jaws at jaw angle ``q`` [rad] -> [m] (negative: pressed into each other)."""
        return float(np.interp(q, self.angles, self.widths, left=self.widths[0] + (q - self.angles[0]) * self._slope()))

    def angle(self, width: float) -> float:
        """The jaw angle [rad] for a gap of ``width`` [m]; ValueError outside 0 .. the widest."""
        lo, hi = float(self.widths[0]), float(self.widths[-1])
        if not (math.isfinite(width) and max(lo, 0.0) <= width <= hi + 1e-9):
            raise ValueError(f"a gripper width must be within {max(lo, 0.0) * 1000:.1f}..{hi * 1000:.1f} mm, got {width * 1000:g} mm")
        return float(np.interp(width, self.widths, self.angles))

    def _slope(self) -> float:
        return float((self.widths[1] - self.widths[0]) / (self.angles[1] - self.angles[0]))


def jaw_geometry(config: ArmConfig, lower: float | None = None, upper: float | None = None) -> JawGeometry:
    """The jaws' map over the gripper joint's range [lower, upper] [rad] (default: arm.toml's)."""
    g = _gripper_config(config)
    joint = config.joint(g.joint)
    lo = joint.lower if lower is None else lower
    hi = joint.upper if upper is None else upper
    m = mujoco.MjModel.from_xml_path(str(config.mjcf))
    d = mujoco.MjData(m)
    adr = int(m.jnt_qposadr[m.joint(g.joint).id])
    fixed, moving, site = m.geom(g.fixed_jaw).id, m.geom(g.moving_jaw).id, m.site(g.grasp_site).id
    jid = m.joint(g.joint).id
    qs = np.linspace(lo, hi, _SAMPLES)
    widths = np.empty_like(qs)
    levers = np.empty_like(qs)
    for k, q in enumerate(qs):
        d.qpos[:] = m.qpos0
        d.qpos[adr] = q
        mujoco.mj_kinematics(m, d)
        f0, f1, rf = _segment(m, d, fixed)
        m0, m1, rm = _segment(m, d, moving)
        u = (f1 - f0) / np.linalg.norm(f1 - f0)  # along the fixed jaw
        depth = float(np.dot(d.site_xpos[site] - f0, u))
        p_f = f0 + np.clip(depth, 0.0, float(np.linalg.norm(f1 - f0))) * u
        t0, t1 = float(np.dot(m0 - f0, u)), float(np.dot(m1 - f0, u))
        if min(t0, t1) <= depth <= max(t0, t1) and abs(t1 - t0) > 1e-12:
            p_m = m0 + (depth - t0) / (t1 - t0) * (m1 - m0)
            # the moving jaw's surface lies rm from its axis, rm / cos(a) across the fixed jaw for a jaw at a to it
            cos_a = abs(float(np.dot(m1 - m0, u))) / float(np.linalg.norm(m1 - m0))
            rm_across = rm / max(cos_a, 0.2)
        else:  # the moving jaw does not reach that depth: its nearest end (a hemisphere)
            p_m = m0 if abs(t0 - depth) < abs(t1 - depth) else m1
            rm_across = rm
        gap = p_m - p_f
        gap -= np.dot(gap, u) * u
        side = 1.0 if np.dot(gap, d.site_xpos[site] - p_f) >= 0 else -1.0  # -1: crossed over the fixed jaw
        widths[k] = side * float(np.linalg.norm(gap)) - rf - rm_across
        axis_point, axis = d.xanchor[jid], d.xaxis[jid]
        r = p_m - axis_point
        levers[k] = float(np.linalg.norm(r - np.dot(r, axis) * axis))
    widest = int(np.argmax(widths))
    # the monotonic part from the narrowest angle up to the widest one
    start = int(np.argmin(widths[: widest + 1]))
    a, w = qs[start : widest + 1], widths[start : widest + 1]
    keep = np.concatenate([[True], np.diff(w) > 0])
    a, w = a[keep], w[keep]
    if len(a) < 2:
        raise ConfigError(f"{config.path}: [gripper] the jaws {g.fixed_jaw!r} / {g.moving_jaw!r} do not open as "
                          f"{g.joint!r} grows (armctl closes a gripper towards its lower limit)")
    closed = float(np.interp(0.0, w, a)) if w[0] < 0.0 < w[-1] else float(a[0])
    return JawGeometry(g.joint, a, w, float(np.median(levers)), closed, float(a[-1]))


def _segment(m: mujoco.MjModel, d: mujoco.MjData, g: int) -> tuple[np.ndarray, np.ndarray, float]:
    """A capsule's axis end points (world) [m] and radius [m]."""
    c = d.geom_xpos[g]
    z = d.geom_xmat[g].reshape(3, 3)[:, 2]
    half = float(m.geom_size[g][1])
    return c - half * z, c + half * z, float(m.geom_size[g][0])


def arm_geometry(arm: "Arm") -> JawGeometry:
    """The arm's jaw geometry within its gripper joint's calibrated range (ConfigError without a [gripper])."""
    g = arm.config.gripper
    if g is None:
        raise ConfigError(f"{arm.config.path}: the {arm.config.name} has no [gripper] table (joint, fixed_jaw, moving_jaw)")
    k = list(arm.joint_names).index(g.joint)
    return jaw_geometry(arm.config, float(arm.lower[k]), float(arm.upper[k]))


def parse_action(word: str | float) -> tuple[Action, float | None]:
    """``open``, ``close`` or a width in mm -> (action, width [m] or None)."""
    if word in ("open", "close"):
        return word, None  # type: ignore[return-value]
    try:
        mm = float(word)
    except ValueError:
        raise ValueError(f"grip takes open, close or a width in mm, got {word!r}") from None
    return "width", mm / 1000.0


def _gripper_config(config: ArmConfig) -> GripperConfig:
    if config.gripper is None:
        raise ConfigError(f"{config.path}: the {config.name} has no [gripper] table (joint, fixed_jaw, moving_jaw)")
    return config.gripper


# ------------------------------------------------------------------ on a bus
@dataclass(frozen=True)
class GripResult:
    """What a grip command ended with, measured on the bus.

    angle [rad] and width [m] of the jaws at the end; holding: the jaws stopped on an object (then
    width is its width); force: the grip force asked [N] (close and widths only); torque_fraction:
    that force as a fraction of the servo's stall torque; load: the servo's load at the end, a signed
    fraction of its maximum torque (None where the bus does not report it); current_limited: the
    servo's own current loop bounded the force too.
    """

    action: Action
    angle: float
    width: float
    holding: bool
    force: float
    torque_fraction: float
    load: float | None
    current_limited: bool


def grip_fraction(config: ArmConfig, geometry: JawGeometry, force: float | None) -> float:
    """The grip torque as a fraction of the gripper servo's stall torque, for ``force`` [N] (None: the default)."""
    stall = servo_model(config.joint(geometry.joint).servo).stall_torque
    if force is None:
        return DEFAULT_GRIP_FRACTION
    most = MAX_GRIP_FRACTION * stall / geometry.lever
    if not (math.isfinite(force) and 0.0 < force <= most + 1e-9):
        raise ValueError(f"--force must be within 0..{most:.1f} N for the {config.name}'s gripper "
                         f"(half its servo's stall torque at the jaw), got {force:g} N")
    return force * geometry.lever / stall


def press_angle(config: ArmConfig, geometry: JawGeometry, fraction: float) -> float:
    """How far [rad] the gripper's goal is held beyond the jaw to grip with ``fraction`` of its servo's stall
    torque (the servo's position loop: torque = stiffness x error)."""
    servo = config.joint(geometry.joint).servo
    model = servo_model(servo)
    return fraction * model.stall_torque / model.stiffness


def grip(bus: ServoBus, config: ArmConfig, geometry: JawGeometry, action: Action, *, width: float | None = None,
         force: float | None = None) -> GripResult:
    """Open, close, or go to ``width`` [m]; the bus is open, its torque is switched on (the arm held where it is).

    Returns what the jaws ended at, measured. Raises ValueError for a width or force out of range
    (before anything moves), and what the bus raises for a fault.
    """
    frac = grip_fraction(config, geometry, force)
    i = list(bus.joint_names).index(geometry.joint)
    lo, hi = float(bus.lower[i]), float(bus.upper[i])
    if action == "open":
        target = min(geometry.open, hi)
    elif action == "close":
        target = lo
    else:
        assert width is not None
        target = float(np.clip(geometry.angle(width), lo, hi))
    stall = servo_model(config.joint(geometry.joint).servo).stall_torque
    press = press_angle(config, geometry, frac)  # [rad] the goal held beyond the jaw for the grip torque

    bus.torque(True)
    current_limited = bus.set_current_limit(i, frac)
    held = bus.held_goals()
    goals = bus.read_positions() if held is None or not np.all(np.isfinite(held)) else np.array(held, dtype=float)
    goals = np.clip(goals, bus.lower, bus.upper)  # a held goal may read a tick outside (torque on clips the same)
    state = bus.read_state()
    q = float(state.positions[i])
    closing = target < q
    step = JAW_SPEED_FRACTION * float(config.joint(geometry.joint).max_velocity) / RATE_HZ
    goal = q
    stopped = False
    still = 0
    deadline = time.monotonic() + SETTLE_TIMEOUT
    # closing stops where the load says the jaw has stopped on something; opening and widths are
    # bounded by the current loop (where there is one) and by the servo's own torque limit
    while True:
        goal = max(goal - step, target) if closing else min(goal + step, target)
        goals[i] = goal
        bus.write_goals(goals)
        time.sleep(1.0 / RATE_HZ)
        state = bus.read_state()
        q = float(state.positions[i])
        if not closing:
            if goal == target:
                break
            continue
        load = None if state.loads is None else float(state.loads[i])
        qd = None if state.velocities is None else float(state.velocities[i])
        pressing = abs(load) >= CONTACT_FRACTION * frac if load is not None else q - goal > 2.0 * press
        resting = qd is None or abs(qd) < STILL_SPEED
        still = still + 1 if resting and (pressing or goal == target) else 0
        if still >= STILL_TICKS or (goal == target and time.monotonic() > deadline):
            stopped = pressing
            break
        if goal != target:
            deadline = time.monotonic() + SETTLE_TIMEOUT
    if stopped:
        goals[i] = float(np.clip(q - press, lo, hi))
        bus.write_goals(goals)
    _settle(bus, i)
    bus.end_stream()
    state = bus.read_state()
    q = float(state.positions[i])
    w = max(geometry.width(q), 0.0)  # past the jaws' meeting angle the gap is nil (the model's pads only press in)
    holding = stopped and w > geometry.width(geometry.closed) + HOLDING_MARGIN
    load = None if state.loads is None else float(state.loads[i])
    return GripResult(action, q, w, holding, frac * stall / geometry.lever, frac, load, current_limited)


def _settle(bus: ServoBus, i: int) -> None:
    """Wait (at most SETTLE_TIMEOUT) until joint i has been still for STILL_TICKS reads."""
    deadline = time.monotonic() + SETTLE_TIMEOUT
    still = 0
    while still < STILL_TICKS and time.monotonic() < deadline:
        time.sleep(1.0 / RATE_HZ)
        v = bus.read_state().velocities
        still = still + 1 if v is None or abs(float(v[i])) < STILL_SPEED else 0
