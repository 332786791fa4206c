"""The control loop's state and its cycle: read, check, write (``controller.loop`` runs it).

``Loop`` holds one move's state; each ``_cycle`` waits for its deadline, reads the servos' state,
checks tracking and status, and writes the next goal. The module docstring of ``controller.loop``
says what each safety check does and why.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable

import numpy as np
from numpy.typing import ArrayLike

from armctl.controller.loop_types import Cycle, History, MoveReport, OnlineSource, Phase, TrackingError
from armctl.controller.trajectory import Trajectory
from armctl.drivers.base import ServoBus, ServoStatus
from armctl.models.errors import ArmError, CommError, ServoFault

# A settle with ``tip_distance`` trims until the tip, by FK of the encoder readings, is this close
# to the goal's [m]: inside a 1 mm tolerance with room for the readings, each up to half a tick
# (0.77 mrad on 4096-tick servos, 0.15 mm at 0.2 m) from the truth (at 0.5 mm one Koch move in
# about a hundred ended 1.002 mm off in physics); much tighter (0.25 mm) and the trim hunts a
# joint's static friction tick by tick (the Koch's XL430 pan sticks within ~5 mrad) until the
# settle times out.
TIP_TOLERANCE = 4e-4
READ_SHARE = 0.8  # of a period, the longest a cycle waits for the servos' state (the write follows)
STATUS_SHARE = 0.4  # of a period, the longest a status poll's read waits
STALL_STEPS = 2.0  # periods the plan's clock advances at most in one cycle (a stall delays the move, never jumps it)
MISSED_READS = 4  # reads in a row a servo must miss, besides the silence bound, before it is named silent
SILENCE_CAP = 1.4  # of the silence bound: a servo silent this long is named however few reads it missed


class Interrupted(Exception):
    """stop_event was set: handled like Ctrl-C."""


class Loop:
    """State of one ``loop.run`` / ``loop.run_online``; the options' defaults are here, their meaning
    in ``loop.run``'s docstring."""

    def __init__(
        self,
        bus: ServoBus,
        trajectory: Trajectory | None,
        *,
        online: OnlineSource | None = None,
        rate_hz: float = 100.0,
        max_tracking_error: float | ArrayLike = 0.2,
        tracking_timeout: float = 0.25,
        tracking_window: float = 0.1,
        max_step: float | ArrayLike = 0.05,
        settle_tolerance: float = 0.005,
        settle_velocity: float = 0.05,
        settle_timeout: float = 2.0,
        trim_time: float | None = 0.15,
        max_trim: float = 0.1,
        goal_offset: Callable[[np.ndarray], np.ndarray] | None = None,
        tip_distance: Callable[[np.ndarray], float] | None = None,
        tip_tolerance: float = TIP_TOLERANCE,
        stop_time: float = 0.3,
        status_every: float | None = 0.5,
        on_cycle: Callable[[Cycle], None] | None = None,
        stop_event: threading.Event | None = None,
        keep_held: ArrayLike | None = None,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        if not (rate_hz > 0 and math.isfinite(rate_hz)):
            raise ValueError(f"rate_hz must be positive, got {rate_hz!r}")
        period = 1.0 / rate_hz
        self.bus = bus
        self.traj = trajectory
        self.period = period
        n = len(bus.servos)
        self.n = n
        self.max_err = np.broadcast_to(np.asarray(max_tracking_error, dtype=float), (n,))
        self.max_step = np.broadcast_to(np.asarray(max_step, dtype=float), (n,))
        if np.any(self.max_step <= 0) or np.any(self.max_err <= 0):
            raise ValueError("max_step and max_tracking_error must be positive")
        self.tracking_timeout = tracking_timeout
        self.settle_tolerance, self.settle_velocity, self.settle_timeout = settle_tolerance, settle_velocity, settle_timeout
        self.trim_time, self.max_trim = trim_time, max_trim
        self.trim = np.zeros(n)
        self.goal_offset, self.tip_distance, self.tip_tolerance = goal_offset, tip_distance, tip_tolerance
        self.at_limit = np.zeros(n, dtype=bool)  # the last goal sent was clipped onto a limit ...
        self.clip_dir = np.zeros(n)  # ... in this direction (+1: it wanted beyond the upper limit)
        self.stop_time, self.status_every = stop_time, status_every
        self.on_cycle, self.stop_event = on_cycle, stop_event
        self.clock, self.sleep = clock, sleep
        self.online = online
        if trajectory is None:  # an online source: its goal is known once it has started (prepare)
            self.goal = np.zeros(n)
        else:
            self.goal = np.asarray(trajectory.sample(trajectory.duration), dtype=float)
            if self.goal.shape != (n,):
                raise ValueError(f"trajectory has {self.goal.shape} joints, the bus {n}")
        # Wanted positions over the tracking window, newest last (the servo lags its goal).
        self.recent_cmd: deque[np.ndarray] = deque(maxlen=max(1, round(tracking_window / period)) + 1)
        # Measured positions over ~0.1 s, for a velocity estimate when the bus reports none.
        self.recent_meas: deque[tuple[float, np.ndarray]] = deque(maxlen=max(2, round(0.1 / period) + 1))
        self.times: list[float] = []
        self.desired: list[np.ndarray] = []
        self.commanded: list[np.ndarray] = []
        self.measured: list[np.ndarray] = []
        self.cycles = 0
        self.overruns = 0
        self.clipped = 0
        self.max_tracking = 0.0
        self.over_since = np.full(n, np.nan)  # when each joint's tracking error went over, or NaN
        self.retries0 = bus.stats.retries
        self.t0 = 0.0
        self.deadline = 0.0
        self.plan_t = 0.0  # the plan's clock [s]: time since t0, less what stalls held back
        self.plan_step = period  # how far the plan's clock moved at the last cycle [s]
        self.last_now = 0.0
        self.next_status = math.inf
        self.cmd = np.zeros(n)
        self.sent = np.zeros(n)  # the goal the servos have now [rad]: the step limit's reference
        self.prev_cmd = np.zeros(n)
        self.meas = np.zeros(n)
        self.velocities: np.ndarray | None = None  # as last reported by the bus, if it does
        # Missed samples: which joints this cycle's read gave fresh data for, and since when each has none.
        self.fresh = np.ones(n, dtype=bool)
        self.last_fresh: np.ndarray | None = None  # monotonic [s] of each joint's last fresh sample
        self.missed = np.zeros(n, dtype=int)  # reads in a row without fresh data, per joint
        self.stale_timeout = bus.retry_policy.silence  # [s] a joint may go without fresh data
        self.status_pending: set[int] = set()  # servo ids the poll that is due has not heard from yet
        self.keep_held = np.zeros(n, dtype=bool) if keep_held is None else np.asarray(keep_held, dtype=bool)
        self.held_offset = np.zeros(n)  # [rad] a held goal kept, less the present position (see run's keep_held)

    # ---------------------------------------------------------------- setup
    def prepare(self, start_tolerance: float) -> None:
        """Refuse to start on a servo fault, torque off, or a trajectory that starts elsewhere."""
        bus = self.bus
        statuses = bus.status()
        self._raise_on_fault(statuses, when="before the move; nothing was moved")
        off = [s for s in statuses if s.torque_enabled is False]
        if off:
            names = ", ".join(f"servo {s.id} ({s.joint})" for s in off)
            raise ArmError(f"torque is off on {names}: enable it (armctl torque on) before a move; nothing was moved")
        present = bus.read_positions()
        gap = np.zeros(self.n) if self.traj is None else np.abs(np.asarray(self.traj.sample(0.0)) - present)
        j = int(np.argmax(gap))
        if gap[j] > start_tolerance:
            raise ArmError(
                f"the trajectory starts {gap[j]:.3f} rad from where {bus.joint_names[j]!r} is "
                f"(tolerance {start_tolerance:.3f} rad): plan it from the present position; nothing was moved"
            )
        self.cmd = np.clip(present, bus.lower, bus.upper)
        self.prev_cmd = self.cmd.copy()
        held = bus.held_goals()  # servos with torque on hold these goals, not where they are
        self.sent = self.cmd.copy() if held is None else np.where(np.isfinite(held), held, self.cmd)
        if self.traj is None:  # an online source: the joints kept held are the caller's to name
            still = np.ones(self.n, dtype=bool)
        else:
            still = np.abs(np.asarray(self.traj.sample(self.traj.duration)) - np.asarray(self.traj.sample(0.0))) < 1e-12
        if held is not None:
            keep = self.keep_held & still & np.isfinite(held)
            self.held_offset = np.where(keep, np.asarray(held, dtype=float) - self.cmd, 0.0)
        self.meas = present
        self.recent_cmd.append(self.cmd.copy())
        if self.online is not None:
            self.online.start(self.cmd.copy())
            self.goal = self._online_goal()
        self.t0 = self.clock()
        self.deadline = self.t0
        self.last_now = self.t0
        if self.status_every:
            self.next_status = self.t0 + self.status_every

    # ---------------------------------------------------------------- phases
    def stream(self) -> bool:
        """Move phase then settle phase; True once settled, False on settle timeout."""
        t = self._follow() if self.online is not None else self._move()
        t_settle = t
        while True:
            if self._settled():
                return True
            if t - t_settle >= self.settle_timeout:
                return False
            self._update_trim()
            t = self._cycle("settle", lambda t: self.goal)

    def _move(self) -> float:
        """The trajectory's cycles; returns the plan time [s] of the last."""
        assert self.traj is not None
        duration = self.traj.duration
        t = -math.inf
        while t < duration:  # the cycle at or past the end commands the goal itself
            t = self._cycle("move", lambda t: self.traj.sample(min(t, duration)))
        return t

    def _follow(self) -> float:
        """The online source's cycles, until it is done; returns the plan time [s] of the last."""
        source = self.online
        assert source is not None

        def wanted(t: float) -> np.ndarray:
            q = np.asarray(source.sample(t), dtype=float)
            self.goal = self._online_goal()
            return q

        t = self._cycle("move", wanted)  # one at least: the settle phase judges what a cycle has read
        while not source.done(t):
            t = self._cycle("move", wanted)
        return t

    def _online_goal(self) -> np.ndarray:
        assert self.online is not None
        goal = np.asarray(self.online.goal, dtype=float)
        if goal.shape != (self.n,):
            raise ValueError(f"the online source has {goal.shape} joints, the bus {self.n}")
        return goal

    def decelerate(self) -> None:
        """Ramp the commanded velocity down to zero over stop_time, then hold there."""
        # The last commanded velocity [rad/s], over the plan time the last step spanned: after a late
        # cycle the step spans more than a period, and dividing by the period would start the stop faster.
        v = (self.cmd - self.prev_cmd) / max(self.plan_step, self.period)
        steps = max(1, math.ceil(self.stop_time / self.period))
        for k in range(1, steps + 1):
            step = v * self.period * (1.0 - k / steps)
            target = self.cmd + step
            self._cycle("stop", lambda t, target=target: target, allow_stop=False)

    # ---------------------------------------------------------------- a cycle
    def _cycle(self, phase: Phase, desired: Callable[[float], np.ndarray], *, allow_stop: bool = True) -> float:
        """One cycle: read, check, write the goal ``desired(plan time)``; returns the plan time [s]."""
        if allow_stop and self.stop_event is not None and self.stop_event.is_set():
            raise Interrupted
        now = self._wait()
        t = now - self.t0
        self.plan_step = min(now - self.last_now, STALL_STEPS * self.period)
        self.plan_t += self.plan_step
        self.last_now = now
        self._read(now, t)
        self._check_tracking(now, t)
        self._poll_status(now, t)

        want = np.asarray(desired(self.plan_t), dtype=float)
        step = want - self.cmd
        clipped = np.clip(step, -self.max_step, self.max_step)
        if np.any(clipped != step):
            self.clipped += 1
        # The trajectory is inside the limits by construction; the clip only absorbs round-off.
        cmd = np.clip(self.cmd + clipped, self.bus.lower, self.bus.upper)
        sent = self._send(cmd)
        self.prev_cmd, self.cmd = self.cmd, cmd
        self.recent_cmd.append(cmd)

        self.cycles += 1
        self.times.append(t)
        self.desired.append(cmd)
        self.commanded.append(sent)
        self.measured.append(self.meas)
        if self.on_cycle is not None:
            distance = float(np.max(np.abs(self.meas - self.goal)))
            self.on_cycle(Cycle(self.cycles - 1, t, phase, sent, self.meas, self.goal, distance))
        return self.plan_t

    def _read(self, now: float, t: float) -> None:
        """This cycle's state: fresh joints update ``meas``; the others keep their last value, marked not
        fresh (NaN velocity, so trim and settling leave them alone). CommError once one has had no fresh
        data for ``stale_timeout``."""
        if self.last_fresh is None:
            self.last_fresh = np.full(self.n, self.t0)  # prepare() read every joint just before t0
        try:
            sample = self.bus.sample(READ_SHARE * self.period)
        except ServoFault:
            self._hold_present()  # some drivers report a latched error on the read itself
            raise
        fresh = np.asarray(sample.fresh, dtype=bool)
        self.fresh = fresh
        self.meas = np.where(fresh, np.asarray(sample.state.positions, dtype=float), self.meas)
        self.last_fresh = np.where(fresh, now, self.last_fresh)
        self.recent_meas.append((now, self.meas))
        self.velocities = sample.state.velocities
        if fresh.all():
            return
        if self.velocities is None:
            self.velocities = self._speeds()  # from the positions (stale joints' own values repeat)
        self.velocities = np.where(fresh, self.velocities, np.nan)
        self.missed = np.where(fresh, 0, self.missed + 1)
        age = now - self.last_fresh
        # Silent for the bound, and asked often enough meanwhile that ~10 % lost replies cannot explain it
        # (a stall of this process on a loaded host leaves few reads in the bound); past SILENCE_CAP of
        # the bound a servo is named whatever the count, so a silent servo is still named within 150 ms.
        over = ((age > self.stale_timeout) & (self.missed >= MISSED_READS)) | (age > SILENCE_CAP * self.stale_timeout)
        if over.any():
            self._hold_present()  # fresh joints stop where they are, the stale one keeps the plan's position
            e = sample.error
            ids = self.bus.ids
            named = e is not None and e.servo_id in ids and over[ids.index(e.servo_id)]
            j = ids.index(e.servo_id) if named else int(np.argmax(age))  # all stale at once: the one the bus named
            sid = ids[j]
            raise CommError(
                f"servo {sid} ({self.bus.joint_names[j]}) sent no valid state for {age[j] * 1000:.0f} ms "
                f"(bound {self.stale_timeout * 1000:.0f} ms) at {t:.2f} s into the move: {e}",
                servo_id=sid,
                register=e.register if e is not None else None,
                attempts=e.attempts if e is not None else 0,
            )

    def _poll_status(self, now: float, t: float) -> None:
        """Servo status when due: one bounded read of the servos not yet heard since the poll came due; those
        left out are asked again next cycle (a servo silent for good is named by ``_read``'s bound)."""
        if now < self.next_status:
            return
        if not self.status_pending:
            self.status_pending = set(self.bus.ids)
        statuses = [s for s in self.bus.poll_status(STATUS_SHARE * self.period) if s.id in self.status_pending]
        self.status_pending.difference_update(s.id for s in statuses)
        if not self.status_pending:
            self.next_status += self.status_every * max(1, math.ceil((now - self.next_status) / self.status_every))
        self._raise_on_fault(statuses, when=f"{t:.2f} s into the move")

    def _send(self, q: np.ndarray, *, hold: bool = False) -> np.ndarray:
        """Write the goal for wanted position q [rad]: plus feed-forward and trim, at most max_step
        from the goal sent before (unless ``hold``), inside the limits."""
        goal = q + self.trim + self.held_offset
        if self.goal_offset is not None:
            goal = goal + np.asarray(self.goal_offset(q), dtype=float)
        if not hold:
            goal = self.sent + np.clip(goal - self.sent, -self.max_step, self.max_step)
        wanted = goal
        goal = np.clip(goal, self.bus.lower, self.bus.upper)  # never a goal outside the limits
        self.at_limit = goal != wanted
        self.clip_dir = np.sign(wanted - goal)
        self.bus.write_goals(goal)
        self.sent = goal
        return goal

    def _wait(self) -> float:
        """Sleep until the next deadline on the grid; count and skip overruns. Returns now [s]."""
        now = self.clock()
        if now < self.deadline:
            self.sleep(self.deadline - now)
            now = self.clock()
        late = now - self.deadline
        if late > self.period:
            self.overruns += 1
            self.deadline += self.period * math.floor(late / self.period)  # stay on the grid
        self.deadline += self.period
        return now

    def _check_tracking(self, now: float, t: float) -> None:
        # Distance from each joint to the nearest goal sent over the window: a lagging servo is fine.
        # A joint without fresh data this cycle is not judged on its old value: its verdict stands.
        err = np.min(np.abs(np.stack(self.recent_cmd) - self.meas), axis=0)
        self.max_tracking = max(self.max_tracking, float(np.max(np.where(self.fresh, err, 0.0))))
        over = np.where(self.fresh, err > self.max_err, ~np.isnan(self.over_since))
        self.over_since = np.where(over, np.where(np.isnan(self.over_since), now, self.over_since), np.nan)
        sustained = over & (now - self.over_since >= self.tracking_timeout)
        if not np.any(sustained):
            return
        j = int(np.argmax(np.where(sustained, err, -np.inf)))
        self._hold_present()
        joint = self.bus.joint_names[j]
        raise TrackingError(
            f"{joint!r} (servo {self.bus.ids[j]}) is {err[j]:.3f} rad from its goal, over the "
            f"{self.max_err[j]:.3f} rad limit for {now - self.over_since[j]:.2f} s at {t:.2f} s into the move: "
            "blocked, overloaded or too slow; the arm is holding where it is",
            joint=joint,
            error=float(err[j]),
            threshold=float(self.max_err[j]),
            report=self.report(reached=False, interrupted=False),
        )

    def _raise_on_fault(self, statuses: list[ServoStatus], *, when: str) -> None:
        bad = [s for s in statuses if s.errors]
        if not bad:
            return
        if self.cycles:
            self._hold_present()
        first = bad[0]
        others = "; ".join(f"servo {s.id} ({s.joint}): {', '.join(s.errors)}" for s in bad[1:])
        raise ServoFault(
            f"servo {first.id} ({first.joint}) reports {', '.join(first.errors)} {when}"
            + (f"; also {others}" if others else "")
            + f": check its load and power, then {self.bus.fault_remedy(tuple(s.id for s in bad))}",
            servo_id=first.id,
            errors=first.errors,
        )

    def _hold_present(self) -> None:
        """Best effort: make the present positions the goal so nothing keeps pushing."""
        try:
            # where a joint's position is not fresh, it keeps the plan's position (no goal from an old read)
            hold = np.clip(np.where(self.fresh, self.meas, self.cmd), self.bus.lower, self.bus.upper)
            self._send(hold, hold=True)
            self.cmd = hold
        except ArmError:
            pass

    def _update_trim(self) -> None:
        """Integrate the steady error into the goal sent (an outer I loop around the servo's P loop)."""
        if self.trim_time is None:
            return
        error = self.goal - self.meas
        # Only where a joint has come to rest short of its goal (no wind-up while it still
        # approaches), and not inside a fifth of the tolerance (more than half an encoder
        # tick on the usual 4096-tick servos): there the joint is there, hunting would not help.
        resting = self._speeds() < self.settle_velocity
        error = np.where(resting & (np.abs(error) > self._dead_band()), error, 0.0)
        # no wind-up against a limit: a trim the clip removes from the goal sent does nothing
        error = np.where(np.sign(error) == self.clip_dir, 0.0, error)
        self.trim = np.clip(self.trim + error * (self.period / self.trim_time), -self.max_trim, self.max_trim)

    def _dead_band(self) -> float:
        """|goal - measured| [rad] below which a joint counts as on its goal (the trim leaves it)."""
        return 0.2 * self.settle_tolerance

    def _trim_done(self) -> bool:
        """Nothing the trim can still correct: each joint on its goal, or its trim at its
        maximum, or its goal sent clipped onto a limit."""
        if self.trim_time is None:
            return True
        error = self.goal - self.meas
        on_goal = np.abs(error) <= self._dead_band()
        saturated = (np.abs(self.trim) >= self.max_trim) & (np.sign(error) == np.sign(self.trim))
        blocked = np.sign(error) == self.clip_dir
        return bool(np.all(on_goal | saturated | blocked))

    def _speeds(self) -> np.ndarray:
        """|velocity| per joint [rad/s]: as the bus reports it, else over the last ~0.1 s of positions."""
        if self.velocities is not None:
            return np.abs(np.asarray(self.velocities, dtype=float))
        (t_a, q_a), (t_b, q_b) = self.recent_meas[0], self.recent_meas[-1]
        if t_b - t_a <= 0:
            return np.full(self.n, np.inf)
        return np.abs(q_b - q_a) / (t_b - t_a)

    def _settled(self) -> bool:
        if not np.array_equal(self.cmd, self.goal):
            return False  # the step limit has not caught up yet
        if np.max(np.abs(self.meas - self.goal)) >= self.settle_tolerance:
            return False
        if not np.max(self._speeds()) < self.settle_velocity:
            return False
        if self.tip_distance is None:
            return True
        return self.tip_distance(self.meas) < self.tip_tolerance or self._trim_done()

    def report(self, *, reached: bool, interrupted: bool) -> MoveReport:
        n = self.n
        history = History(
            np.array(self.times),
            np.array(self.desired).reshape(-1, n),
            np.array(self.commanded).reshape(-1, n),
            np.array(self.measured).reshape(-1, n),
        )
        return MoveReport(
            reached=reached,
            interrupted=interrupted,
            cycles=self.cycles,
            overruns=self.overruns,
            clipped_steps=self.clipped,
            duration=self.times[-1] if self.times else 0.0,
            max_tracking_error=self.max_tracking,
            final_joint_error=float(np.max(np.abs(self.meas - self.goal))),
            goal=self.goal,
            final_positions=self.meas,
            trim=self.trim.copy(),
            retries=self.bus.stats.retries - self.retries0,
            history=history,
            at_limit=self.at_limit.copy(),
            trim_saturated=(np.abs(self.trim) >= self.max_trim) if self.trim_time is not None else np.zeros(n, dtype=bool),
            tip_error=float(self.tip_distance(self.meas)) if self.tip_distance is not None else math.nan,
        )

