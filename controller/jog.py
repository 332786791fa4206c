"""Jogging the tip from the keyboard: ``armctl jog`` (the keys are read by ``controller.cli_jog``).

::

    jogger = Jogger(arm, period=0.01, step=0.005)
    jogger.press(Key.X_PLUS)                   # from any thread; the loop's thread plans it
    loop.run_online(bus, jogger, ...)          # until jogger.quit() and the arm is at rest

A ``Jogger`` is a ``loop.OnlineSource`` built on the follower (``controller.follow.Follower``: the
same time-optimal, jerk-limited re-planning within each joint's limits, so a press bends the motion
under way and nothing jumps). Each press is one step from the goal the arm heads for (not from
where it stands, so three presses move three steps, whatever the lag), checked as a move's goal is
before it is taken: IK from the present goal (warm: the arm stays on its branch), the calibrated
limits, collisions and holding torque. A step that fails a check is refused with its reason (the
status line shows it) and the arm keeps heading where it was.

- The position steps keep the tool axis where it points, turned about the base's vertical axis with
  the tip (an SO-101's five joints can point the tool only in the plane through its base axis and
  the tip): IK in "axis" mode; where that cannot be reached, the position alone ("position" mode,
  the tool axis then turns as little as the warm start makes it).
- In the tool frame (``t`` toggles it), a step is along the tool's own axes (the tip frame at the
  goal) instead of the base's.
- Wrist pitch tilts the tool axis about the horizontal axis across the arm's heading, the tip where it
  is; wrist roll turns the chain's last joint (the wrist roll of both shipped arms). Their step is the
  position step's number in degrees (5 mm -> 5 deg).
- Stop decelerates every joint to rest as fast as the limits allow (Ruckig's velocity interface) and
  holds there; quit stops and ends the stream once the arm is at rest (its torque stays on: held). The
  end of the keys' input (``Key.END``) ends it too, once the steps before it are done.
- The gripper keys end the stream at rest too (``pending_grip``): the caller runs ``armctl grip``'s
  bounded-force close or open (``controller.gripper.grip``) and starts a new Jogger.

Units: positions [m], angles [rad]; frames: the world (base) frame unless the tool frame is on.
"""

from __future__ import annotations

import enum
import math
import queue
from dataclasses import dataclass

import numpy as np
import ruckig

from armctl.controller.arm import Arm, RefusedError
from armctl.controller.target import Target, rot_z
from armctl.controller.follow import Follower

# Position steps a user steps through with [ and ] [m]; the default is 5 mm.
STEPS = (0.001, 0.002, 0.005, 0.01, 0.02, 0.05)
DEFAULT_STEP = 0.005


class Key(enum.Enum):
    """What a key asks; ``KEYS`` maps the keyboard onto these."""

    X_PLUS = "+x"
    X_MINUS = "-x"
    Y_PLUS = "+y"
    Y_MINUS = "-y"
    Z_PLUS = "+z"
    Z_MINUS = "-z"
    PITCH_UP = "pitch up"
    PITCH_DOWN = "pitch down"
    ROLL_LEFT = "roll left"
    ROLL_RIGHT = "roll right"
    TOOL_FRAME = "tool frame"
    STEP_DOWN = "step down"
    STEP_UP = "step up"
    OPEN = "open"
    CLOSE = "close"
    STOP = "stop"
    QUIT = "quit"
    END = "end of input"  # not a key: the presses before it are carried out, then the stream ends at rest


KEYS: dict[str, Key] = {
    "w": Key.X_PLUS, "s": Key.X_MINUS, "a": Key.Y_PLUS, "d": Key.Y_MINUS, "r": Key.Z_PLUS, "f": Key.Z_MINUS,
    "i": Key.PITCH_UP, "k": Key.PITCH_DOWN, "j": Key.ROLL_LEFT, "l": Key.ROLL_RIGHT,
    "t": Key.TOOL_FRAME, "[": Key.STEP_DOWN, "]": Key.STEP_UP,
    "o": Key.OPEN, "c": Key.CLOSE, " ": Key.STOP, "q": Key.QUIT,
}
HELP = ("w/s +x/-x  a/d +y/-y  r/f +z/-z  i/k wrist pitch  j/l wrist roll  t tool frame  [ ] step  "
        "o/c gripper  space stop  q quit")

_MOVES = {Key.X_PLUS: (0, 1.0), Key.X_MINUS: (0, -1.0), Key.Y_PLUS: (1, 1.0), Key.Y_MINUS: (1, -1.0),
          Key.Z_PLUS: (2, 1.0), Key.Z_MINUS: (2, -1.0)}


@dataclass(frozen=True)
class Refusal:
    """A press not taken: the key and the one-line reason."""

    key: Key
    message: str


class Jogger(Follower):
    """``loop.OnlineSource`` moving the goal a step per press; see the module docstring.

    ``press`` (or a ``presses`` queue shared with a key reader) may be fed from any thread; the presses
    are planned in the loop's thread, one a cycle. ``origin`` (bus order [rad]): the pose the steps start
    from, instead of the one the loop measures at its start -- the pose read before the torque went on,
    which ``armctl where`` shows (a servo's torque coming on lets the arm sag a little before the loop's
    feed-forward takes it back up).
    ``refusals`` collects the steps refused; ``message`` is the last thing the status line should say.
    """

    def __init__(self, arm: Arm, *, period: float, step: float = DEFAULT_STEP, tool_frame: bool = False,
                 presses: queue.SimpleQueue[Key] | None = None, origin: np.ndarray | None = None) -> None:
        super().__init__(arm, _NoInbox(), period=period)  # type: ignore[arg-type]
        self.origin = None if origin is None else np.clip(np.asarray(origin, dtype=float), arm.lower, arm.upper)
        self.step = step
        self.tool_frame = tool_frame
        self.presses: queue.SimpleQueue[Key] = presses if presses is not None else queue.SimpleQueue()
        self.refusals: list[Refusal] = []
        self.message = ""
        self.pending_grip: Key | None = None
        self.quitting = False
        self.steps_taken = 0

    def press(self, key: Key) -> None:
        self.presses.put(key)

    # ------------------------------------------------------------ OnlineSource
    def start(self, q: np.ndarray) -> None:
        super().start(q if self.origin is None else self.origin)

    def done(self, t: float) -> bool:
        if not (self.quitting or self.pending_grip is not None):
            return False
        return self._trajectory is None or t - self._t_plan >= self._trajectory.duration

    def _take_target(self, t: float) -> None:
        """One press a cycle (a burst of presses is taken over as many cycles, in order)."""
        if self.quitting or self.pending_grip is not None:
            return
        try:
            key = self.presses.get_nowait()
        except queue.Empty:
            return
        if key in _MOVES:
            axis, sign = _MOVES[key]
            self._step_position(key, axis, sign * self.step)
        elif key in (Key.PITCH_UP, Key.PITCH_DOWN):
            self._step_pitch(key, math.radians(self.step * 1000.0) * (1.0 if key is Key.PITCH_UP else -1.0))
        elif key in (Key.ROLL_LEFT, Key.ROLL_RIGHT):
            self._step_roll(key, math.radians(self.step * 1000.0) * (1.0 if key is Key.ROLL_LEFT else -1.0))
        elif key is Key.TOOL_FRAME:
            self.tool_frame = not self.tool_frame
            self.message = f"steps in the {'tool' if self.tool_frame else 'base'} frame"
        elif key in (Key.STEP_DOWN, Key.STEP_UP):
            self.step = _next_step(self.step, -1 if key is Key.STEP_DOWN else 1)
            self.message = f"step {self.step * 1000:g} mm"
        elif key is Key.STOP:
            self._stop()
            self.message = "stopped"
        elif key in (Key.OPEN, Key.CLOSE):
            self._stop()
            self.pending_grip = key
        elif key is Key.QUIT:
            self._stop()
            self.quitting = True
        elif key is Key.END:
            self.quitting = True

    # ------------------------------------------------------------ steps
    def _goal_frame(self) -> np.ndarray:
        return self.arm.tip_pose(self._goal)

    def _tool_axis(self, X: np.ndarray) -> np.ndarray:
        return X[:3, :3] @ np.asarray(self.arm.config.tool_axis, dtype=float)

    def _step_position(self, key: Key, axis: int, amount: float) -> None:
        X = self._goal_frame()
        d = np.zeros(3)
        d[axis] = amount
        if self.tool_frame:
            d = X[:3, :3] @ d
        p, p_new = X[:3, 3], X[:3, 3] + d
        turn = _azimuth(p_new) - _azimuth(p)
        tool = rot_z(turn) @ self._tool_axis(X)
        frame = "tool" if self.tool_frame else "base"
        self._step(key, f"{key.value} {abs(amount) * 1000:g} mm ({frame} frame)", Target(p_new, axis=tool), Target(p_new))

    def _step_pitch(self, key: Key, angle: float) -> None:
        X = self._goal_frame()
        p = X[:3, 3]
        yaw = _azimuth(p)
        across = np.array([-math.sin(yaw), math.cos(yaw), 0.0])  # horizontal, across the arm's heading
        tool = _rotation(across, -angle) @ self._tool_axis(X)  # up: the tool axis tilts up
        self._step(key, f"wrist {key.value} {math.degrees(abs(angle)):g} deg", Target(p, axis=tool))

    def _step_roll(self, key: Key, angle: float) -> None:
        arm = self.arm
        last = arm.chain.joints[-1].name
        what = f"wrist {key.value} {math.degrees(abs(angle)):g} deg"
        if last not in arm.joint_names:
            self._refuse(key, f"{what} refused: the chain's last joint {last} has no servo")
            return
        k = list(arm.joint_names).index(last)
        goal = self._goal.copy()
        goal[k] += angle
        self._take(key, what, goal, self._check(goal))

    def _step(self, key: Key, what: str, *targets: Target) -> None:
        """Take the first of ``targets`` that IK reaches (warm, from the goal) and that passes every check;
        refuse the step with the most telling reason when none does."""
        reasons = []
        for target in targets:
            result, _mode = self.arm.solve(target, self.arm.chain_q(self._goal), warm=True)
            if not result.success:
                reasons.append("out of reach from here")
                continue
            goal = self.arm.bus_q(result.q, self._goal)
            reason = self._check(goal)
            if reason is None:
                self._take(key, what, goal, None)
                return
            reasons.append(reason)
        telling = [r for r in reasons if r != "out of reach from here"] or reasons
        self._take(key, what, self._goal, telling[0])

    def _check(self, goal: np.ndarray) -> str | None:
        """Why the arm may not head for ``goal`` (bus order): a limit, a collision, too much torque; None if it may."""
        arm = self.arm
        outside = np.flatnonzero((goal < arm.lower) | (goal > arm.upper))
        if outside.size:
            k = int(outside[0])
            return (f"{arm.joint_names[k]} would leave its limits {arm.joint_value(k, arm.lower[k], unit=False)} "
                    f"to {arm.joint_value(k, arm.upper[k])}")
        try:
            arm._check_goal(goal)
        except RefusedError as e:
            return "; ".join(e.problems)
        return None

    def _take(self, key: Key, what: str, goal: np.ndarray, refused: str | None) -> None:
        if refused is not None:
            self._refuse(key, f"{what} refused: {refused}")
            return
        self._plan(goal)
        self.steps_taken += 1
        self.message = what

    def _refuse(self, key: Key, message: str) -> None:
        self.refusals.append(Refusal(key, message))
        self.message = message

    def _stop(self) -> None:
        """Brake every joint to rest within its limits (velocity and acceleration to zero, time-optimal),
        and hold where that ends."""
        p, v, a = self._state
        if self._trajectory is None or not np.any(np.abs(v) > 0.0):
            self._goal = p.copy()
            self._trajectory = None
            return
        inp = self._input
        inp.control_interface = ruckig.ControlInterface.Velocity
        inp.current_position, inp.current_velocity, inp.current_acceleration = p.tolist(), v.tolist(), a.tolist()
        inp.target_velocity = [0.0] * self.n
        inp.target_acceleration = [0.0] * self.n
        trajectory = ruckig.Trajectory(self.n)
        result = self._otg.calculate(inp, trajectory)
        inp.control_interface = ruckig.ControlInterface.Position
        if result not in (ruckig.Result.Working, ruckig.Result.Finished):
            raise RuntimeError(f"Ruckig could not plan the stop ({result})")  # a bug: the inputs are in limits
        end = np.asarray(trajectory.at_time(trajectory.duration)[0])
        self._goal = np.clip(end, self.arm.lower, self.arm.upper)
        self._trajectory = trajectory
        self._t_plan = self._t


class _NoInbox:
    """The follower's inbox, empty: a Jogger takes key presses instead of targets."""

    what = "key"
    empty = True

    def take(self) -> None:
        return None


def _next_step(step: float, direction: int) -> float:
    """The step after ``step`` in STEPS, ``direction`` -1 (smaller) or +1 (larger), kept at the ends."""
    k = min(range(len(STEPS)), key=lambda i: abs(STEPS[i] - step))
    return STEPS[min(max(k + direction, 0), len(STEPS) - 1)]


def _azimuth(p: np.ndarray) -> float:
    return math.atan2(float(p[1]), float(p[0])) if math.hypot(float(p[0]), float(p[1])) > 1e-6 else 0.0


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation by ``angle`` [rad] about the unit ``axis`` (Rodrigues)."""
    k = np.asarray(axis, dtype=float)
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(angle) * K + (1.0 - math.cos(angle)) * (K @ K)
