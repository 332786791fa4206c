"""A person's hand on the virtual arm: pose the limp arm without hardware (``armctl sim-bus --hand``).

``armctl calibrate`` turns the torque off and asks a person to hold the arm
in its zero pose, to turn joints a little in their positive direction and to
move every joint to both of its ends. On the virtual bus :class:`Hand` does
the holding: an external torque on every joint of the physics (gravity
support from the model, a spring-damper towards the pose it holds and a
little integral action against friction), computed at every physics step.
It pushes as a hand does: it cannot overpower a servo whose torque is on,
and a joint it pushes against its end stop stays at the stop.

:class:`HandCommands` is the small language a user types (on the bus's
stdin with ``--hand``, or sent over the control channel)::

    zero                  hold the arm in its zero pose (every joint at 0)
    JOINT ANGLE ...       turn JOINT to ANGLE [deg; mm on a slide] and hold it, e.g. shoulder_pan 20
    sweep [JOINT ...]     from the zero pose, take each joint (default: every one) to both ends, one
                          after the other; then back to the pose held before
    where                 the joints' angles now [deg; mm on a slide]
    let go (or release)   let go of the arm (where its torque is off it falls)
    help                  this list

Each command answers one line starting ``hand:`` once the arm is there.
Units inside: joint angles [rad] (a slide's [m]), torques [N·m] (N on a
slide), time [s] of simulation.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np

# A hand, not a machine: it turns a joint at about this speed [rad/s of the servo shaft] and settles
# within these bounds (a person watching the arm would call it still).
HAND_SPEED = 2.0  # [rad/s]
MIN_DURATION = 0.3  # [s] shortest move
HOLD_TOLERANCE = math.radians(0.5)  # [rad] "there"
STILL_SPEED = 0.02  # [rad/s] "still"
PUSH_PAST_STOP = math.radians(3.0)  # [rad] a sweep pushes this far past an end, as a hand pushes on a stop
SWEEP_DWELL = 0.2  # [s] held at each end (the calibration samples at 50 Hz)
SETTLE_TIMEOUT = 4.0  # [s] after the move, then the hand reports where the joint stopped

HELP = (
    "hand commands: zero | JOINT ANGLE [JOINT ANGLE ...] (deg; mm on a slide) | sweep [JOINT ...] | "
    "where | let go | help"
)


@dataclass(frozen=True)
class _Ramp:
    """A smooth move of the held pose from ``start`` to ``goal`` [rad or m] over ``duration`` [s] from sim time ``t0``."""

    start: np.ndarray
    goal: np.ndarray
    t0: float
    duration: float

    def at(self, t: float) -> np.ndarray:
        s = min(1.0, max(0.0, (t - self.t0) / self.duration))
        return self.start + (s * s * (3.0 - 2.0 * s)) * (self.goal - self.start)

    def rate(self, t: float) -> np.ndarray:
        s = (t - self.t0) / self.duration
        if not 0.0 < s < 1.0:
            return np.zeros_like(self.goal)
        return (6.0 * s * (1.0 - s) / self.duration) * (self.goal - self.start)


class Hand:
    """Holds every joint of ``world`` (a :class:`sim.world.World`) at a pose, through external torques.

    stiffness [N·m/rad], damping [N·m·s/rad], integral [N·m/(rad·s)] and
    integral_limit [N·m] are per servo shaft; a slide's are scaled by its
    transmission. The world calls :meth:`torque` at every physics step while
    the hand holds the arm (from the first :meth:`move_to` until
    :meth:`release`).
    """

    def __init__(self, world: Any, *, stiffness: float = 20.0, damping: float = 0.8, integral: float = 20.0,
                 integral_limit: float = 0.3) -> None:
        self.world = world
        g = np.asarray(world.transmission, dtype=float)
        self._k, self._d = stiffness * g * g, damping * g * g
        self._ki, self._ilim = integral * g * g, integral_limit * np.abs(g)
        self._ramp: _Ramp | None = None
        self._integral = np.zeros(len(g))
        self._fresh = True  # reset the integral at the next step
        self._last_t: float | None = None

    @property
    def holding(self) -> bool:
        return self._ramp is not None

    def target(self, t: float | None = None) -> np.ndarray:
        """The pose held at sim time ``t`` (default now) [rad or m]; the present pose if not holding."""
        ramp = self._ramp
        if ramp is None:
            return np.array(self.world.snapshot().q)
        return ramp.at(self.world.snapshot().t if t is None else t)

    def goal(self) -> np.ndarray:
        """Where the present move ends [rad or m]."""
        ramp = self._ramp
        return np.array(self.world.snapshot().q) if ramp is None else ramp.goal.copy()

    def move_to(self, q: Sequence[float], duration: float | None = None) -> float:
        """Move the held pose smoothly to ``q`` [rad or m] (every joint); returns the duration [s]
        (default: at the hand's speed). The first call takes hold of the arm where it is."""
        goal = np.asarray(q, dtype=float).reshape(-1)
        if goal.shape != self._integral.shape or not np.all(np.isfinite(goal)):
            raise ValueError(f"the hand needs {len(self._integral)} finite joint positions, got {list(q)}")
        snap = self.world.snapshot()
        start = np.array(snap.q) if self._ramp is None else self._ramp.at(snap.t)
        if duration is None:
            shaft = np.abs(goal - start) * np.abs(np.asarray(self.world.transmission))
            duration = max(MIN_DURATION, float(np.max(shaft)) / HAND_SPEED)
        if not (math.isfinite(duration) and duration > 0.0):
            raise ValueError(f"duration must be > 0 [s], got {duration!r}")
        if self._ramp is None:
            self._fresh = True
        self._ramp = _Ramp(start, goal, float(snap.t), float(duration))
        self.world.set_hand(self.torque)
        return float(duration)

    def release(self) -> None:
        """Let go: no more hand torque from the next physics step on."""
        self.world.set_hand(None)
        self._ramp = None

    def torque(self, t: float, q: np.ndarray, qd: np.ndarray, bias: np.ndarray) -> np.ndarray:
        """The hand's torque at sim time ``t`` [s] on joints at ``q`` [rad] moving at ``qd`` [rad/s];
        ``bias``: the model's gravity and velocity terms there (MuJoCo ``qfrc_bias``) [N·m]."""
        ramp = self._ramp
        if ramp is None:
            return np.zeros_like(q)
        if self._fresh or self._last_t is None:
            self._integral[:] = 0.0
            self._fresh = False
            self._last_t = t
        dt = min(max(t - self._last_t, 0.0), 0.05)
        self._last_t = t
        err = ramp.at(t) - q
        if t >= ramp.t0 + ramp.duration:  # only while the pose is still: no wind-up (overshoot) on a move
            self._integral = np.clip(self._integral + self._ki * err * dt, -self._ilim, self._ilim)
        return bias + self._k * err + self._d * (ramp.rate(t) - qd) + self._integral


class HandCommands:
    """The hand's command language (see the module docstring); :meth:`run` answers one line.

    One command runs at a time (stdin and the control channel share the hand).
    """

    def __init__(self, world: Any, hand: Hand | None = None) -> None:
        self.world = world
        self.hand = hand or Hand(world)
        self.names: tuple[str, ...] = tuple(world.joint_names)
        m = world.model
        self.slide = [int(m.jnt_type[m.joint(n).id]) == int(mujoco.mjtJoint.mjJNT_SLIDE) for n in self.names]
        self.range = np.asarray(world.joint_range, dtype=float)
        self._lock = threading.Lock()
        self._data = mujoco.MjData(m)  # private: collision checks of a sweep's path (the model is only read)
        self._qadr = np.array([m.jnt_qposadr[m.joint(n).id] for n in self.names])

    # -- units: degrees on a hinge, millimetres on a slide
    def _unit(self, i: int) -> str:
        return "mm" if self.slide[i] else "deg"

    def _to_si(self, i: int, v: float) -> float:
        return v / 1000.0 if self.slide[i] else math.radians(v)

    def _from_si(self, i: int, v: float) -> float:
        return v * 1000.0 if self.slide[i] else math.degrees(v)

    def _show(self, i: int, v: float) -> str:
        return f"{self._from_si(i, v):.1f} {self._unit(i)}"

    def _joint(self, word: str) -> int:
        if word not in self.names:
            raise ValueError(f"no joint {word!r}; joints: {', '.join(self.names)} ({HELP})")
        return self.names.index(word)

    def _zero(self) -> np.ndarray:
        """The zero pose (every joint at 0; a joint whose range excludes 0 at its nearest end)."""
        return np.clip(np.zeros(len(self.names)), self.range[:, 0], self.range[:, 1])

    # -- commands
    def run(self, line: str) -> str:
        """Carry out one command line; returns the answer (``ValueError`` for a bad command, one line)."""
        words = line.replace(",", " ").split()
        if not words:
            raise ValueError(HELP)
        with self._lock:
            cmd = words[0].lower()
            if cmd == "help":
                return HELP
            if cmd == "zero" and len(words) == 1:
                return self._hold(self._zero(), "the arm in its zero pose")
            if [w.lower() for w in words] in (["let", "go"], ["release"]):
                self.hand.release()
                return "hand: let go of the arm"
            if cmd == "where" and len(words) == 1:
                q = self.world.snapshot().q
                return "hand: " + ", ".join(f"{n} {self._show(i, float(q[i]))}" for i, n in enumerate(self.names))
            if cmd == "sweep":
                return self._sweep([self._joint(w) for w in words[1:]] or list(range(len(self.names))))
            return self._pose(words)

    def _pose(self, words: list[str]) -> str:
        if len(words) % 2:
            raise ValueError(f"unknown hand command {' '.join(words)!r}; {HELP}")
        goal = self.hand.goal()
        said = []
        for name, text in zip(words[::2], words[1::2]):
            i = self._joint(name)
            try:
                v = float(text.removesuffix(self._unit(i)))
            except ValueError:
                raise ValueError(f"bad angle for {name}: {text!r} (a number of {self._unit(i)})") from None
            q = self._to_si(i, v)
            lo, hi = self.range[i]
            if not (math.isfinite(v) and lo <= q <= hi):
                raise ValueError(f"{name} {text}: out of its range, {self._show(i, lo)} to {self._show(i, hi)}")
            goal[i] = q
            said.append(f"{name} at {self._show(i, q)}")
        return self._hold(goal, ", ".join(said))

    def _hold(self, goal: np.ndarray, what: str) -> str:
        self.hand.move_to(goal)
        short = self._wait(goal)
        if short:
            return f"hand: could not get there: {short}"
        return f"hand: holding {what}"

    def _wait(self, goal: np.ndarray, *, pushing: Sequence[int] = ()) -> str:
        """Wait until the physics is at ``goal`` and still; returns "" or what stopped short, with the
        likely reason. Given ``pushing``, only those joints are watched, and only until they are still
        (wherever they stopped: at an end, or against something)."""
        ramp = self.hand._ramp
        assert ramp is not None
        end_move = ramp.t0 + ramp.duration
        deadline = time.monotonic() + (ramp.duration + SETTLE_TIMEOUT) / max(self._real_time_factor(), 1e-3) + 1.0
        push = np.zeros(len(goal), dtype=bool)
        push[list(pushing)] = True
        while True:
            snap = self.world.snapshot()
            err = np.abs(np.asarray(snap.q) - goal)
            g = np.abs(np.asarray(self.world.transmission))
            still = np.abs(np.asarray(snap.qd)) * g < STILL_SPEED
            there = (err * g < HOLD_TOLERANCE) | push
            if push.any():
                there |= ~push
                still |= ~push
            if snap.t >= end_move and bool(np.all(still & there)):
                return ""
            if snap.t >= end_move + SETTLE_TIMEOUT or time.monotonic() > deadline:
                bad = [i for i in range(len(goal)) if not there[i] or not still[i]]
                held = [self.names[i] for i in bad if snap.torque_enabled[i]]
                why = (f"servo torque is on ({', '.join(held)}): `armctl torque off` lets the hand move it"
                       if held else "something is in the way, or the arm is still moving")
                return "; ".join(f"{self.names[i]} at {self._show(i, float(snap.q[i]))}, wanted "
                                 f"{self._show(i, float(goal[i]))}" for i in bad) + f" ({why})"
            time.sleep(0.01)

    def _real_time_factor(self) -> float:
        stats = getattr(self.world, "stats", None)
        return float(getattr(stats, "real_time_factor", 0.0) or 1.0)

    def _dwell(self) -> None:
        t0 = self.world.snapshot().t
        deadline = time.monotonic() + SWEEP_DWELL / max(self._real_time_factor(), 1e-3) + 1.0
        while self.world.snapshot().t < t0 + SWEEP_DWELL and time.monotonic() < deadline:
            time.sleep(0.01)

    # -- a sweep that keeps the arm off the floor and itself, as a person folds the arm out of the way
    def _collides(self, q: np.ndarray) -> bool:
        d = self._data
        d.qpos[self._qadr] = q
        mujoco.mj_forward(self.world.model, d)
        return any(d.contact[k].dist < -1e-3 for k in range(d.ncon))

    def _free(self, a: np.ndarray, b: np.ndarray) -> bool:
        steps = max(2, int(float(np.max(np.abs(b - a))) / 0.05) + 1)
        return not any(self._collides(a + s * (b - a)) for s in np.linspace(0.0, 1.0, steps))

    def _clear_pose(self, base: np.ndarray, i: int, end: float) -> np.ndarray:
        """A pose of the other joints (the fewest changed from ``base``) from which joint i reaches ``end``
        without touching anything; ``base`` itself if nothing better is found."""
        there = base.copy()
        there[i] = end
        if self._collides(base) or self._free(base, there):
            return base
        others = [j for j in range(len(base)) if j != i and math.isfinite(self.range[j][0])]
        values = {j: [v for v in (math.radians(a) for a in (45, -45, 90, -90))
                      if self.range[j][0] <= v <= self.range[j][1]] for j in others}
        singles = [((j, v),) for j in others for v in values[j]]
        pairs = [((j, v), (k, w)) for a, j in enumerate(others) for k in others[a + 1:]
                 for v in values[j] for w in values[k]]
        for change in singles + pairs:
            fold = base.copy()
            for j, v in change:
                fold[j] = v
            reach = fold.copy()
            reach[i] = end
            if self._free(base, fold) and self._free(fold, reach):
                return fold
        return base

    def _sweep(self, joints: list[int]) -> str:
        held = self.hand.goal()
        base = self._zero()  # each joint swept from the zero pose: the arm stands clear of the floor
        notes = []
        self.hand.move_to(base)
        for i in joints:
            lo, hi = self.range[i]
            if not (math.isfinite(lo) and math.isfinite(hi)):
                notes.append(f"{self.names[i]} has no ends (unlimited): skipped")
                continue
            push = PUSH_PAST_STOP / abs(float(self.world.transmission[i]))
            for end, beyond in ((lo, lo - push), (hi, hi + push)):
                fold = self._clear_pose(base, i, end)
                if fold is not base:
                    self.hand.move_to(fold)
                goal = fold.copy()
                goal[i] = beyond
                self.hand.move_to(goal)
                short = self._wait(goal, pushing=[i])
                q = float(self.world.snapshot().q[i])
                if short:
                    notes.append(short)
                elif abs(q - end) * abs(float(self.world.transmission[i])) > PUSH_PAST_STOP:
                    notes.append(f"{self.names[i]} stopped at {self._show(i, q)}, short of its end "
                                 f"{self._show(i, end)} (something is in the way)")
                self._dwell()
                if fold is not base:
                    back = fold.copy()
                    back[i] = base[i]
                    self.hand.move_to(back)
                    self._wait(back)
                self.hand.move_to(base)
        self.hand.move_to(held)
        short = self._wait(held)
        if short:
            notes.append(short)
        done = ", ".join(self.names[i] for i in joints)
        return f"hand: moved {done} to both ends and back" + (f"; {'; '.join(notes)}" if notes else "")
