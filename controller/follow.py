"""Following targets as they arrive: ``armctl follow`` and ``Session.stream`` / ``Session.servo_to``.

::

    report = follow(arm, bus, targets, rate_hz=100.0)   # targets: any iterable, read as it yields

The targets (tip positions [m] in the world frame, optionally an orientation as ``armctl move``
takes it) come from an iterable read in a thread of its own, so a camera pipeline or a pipe on
stdin can take its time. The control loop (``controller.loop.run_online``, with every check of a
move: tracking, servo status, missed samples, the step limit, goals inside the limits) asks the
``Follower`` for the wanted joint positions each cycle. The follower takes the newest target that
has arrived (one a cycle; one that a newer one overtook before the next cycle is dropped: a stream
wants where the target is now), solves IK for it warm-started from the commanded pose
(``Arm.solve(..., warm=True)``: the limits shrunk by a margin first, no random restarts, so the
arm stays on its branch) and checks the goal (collisions, holding torque: ``controller.checks``
through ``Arm``). Then it re-plans from the present commanded state (position, velocity,
acceleration) with Ruckig, time-optimal within each joint's velocity, acceleration and jerk
limits, to the new goal at rest. Nothing ever jumps: a new target bends the motion under way.

A target IK cannot reach from the present branch is searched for with restarts, a slice at
every other cycle (``SEARCH_SHARE`` of a period each, ``SEARCH_SLICES`` slices; the arm keeps
heading where it was meanwhile, and the cycles between slices let the loop catch up; a worker
thread would starve the loop's bus reads of Python's lock). If no solution turns up, the arm heads for the closest reachable
point found and the target is reported (``Held``); a goal that collides or needs more holding
torque than the servos have is refused and the arm keeps heading where it was.

Limits: each joint's ``max_velocity`` and ``max_acceleration`` from arm.toml, the velocity
taken at ``VELOCITY_SHARE`` of it (see there), and a jerk limit of
``max_acceleration / JERK_TIME``. Ruckig plans only between goals: the path between them is not
collision-checked (a goal is).
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass

import numpy as np
import ruckig

from armctl.controller import ik, loop
from armctl.controller.loop_types import Cycle, MoveReport
from armctl.controller.arm import Arm, RefusedError
from armctl.controller.target import Target
from armctl.drivers.base import ServoBus

# Acceleration may build from zero to its limit in this long [s]: max_jerk = max_acceleration / JERK_TIME.
# It is about what the min-jerk timing of ``armctl move`` asks of a one-second move (peak jerk / peak
# acceleration = 10.4 / T), so a followed target moves the arm as smoothly as a move does.
JERK_TIME = 0.1
# Share of each joint's velocity limit the follower plans with. A time-optimal profile cruises at its
# velocity limit for as long as the distance allows, where a move's min-jerk profile touches its peak
# for an instant (its mean speed is 1/1.875 of the peak): a loaded servo slows with torque along its
# speed-torque line, and a long cruise at arm.toml's limit (0.8 of the no-load speed) would fall behind
# by more than the loop's tracking bound. At 0.6 the cruise is about a min-jerk move's mean speed; the
# rest also covers the sag feed-forward the loop adds to the goal sent, which moves with the pose.
VELOCITY_SHARE = 0.6
# The search for a target not reachable from the present branch: slices of this share of a period
# (each IK mode and limit set tries at least one descent from the seed: a slice can take a period),
# at every other cycle, this many (a move's IK searches 0.25 s at once; these search some 0.1 s in
# all, enough for the seeds nearest the target and some random ones: most answers come from the first).
SEARCH_SHARE = 0.3
SEARCH_SLICES = 10
# Keys a target object may have: ``xyz`` [m], and at most one of ``rpy`` [rad], ``quat`` (w, x, y, z),
# ``axis`` (the tool axis's world direction), as ``armctl move`` takes them.
TARGET_KEYS = ("xyz", "rpy", "quat", "axis")


@dataclass(frozen=True)
class Held:
    """A target not followed as asked: number (1-based: stdin's line, or the iterable's item), target
    position p_WT shape (3,) [m], reason ("unreachable": the arm heads for ``closest`` [m], ``distance``
    [m] from the target; "refused": a collision or too much torque there, the arm keeps its previous
    goal, ``closest`` None), and the one-line message reported."""

    number: int
    target: np.ndarray
    reason: str
    closest: np.ndarray | None
    distance: float
    message: str


@dataclass(frozen=True)
class FollowReport:
    """What a ``follow`` did: targets received, followed (planned to, the held ones included), held
    (in order), last (the last target received, or None), goal (the joints' last goal, bus order
    [rad]), move (the control loop's report)."""

    targets: int
    followed: int
    held: tuple[Held, ...]
    last: Target | None
    goal: np.ndarray
    move: MoveReport


def parse_target(item: object, *, orientation_tolerance: float | None = None) -> Target:
    """A target from a ``Target``, a sequence of 3 numbers [m], or a mapping ``{"xyz": [x, y, z]}`` with
    optionally one of ``"rpy"``, ``"quat"``, ``"axis"``; ValueError naming what is wrong."""
    if isinstance(item, Target):
        return item
    if isinstance(item, Mapping):
        unknown = [str(k) for k in item if k not in TARGET_KEYS]
        if unknown:
            raise ValueError(f"unknown key {', '.join(map(repr, unknown))}: a target takes "
                             f"{', '.join(map(repr, TARGET_KEYS))}")
        if "xyz" not in item:
            raise ValueError('a target needs "xyz": [x, y, z] [m]')
        try:
            return Target.parse(item["xyz"], rpy=item.get("rpy"), quat=item.get("quat"), axis=item.get("axis"),
                                orientation_tolerance=orientation_tolerance)
        except ValueError as e:  # Target.parse names the options of armctl move
            raise ValueError(str(e).replace("--", "")) from e
    if isinstance(item, (str, bytes)):
        raise ValueError(f"a target is [x, y, z] or {{\"xyz\": [x, y, z]}}, got {item!r}")
    return Target.parse(item, orientation_tolerance=orientation_tolerance)  # type: ignore[arg-type]


def parse_line(line: str, *, orientation_tolerance: float | None = None) -> Target | None:
    """A target from one line of JSON (None for a blank line); ValueError naming what is wrong."""
    if not line.strip():
        return None
    try:
        item = json.loads(line.strip())
    except json.JSONDecodeError as e:
        raise ValueError(f"not JSON ({e.msg} at column {e.colno})") from e
    return parse_target(item, orientation_tolerance=orientation_tolerance)


class _Inbox:
    """The targets of an iterable, read in a daemon thread: the newest not yet taken, how many came,
    whether the input has ended, and the error that ended it (a ValueError naming the item)."""

    def __init__(self, items: Iterable[object], parse: Callable[[object], Target | None], *, what: str,
                 on_error: Callable[[], None]) -> None:
        self._lock = threading.Lock()
        self._newest: tuple[int, Target, float] | None = None
        self.count = 0
        self.last: Target | None = None
        self.ended = threading.Event()
        self.error: BaseException | None = None
        self._on_error = on_error
        self.what = what
        threading.Thread(target=self._read, args=(items, parse), name="armctl-follow-input", daemon=True).start()

    def _read(self, items: Iterable[object], parse: Callable[[object], Target | None]) -> None:
        number = 0
        try:
            for number, item in enumerate(items, 1):
                target = parse(item)
                if target is None:
                    continue
                with self._lock:
                    self._newest = (number, target, time.monotonic())
                    self.count += 1
                    self.last = target
        except Exception as e:  # noqa: BLE001 - the iterable's own failure ends the stream too
            self.error = ValueError(f"{self.what} {number}: {e}") if isinstance(e, ValueError) else e
            self._on_error()
        finally:
            self.ended.set()

    def take(self) -> tuple[int, Target, float] | None:
        """The newest target not yet taken: (number, target, arrival [monotonic s]), or None."""
        with self._lock:
            newest, self._newest = self._newest, None
        return newest

    @property
    def empty(self) -> bool:
        with self._lock:
            return self._newest is None


class Follower:
    """``loop_types.OnlineSource`` that follows the targets of an ``_Inbox``; see the module docstring.

    on_held(Held) is called (from the loop's thread) for each target not followed as asked;
    on_goal(number, arrival [monotonic s]) when a target's goal has been planned to.
    """

    def __init__(self, arm: Arm, inbox: _Inbox, *, period: float, on_held: Callable[[Held], None] | None = None,
                 on_goal: Callable[[int, float], None] | None = None) -> None:
        self.arm = arm
        self.period = period
        self.inbox = inbox
        self.on_held = on_held
        self.on_goal = on_goal
        n = len(arm.joint_names)
        self.n = n
        self._otg = ruckig.Ruckig(n)
        self._input = ruckig.InputParameter(n)
        self._input.max_velocity = (VELOCITY_SHARE * np.asarray(arm.limits.max_velocity)).tolist()
        self._input.max_acceleration = np.asarray(arm.limits.max_acceleration).tolist()
        self._input.max_jerk = (np.asarray(arm.limits.max_acceleration) / JERK_TIME).tolist()
        self._trajectory: ruckig.Trajectory | None = None
        self._t_plan = 0.0  # plan time [s] at which _trajectory starts
        self._goal = np.zeros(n)
        self._state = (np.zeros(n), np.zeros(n), np.zeros(n))  # position, velocity, acceleration at _t
        self._t = 0.0
        self._search: _Search | None = None
        self._rng = np.random.default_rng(0)  # the search's restarts, carried on from cycle to cycle
        self.followed = 0
        self.held: list[Held] = []

    # ------------------------------------------------------------ OnlineSource
    def start(self, q: np.ndarray) -> None:
        self._goal = np.asarray(q, dtype=float).copy()
        self._state = (self._goal.copy(), np.zeros(self.n), np.zeros(self.n))

    @property
    def goal(self) -> np.ndarray:
        return self._goal

    def sample(self, t: float) -> np.ndarray:
        self._advance(t)
        self._take_target(t)
        return self._state[0]

    def done(self, t: float) -> bool:
        if not self.inbox.ended.is_set() or not self.inbox.empty or self._search is not None:
            return False
        return self._trajectory is None or t - self._t_plan >= self._trajectory.duration

    # ------------------------------------------------------------ motion
    def _advance(self, t: float) -> None:
        """The planned state at plan time t."""
        self._t = t
        if self._trajectory is None:
            return
        dt = min(t - self._t_plan, self._trajectory.duration)
        p, v, a = self._trajectory.at_time(dt)
        self._state = (np.asarray(p), np.asarray(v), np.asarray(a))
        if dt >= self._trajectory.duration:  # at rest on the goal
            self._state = (self._goal.copy(), np.zeros(self.n), np.zeros(self.n))
            self._trajectory = None

    def _plan(self, goal: np.ndarray) -> None:
        """Re-plan from the present state to ``goal`` at rest (time-optimal, within the limits)."""
        p, v, a = self._state
        inp = self._input
        inp.current_position, inp.current_velocity, inp.current_acceleration = p.tolist(), v.tolist(), a.tolist()
        inp.target_position = goal.tolist()
        inp.target_velocity = [0.0] * self.n
        inp.target_acceleration = [0.0] * self.n
        trajectory = ruckig.Trajectory(self.n)
        result = self._otg.calculate(inp, trajectory)
        if result not in (ruckig.Result.Working, ruckig.Result.Finished):
            raise RuntimeError(f"Ruckig could not plan to the goal ({result})")  # a bug: the inputs are in limits
        self._goal = goal
        self._trajectory = trajectory
        self._t_plan = self._t

    # ------------------------------------------------------------ targets
    def _take_target(self, t: float) -> None:
        """One IK a cycle: for the newest target that has arrived (warm, from the commanded pose), else a
        slice of the search for one not reachable from there."""
        newest = self.inbox.take()
        if newest is not None:  # a newer target overtakes one being searched for
            self._search = None
            number, target, arrived = newest
            result, mode = self.arm.solve(target, self.arm.chain_q(self._state[0]), warm=True)
            if result.success:
                self._apply(number, target, arrived, result, mode)
            else:
                self._search = _Search(number, target, arrived, result, mode)
            return
        s = self._search
        if s is None:
            return
        s.cycles += 1
        if s.cycles % 2:
            return  # a cycle for the loop to catch up
        result, mode = self.arm.solve(s.target, self.arm.chain_q(self._state[0]), budget=SEARCH_SHARE * self.period,
                                      rng=self._rng)
        if result.position_error < s.best.position_error or result.success:
            s.best, s.mode = result, mode
        if result.success or s.cycles >= 2 * SEARCH_SLICES:
            self._search = None
            self._apply(s.number, s.target, s.arrived, s.best, s.mode)

    def _apply(self, number: int, target: Target, arrived: float, result: ik.IKResult, mode: str) -> None:
        arm = self.arm
        goal = np.clip(arm.bus_q(result.q, self._goal), arm.lower, arm.upper)
        p = np.asarray(target.position, dtype=float)
        try:
            arm._check_goal(goal)
        except RefusedError as e:
            self._held(Held(number, p, "refused", None, math.nan,
                            f"{self.inbox.what} {number}: target {_fmt(p)} m refused ({'; '.join(e.problems)}): "
                            "the arm keeps heading for its previous goal"))
            return
        if not result.success:
            closest = arm.tip_pose(goal)[:3, 3]
            distance = float(np.linalg.norm(closest - p))
            what = "out of reach" if mode == "position" or distance > 1e-4 else "out of reach with that orientation"
            self._held(Held(number, p, "unreachable", closest, distance,
                            f"{self.inbox.what} {number}: target {_fmt(p)} m is {what} for the {arm.config.name}: holding the "
                            f"closest reachable point {_fmt(closest)} m, {distance * 1000:.1f} mm away"))
        self._plan(goal)
        self.followed += 1
        if self.on_goal is not None:
            self.on_goal(number, arrived)

    def _held(self, held: Held) -> None:
        self.held.append(held)
        if self.on_held is not None:
            self.on_held(held)


def follow(
    arm: Arm,
    bus: ServoBus,
    targets: Iterable[object],
    *,
    rate_hz: float = 100.0,
    parse: Callable[[object], Target | None] | None = None,
    what: str = "target",
    on_held: Callable[[Held], None] | None = None,
    on_goal: Callable[[int, float], None] | None = None,
    on_cycle: Callable[[Cycle], None] | None = None,
    stop_event: threading.Event | None = None,
) -> FollowReport:
    """Follow ``targets`` on an open bus (torque on) until they end, then settle on the last goal.

    parse: item -> Target (None: skip it), default ``parse_target``; what: the word naming an item in
    errors ("line" for stdin). A bad item (or the iterable's own exception) stops the arm smoothly,
    holds it and raises: ValueError("<what> N: ...") for bad input. ``stop_event`` (or Ctrl-C)
    decelerates the arm to a halt and holds it: the report's ``move.interrupted`` is then True.
    Bus faults raise as ``loop.run`` raises them.
    """
    arm.require_driven_chain()
    stop = stop_event if stop_event is not None else threading.Event()
    inbox = _Inbox(targets, parse or parse_target, what=what, on_error=stop.set)
    follower = Follower(arm, inbox, period=1.0 / rate_hz, on_held=on_held, on_goal=on_goal)
    q = bus.read_positions()
    arm.solve(Target(arm.tip_pose(q)[:3, 3]), arm.chain_q(q), warm=True)  # the first solve builds caches: not in a cycle

    def tip_distance(q: np.ndarray) -> float:
        return float(np.linalg.norm(arm.tip_pose(q)[:3, 3] - arm.tip_pose(follower.goal)[:3, 3]))

    report = loop.run_online(bus, follower, rate_hz=rate_hz, goal_offset=arm.sag_offset, tip_distance=tip_distance,
                             on_cycle=on_cycle, stop_event=stop, keep_held=arm.off_chain)
    if inbox.error is not None:
        raise inbox.error
    return FollowReport(inbox.count, follower.followed, tuple(follower.held), inbox.last, follower.goal.copy(), report)


@dataclass
class _Search:
    """A target being searched for: its number, arrival [monotonic s], the best IK answer so far and its
    mode, and the cycles spent."""

    number: int
    target: Target
    arrived: float
    best: ik.IKResult
    mode: str
    cycles: int = 0


def _fmt(v: np.ndarray) -> str:
    return "(" + ", ".join(f"{x:.4f}" for x in np.asarray(v, dtype=float)) + ")"
