"""Leader-arm teleoperation: a leader arm moved by hand drives the follower (``armctl teleop``).

::

    report = teleop(leader, leader_bus, follower, follower_bus, rate_hz=100.0, stop_event=stop)

The leader's servos are read with their torque off, at the loop's rate, in a thread of their own
(``follow._Inbox``: the newest reading wins). Each reading becomes the follower's next goal:

- **same model** (the leader's arm.toml names the follower's joints): joint mirroring, each joint's
  angle in SI through each arm's own calibration, clipped into the follower's limits;
- **different models**: the leader's tip by forward kinematics, in the leader's base frame, is the
  follower's target in its own base frame (the same point relative to each base, and the tool axis
  pointing the same way), reached by the follower's IK warm-started from its commanded pose (a pose
  it cannot reach is held at the closest reachable point, as ``armctl follow`` holds one) -- so a
  Koch leader drives an SO-101 follower.

The follower's goals go through the streaming layer (``controller.follow.Follower``: time-optimal,
jerk-limited re-planning within each joint's limits, the goal checked for collisions and holding
torque) and the control loop's checks (``loop.run_online``). The gripper follows the leader's jaw
width (both arms with a ``[gripper]``), closing with a bounded force: the follower's jaw goal never
leads its measured angle by more than the press that gives ``armctl grip``'s default grip force, so a
jaw that stops on an object holds it instead of stalling its servo.

Units: [rad], [m]; frames: each arm's base frame (the world frame of its MJCF).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np

from armctl.controller import gripper, loop
from armctl.controller.arm import Arm, RefusedError
from armctl.controller.target import Target
from armctl.controller.follow import FollowReport, Follower, Held, _Inbox
from armctl.controller.loop_types import Cycle
from armctl.drivers.base import ServoBus


@dataclass(frozen=True)
class LeaderTarget(Target):
    """The follower's target from one reading of the leader, with the leader's joints (its bus order [rad])
    for mirroring and the gripper."""

    leader_q: np.ndarray | None = None


MIRROR_MATCH = 1e-4  # [m] the same model: the tips this close at every pose sampled (MIRROR_SAMPLES of them)
MIRROR_SAMPLES = 5


def mirrored(leader: Arm, follower: Arm) -> bool:
    """Whether the follower mirrors the leader joint for joint: the same joints (by name), and the same
    kinematics -- the two tips agree at poses sampled inside both arms' limits (the SO-101 and the Koch
    name their joints alike but are not the same arm)."""
    if tuple(leader.joint_names) != tuple(follower.joint_names):
        return False
    lo, hi = np.maximum(leader.lower, follower.lower), np.minimum(leader.upper, follower.upper)
    if np.any(lo > hi):
        return False
    rng = np.random.default_rng(0)
    for _ in range(MIRROR_SAMPLES):
        q = rng.uniform(lo, hi)
        if np.linalg.norm(leader.tip_pose(q)[:3, 3] - follower.tip_pose(q)[:3, 3]) > MIRROR_MATCH:
            return False
    return True


class Teleop(Follower):
    """``loop.OnlineSource``: the follower's goals from the leader's readings (see the module docstring)."""

    def __init__(self, leader: Arm, follower: Arm, inbox: _Inbox, *, period: float) -> None:
        super().__init__(follower, inbox, period=period)
        self.leader = leader
        self.mirror = mirrored(leader, follower)
        self._measured: np.ndarray | None = None
        self._jaws = _Jaws.of(leader, follower)
        self.lag: list[float] = []  # reading -> goal planned [s], one per goal
        self.on_goal = self._goal_for

    def _goal_for(self, number: int, arrived: float) -> None:
        self.lag.append(time.monotonic() - arrived)

    def cycle(self, t: Cycle) -> None:
        """The loop's ``on_cycle``: the follower's measured joints (the jaw's force bound needs them)."""
        self._measured = t.measured

    def _take_target(self, t: float) -> None:
        """The newest reading, one a cycle: mirrored, or the leader's tip by IK warm from the commanded pose
        (the tool axis too where the follower can point it so, else the position alone; a tip out of reach
        heads for the closest pose the warm solve found, reported as ``Held``)."""
        newest = self.inbox.take()
        if newest is None:
            return
        number, target, arrived = newest
        if not self.mirror:
            seed = self.arm.chain_q(self._state[0])
            result, mode = self.arm.solve(target, seed, warm=True)
            if not result.success and target.axis is not None:
                alone, mode_alone = self.arm.solve(Target(target.position), seed, warm=True)
                if alone.success or alone.position_error < result.position_error:
                    result, mode = alone, mode_alone
            self._apply(number, target, arrived, result, mode)
            return
        goal = np.clip(self._joints(target), self.arm.lower, self.arm.upper)
        try:
            self.arm._check_goal(goal)
        except RefusedError as e:  # the follower keeps heading for its previous goal
            self._held(Held(number, self.arm.tip_pose(goal)[:3, 3], "refused", None, float("nan"),
                            f"reading {number}: the leader's pose refused for the follower ({'; '.join(e.problems)})"))
            return
        self._plan(goal)
        self.followed += 1
        self._goal_for(number, arrived)

    def _joints(self, target: Target) -> np.ndarray:
        """The follower's goal (its bus order) mirroring the leader's joints by name."""
        assert isinstance(target, LeaderTarget) and target.leader_q is not None
        by_name = dict(zip(self.leader.joint_names, target.leader_q))
        return np.array([by_name[j] for j in self.arm.joint_names], dtype=float)

    def _plan(self, goal: np.ndarray) -> None:
        if self._jaws is not None:
            goal = goal.copy()
            goal[self._jaws.follower_index] = self._jaws.goal(self._last_leader, self._measured, goal)
        super()._plan(goal)

    @property
    def _last_leader(self) -> np.ndarray | None:
        last = self.inbox.last
        return last.leader_q if isinstance(last, LeaderTarget) else None


@dataclass(frozen=True)
class _Jaws:
    """The gripper's mapping: leader jaw angle -> width -> follower jaw angle, and the closing bound."""

    leader_index: int
    follower_index: int
    leader: gripper.JawGeometry
    follower: gripper.JawGeometry
    press: float  # [rad] the most the follower's jaw goal leads its measured angle towards closed
    lower: float
    upper: float

    @staticmethod
    def of(leader: Arm, follower: Arm) -> "_Jaws | None":
        if leader.config.gripper is None or follower.config.gripper is None:
            return None
        lg, fg = gripper.arm_geometry(leader), gripper.arm_geometry(follower)
        k = list(follower.joint_names).index(fg.joint)
        return _Jaws(list(leader.joint_names).index(lg.joint), k, lg, fg,
                     gripper.press_angle(follower.config, fg, gripper.DEFAULT_GRIP_FRACTION),
                     float(follower.lower[k]), float(follower.upper[k]))

    def goal(self, leader_q: np.ndarray | None, measured: np.ndarray | None, goal: np.ndarray) -> float:
        if leader_q is None:
            return float(goal[self.follower_index])
        width = self.leader.width(float(leader_q[self.leader_index]))
        lo, hi = max(float(self.follower.widths[0]), 0.0), float(self.follower.widths[-1])
        want = self.follower.angle(float(np.clip(width, lo, hi)))
        if measured is not None:
            q = float(measured[self.follower_index])
            closing = np.sign(self.follower.closed - self.follower.open)
            if (want - q) * closing > self.press:
                want = q + closing * self.press  # bounded: a jaw on an object presses with the grip force
        return float(np.clip(want, self.lower, self.upper))


def _readings(leader: Arm, bus: ServoBus, follower: Arm, *, period: float, stop: threading.Event) -> Iterator[Target]:
    """The leader's pose at every period until ``stop``: a target for the follower (its tip in the follower's
    frame with the tool axis; the joints ride along for mirroring and the gripper)."""
    axis = np.asarray(leader.config.tool_axis, dtype=float)
    mirror = mirrored(leader, follower)
    next_at = time.monotonic()
    while not stop.is_set():
        q = bus.read_positions()
        X = leader.tip_pose(q)
        yield LeaderTarget(X[:3, 3], axis=None if mirror else X[:3, :3] @ axis, leader_q=q)
        next_at += period
        time.sleep(max(0.0, next_at - time.monotonic()))
        if time.monotonic() - next_at > period:
            next_at = time.monotonic()  # fell behind (a slow read): no burst to catch up


def teleop(
    leader: Arm,
    leader_bus: ServoBus,
    follower: Arm,
    bus: ServoBus,
    *,
    rate_hz: float = 100.0,
    stop_event: threading.Event | None = None,
    on_cycle: Callable[[Cycle], None] | None = None,
    on_held: Callable[[Held], None] | None = None,
) -> tuple[FollowReport, Teleop]:
    """Drive the follower (``bus`` open, torque on) from the leader (``leader_bus`` open, torque off) until
    ``stop_event`` is set (Ctrl-C / ``armctl stop``); then the follower decelerates and holds. Bus faults on
    either arm raise as ``loop.run`` raises them (the leader's stop the follower smoothly first)."""
    follower.require_driven_chain()
    stop = stop_event if stop_event is not None else threading.Event()
    period = 1.0 / rate_hz
    reader_stop = threading.Event()
    inbox = _Inbox(_readings(leader, leader_bus, follower, period=period, stop=reader_stop), lambda t: t,
                   what="reading", on_error=stop.set)
    source = Teleop(leader, follower, inbox, period=period)
    source.on_held = on_held
    q = bus.read_positions()
    follower.solve(Target(follower.tip_pose(q)[:3, 3]), follower.chain_q(q), warm=True)  # caches: not in a cycle

    def tip_distance(q: np.ndarray) -> float:
        return float(np.linalg.norm(follower.tip_pose(q)[:3, 3] - follower.tip_pose(source.goal)[:3, 3]))

    def cycle(t: Cycle) -> None:
        source.cycle(t)
        if on_cycle is not None:
            on_cycle(t)

    keep = follower.off_chain.copy()
    if source._jaws is not None:
        keep[source._jaws.follower_index] = False  # the gripper follows the leader's
    try:
        report = loop.run_online(bus, source, rate_hz=rate_hz, goal_offset=follower.sag_offset,
                                 tip_distance=tip_distance, on_cycle=cycle, stop_event=stop, keep_held=keep)
    finally:
        reader_stop.set()
    if inbox.error is not None:
        raise inbox.error
    return FollowReport(inbox.count, source.followed, tuple(source.held), inbox.last, source.goal.copy(), report), source
