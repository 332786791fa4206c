"""The control loop against a kinematic servo model on a simulated clock.

``KinematicBus`` is a ServoBus whose joints physically follow their goals:
first-order tracking (time constant ``tau``) with a velocity limit, integrated
in 1 ms steps on the simulated clock, 4096-tick encoders, and bus transactions
that take time. Faults are physical too: a wall that blocks a joint, a servo
that reports overload and drops torque, reads that go unanswered. Every
assertion is about where the joints went, what was sent, and on which cycle.
Tests against the MuJoCo-backed SimDriver are at the end.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

import numpy as np
import pytest

from armctl.controller.loop import run
from armctl.controller.loop_cycle import STALL_STEPS, TIP_TOLERANCE
from armctl.controller.loop_types import Cycle, MoveReport, TrackingError
from armctl.controller.trajectory import JointLimits, JointTrajectory, plan_joint_move
from armctl.drivers.base import JointState, RetryPolicy, ServoBus, ServoSpec, ServoStatus
from armctl.drivers.calibration import JointCalibration
from armctl.models.errors import ArmError, CommError, ServoFault

NAMES = ("shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll")
LOWER = np.array([-1.9, -1.7, -1.69, -1.65, -2.7])
UPPER = -LOWER
RAD_PER_TICK = 2 * math.pi / 4096


class Clock:
    """Simulated monotonic clock; ``sleep`` advances it (plus an optional oversleep)."""

    def __init__(self, *, oversleep: float = 0.0, seed: int = 0) -> None:
        self.t = 1000.0
        self.oversleep = oversleep
        self.rng = np.random.default_rng(seed)
        self.interrupt_at: float | None = None  # Ctrl-C arrives while sleeping past this time

    def __call__(self) -> float:
        return self.t

    def sleep(self, dt: float) -> None:
        wake = self.t + dt + (self.rng.uniform(0, self.oversleep) if self.oversleep else 0.0)
        if self.interrupt_at is not None and wake >= self.interrupt_at:
            self.t = max(self.t, self.interrupt_at)
            self.interrupt_at = None
            raise KeyboardInterrupt
        self.t = wake

    def spend(self, dt: float) -> None:
        self.t += dt


class KinematicBus(ServoBus):
    """Servos as first-order position trackers with a velocity limit, on a simulated clock.

    tau: tracking time constant [s]; vmax: velocity limit [rad/s]; latency: time
    each bus transaction takes [s] (the clock advances by it).
    """

    def __init__(
        self,
        clock: Clock,
        q0: np.ndarray,
        *,
        tau: float = 0.03,
        vmax: float = 4.0,
        latency: float = 0.001,
        retry: RetryPolicy = RetryPolicy(),
    ) -> None:
        servos = [
            ServoSpec(name, i + 1, "sts3215", JointCalibration(2048, 1, float(lo), float(hi)))
            for i, (name, lo, hi) in enumerate(zip(NAMES, LOWER, UPPER))
        ]
        super().__init__(servos, retry=retry)
        self.clock = clock
        self.q = np.array(q0, dtype=float)
        self.goal = self.q.copy()
        self.tau, self.vmax, self.latency = tau, vmax, latency
        self.t_phys = clock()
        self.torque_on = np.ones(len(servos), bool)
        self.errors: list[tuple[str, ...]] = [() for _ in servos]
        self.faults: list[tuple[float, int, str]] = []  # (time, joint index, error word)
        self.walls: dict[int, float] = {}  # joint index -> position it cannot pass (going up)
        self.offset = np.zeros(len(servos))  # steady error, e.g. sag under load [rad]
        self.unanswered_reads = 0
        self.fault_on_read = False  # report latched errors on reads too, as the serial drivers do
        self.slow_reads: dict[int, float] = {}  # read number -> extra time it takes [s]
        self.reads = 0
        self.goals_written: list[np.ndarray] = []

    def _connect(self) -> None:
        pass

    def _disconnect(self) -> None:
        pass

    def _advance(self) -> None:
        now = self.clock()
        while self.t_phys < now:
            h = min(1e-3, now - self.t_phys)
            self.t_phys += h
            for t, i, err in self.faults:
                if t <= self.t_phys and err not in self.errors[i]:
                    self.errors[i] += (err,)
                    self.torque_on[i] = False  # an overload shuts the servo's torque off
            target = self.goal + self.offset
            v = np.clip((target - self.q) / self.tau, -self.vmax, self.vmax) * self.torque_on
            self.q = self.q + v * h
            for i, wall in self.walls.items():
                self.q[i] = min(self.q[i], wall)

    def _read_state(self) -> JointState:
        def once() -> JointState:
            self.reads += 1
            self.clock.spend(self.latency + self.slow_reads.get(self.reads, 0.0))
            if self.unanswered_reads:
                self.unanswered_reads -= 1
                raise CommError("no status packet", servo_id=3, register="Present_Position")
            self._advance()
            bad = [i for i, e in enumerate(self.errors) if e]
            if self.fault_on_read and bad:
                i = bad[0]
                raise ServoFault(f"servo {i + 1} reports {', '.join(self.errors[i])}", servo_id=i + 1, errors=self.errors[i])
            return JointState(np.rint(self.q / RAD_PER_TICK) * RAD_PER_TICK)

        return self._retry("sync read", once, register="Present_Position")

    def _write_goals(self, q: np.ndarray) -> None:
        self.clock.spend(self.latency)
        self._advance()
        self.goal = q.copy()
        self.goals_written.append(q.copy())

    def _set_torque(self, enabled: bool) -> None:
        self._advance()
        self.torque_on[:] = enabled

    def _status(self) -> list[ServoStatus]:
        self.clock.spend(self.latency)
        self._advance()
        return [
            ServoStatus(s.joint, s.id, self.errors[i], 12.0, 35.0, bool(self.torque_on[i]))
            for i, s in enumerate(self.servos)
        ]

    def _reboot(self, ids: tuple[int, ...]) -> None:
        pass

    def coast(self, seconds: float) -> None:
        """Let the physics run on with no commands."""
        self.clock.spend(seconds)
        self._advance()


LIMITS = JointLimits(LOWER, UPPER, np.full(5, 2.0), np.full(5, 8.0), NAMES)
Q0 = np.array([0.0, -0.5, 0.8, 0.3, 0.0])
Q1 = np.array([0.8, 0.2, -0.4, -0.6, 1.2])


def setup(**bus_kw) -> tuple[Clock, KinematicBus, JointTrajectory]:
    clock = Clock(oversleep=bus_kw.pop("oversleep", 0.0))
    bus = KinematicBus(clock, Q0, **bus_kw)
    bus.open()
    return clock, bus, plan_joint_move(Q0, Q1, LIMITS)


def go(clock: Clock, bus: KinematicBus, traj, **kw) -> MoveReport:
    return run(bus, traj, clock=clock, sleep=clock.sleep, **kw)


# ------------------------------------------------------------ a normal move
def test_move_reaches_the_goal_and_streams_the_trajectory():
    clock, bus, traj = setup()
    report = go(clock, bus, traj)

    assert report.reached and not report.interrupted
    np.testing.assert_allclose(bus.q, Q1, atol=0.01)  # where the joints physically are
    assert report.final_joint_error < 0.01
    np.testing.assert_array_equal(bus.goal, Q1)  # the last goal sent is the goal, exactly
    h = report.history
    assert h.times.shape == (report.cycles,) and h.commanded.shape == h.measured.shape == (report.cycles, 5)
    # Every goal sent was the trajectory at the cycle's time, inside the limits.
    np.testing.assert_allclose(h.commanded, traj.sample(h.times), atol=1e-12)
    assert np.all(h.commanded >= LOWER) and np.all(h.commanded <= UPPER)
    # 100 Hz for the trajectory, then a short settle.
    assert traj.duration * 100 <= report.cycles <= traj.duration * 100 + 50
    assert report.overruns == 0 and report.clipped_steps == 0 and report.retries == 0
    assert 0 < report.max_tracking_error < 0.05


def test_ticks_stay_on_the_grid_with_a_sleep_that_oversleeps():
    # sleep() wakes up to 4 ms late each time; deadlines must not drift by that.
    clock, bus, traj = setup(oversleep=0.004)
    report = go(clock, bus, traj)
    offsets = report.history.times - np.arange(report.cycles) * 0.01
    assert offsets.min() >= 0.0 and offsets.max() < 0.004 + 1e-9
    assert report.overruns == 0


def test_a_tick_more_than_a_period_late_counts_as_an_overrun_and_the_grid_is_kept():
    clock, bus, traj = setup()
    # The reads of cycles 19 and 59 take 25 ms and 45 ms (read 1 is the one before the move).
    bus.slow_reads = {21: 0.025, 61: 0.045}
    report = go(clock, bus, traj)
    assert report.overruns == 2 and report.reached
    t = report.history.times
    late = np.flatnonzero(np.diff(t) > 0.0101)
    assert late.tolist() == [19, 59]
    # skipped grid points, never a burst of catch-up cycles, and back on the 10 ms grid
    phase = np.mod(t + 0.0005, 0.01) - 0.0005
    assert np.all(np.abs(phase[late + 2]) < 1e-9)
    slots = np.floor(t / 0.01 + 1e-6)
    assert np.all(np.diff(slots) >= 1)  # at most one cycle per grid slot


def test_a_stall_of_the_host_delays_the_move_instead_of_jumping_it():
    """A read that takes 0.2 s (this process stalled on a loaded host): the goals that follow go on from
    where the plan was, at most STALL_STEPS periods' worth of plan per cycle, never a goal 0.2 s ahead
    that the servos would rush to (the step limit alone would allow one here)."""
    clock, bus, traj = setup()
    bus.slow_reads = {41: 0.2}
    report = go(clock, bus, traj, max_step=1.0)
    assert report.reached
    t = np.linspace(0.0, traj.duration, 2001)
    per_period = np.max(np.abs(traj.sample(t + 0.01) - traj.sample(t)))  # the plan's largest step [rad]
    steps = np.max(np.abs(np.diff(report.history.commanded, axis=0)), axis=1)
    assert steps.max() <= STALL_STEPS * per_period + 1e-9, (steps.max(), per_period)
    # the plan's clock was held back by the stall: the move took it longer
    assert report.history.times[-1] >= traj.duration + 0.2 - STALL_STEPS * 0.01 - 1e-9


def test_steps_larger_than_max_step_are_clipped_and_counted():
    clock, bus, traj = setup(vmax=20.0)
    fast = plan_joint_move(Q0, Q1, JointLimits(LOWER, UPPER, np.full(5, 20.0), np.full(5, 400.0)))
    report = go(clock, bus, fast, max_step=0.03)
    steps = np.abs(np.diff(np.vstack([Q0, report.history.commanded]), axis=0))
    assert steps.max() <= 0.03 + 1e-12
    assert report.clipped_steps > 0 and report.reached
    np.testing.assert_allclose(bus.q, Q1, atol=0.01)


def test_on_tick_sees_elapsed_time_and_distance_to_goal():
    clock, bus, traj = setup()
    seen: list[Cycle] = []
    report = go(clock, bus, traj, on_cycle=seen.append)
    assert len(seen) == report.cycles
    assert [s.phase for s in seen[:3]] == ["move"] * 3 and seen[-1].phase == "settle"
    assert seen[0].distance == pytest.approx(np.abs(Q1 - Q0).max(), abs=1e-3)
    assert seen[-1].distance < 0.01
    assert seen[-1].elapsed == pytest.approx(report.duration)


# ------------------------------------------------------------ things going wrong
def test_a_blocked_joint_stops_the_move_with_a_tracking_error():
    clock, bus, traj = setup()
    bus.walls = {1: -0.2}  # shoulder_lift heads from -0.5 to 0.2 and hits an obstacle at -0.2
    with pytest.raises(TrackingError, match=r"'shoulder_lift' \(servo 2\) is 0\.\d+ rad from its goal") as info:
        go(clock, bus, traj, max_tracking_error=0.1, tracking_timeout=0.2)
    err = info.value
    assert err.joint == "shoulder_lift" and err.error > 0.1
    assert bus.q[1] == pytest.approx(-0.2)
    # It stopped pushing: the goal now is where the arm is, not on the far side of the wall.
    np.testing.assert_allclose(bus.goal, bus.q, atol=2 * RAD_PER_TICK + 0.02)
    assert abs(bus.goal[1] - (-0.2)) < 0.01
    assert not err.report.reached and err.report.duration < traj.duration
    bus.coast(1.0)
    assert bus.q[1] == pytest.approx(-0.2, abs=0.01)


def test_a_servo_fault_during_the_move_stops_it_naming_the_servo():
    clock, bus, traj = setup()
    t0 = clock.t
    bus.faults = [(t0 + 0.4, 2, "overload")]  # elbow_flex, servo 3
    with pytest.raises(ServoFault, match=r"servo 3 \(elbow_flex\) reports overload") as info:
        go(clock, bus, traj, status_every=0.25)
    assert info.value.servo_id == 3 and info.value.errors == ("overload",)
    # seen at the next status poll after the fault (0.5 s), not at the end of the move
    assert 0.4 <= info.value.report.duration <= 0.5 + 0.02
    q_stop = bus.q.copy()
    bus.coast(1.0)
    np.testing.assert_allclose(bus.q, q_stop, atol=0.005)  # the others hold instead of moving on


def test_a_fault_reported_by_a_read_holds_the_arm_too():
    clock, bus, traj = setup()
    bus.fault_on_read = True
    bus.faults = [(clock.t + 0.4, 2, "overload")]
    with pytest.raises(ServoFault) as info:
        go(clock, bus, traj, status_every=None)
    assert info.value.servo_id == 3
    h = info.value.report.history
    assert h.times[-1] == pytest.approx(0.4, abs=0.011)
    # The read failed, so the servos are told to hold where they were last seen, not the next goal.
    np.testing.assert_allclose(bus.goal, np.clip(h.measured[-1], LOWER, UPPER), atol=1e-12)
    assert np.abs(bus.goal - h.commanded[-1]).max() > 0.01


def test_a_servo_already_in_fault_is_refused_before_anything_moves():
    clock, bus, traj = setup()
    bus.errors[4] = ("overheating",)
    with pytest.raises(ServoFault, match=r"servo 5 \(wrist_roll\) reports overheating before the move; nothing was moved"):
        go(clock, bus, traj)
    assert bus.goals_written == []
    np.testing.assert_array_equal(bus.q, Q0)


def test_torque_off_is_refused():
    clock, bus, traj = setup()
    bus.torque_on[:] = False
    with pytest.raises(ArmError, match=r"torque is off on servo 1 \(shoulder_pan\)"):
        go(clock, bus, traj)
    assert bus.goals_written == []


def test_a_trajectory_planned_from_elsewhere_is_refused():
    clock, bus, traj = setup()
    stale = plan_joint_move(Q0 + [0, 0.3, 0, 0, 0], Q1, LIMITS)
    with pytest.raises(ArmError, match=r"starts 0\.300 rad from where 'shoulder_lift' is"):
        go(clock, bus, stale)
    assert bus.goals_written == []


def test_a_dropped_reply_is_retried_and_counted():
    clock, bus, traj = setup()
    bus.unanswered_reads = 1
    report = go(clock, bus, traj)
    assert report.reached and report.retries == 1


def test_a_servo_that_stops_answering_raises_comm_error_after_bounded_retries():
    clock, bus, traj = setup(retry=RetryPolicy(attempts=3, budget=1.0))
    seen: list[Cycle] = []

    def drop_at_half(cycle: Cycle) -> None:
        seen.append(cycle)
        if cycle.elapsed >= 0.5 and not bus.unanswered_reads:
            bus.unanswered_reads = 10**6

    with pytest.raises(CommError, match=r"sync read failed on servo 3 \(register Present_Position\) after 3 attempts") as info:
        go(clock, bus, traj, on_cycle=drop_at_half)
    assert info.value.attempts == 3 and info.value.servo_id == 3
    assert info.value.report.cycles == len(seen)


# ---------------------------------------------------------------- stopping
def decel_checks(report: MoveReport, bus: KinematicBus, t_stop: float, stop_time: float) -> None:
    assert report.interrupted and not report.reached
    h = report.history
    stop = h.times > t_stop
    # The commanded speed ramps down to zero over the stop cycles, never up.
    speed = np.abs(np.diff(h.commanded, axis=0)).max(axis=1)
    ramp = speed[np.flatnonzero(stop)[0] - 1 :]
    assert np.all(np.diff(ramp) <= 1e-12) and ramp[-1] < 1e-9
    # It stops within what the speed at the stop allows: v * stop_time / 2 for the ramp plus
    # the servo's lag (v * tau) ...
    k = np.flatnonzero(~stop)[-1]
    v = np.abs(h.commanded[k] - h.commanded[k - 1]) / 0.01
    travel = np.abs(bus.q - h.measured[k])
    assert np.all(travel <= v * (stop_time / 2 + bus.tau) + 0.02)
    assert np.all(travel >= v * stop_time / 2 - 0.02)  # a ramp, not a slam
    # ... and stays there.
    q_end = bus.q.copy()
    bus.coast(1.0)
    np.testing.assert_allclose(bus.q, q_end, atol=0.02)
    assert np.abs(bus.q - Q1).max() > 0.1  # it did not carry on to the goal


def test_ctrl_c_decelerates_to_a_halt_and_reports_interrupted():
    clock, bus, traj = setup()
    clock.interrupt_at = clock.t + 0.6
    report = go(clock, bus, traj, stop_time=0.3)
    decel_checks(report, bus, 0.6, 0.3)
    assert report.history.times[-1] == pytest.approx(0.6 + 0.3, abs=0.02)


def test_stop_event_stops_like_ctrl_c():
    clock, bus, traj = setup()
    stop = threading.Event()

    def press_stop(cycle: Cycle) -> None:
        if cycle.elapsed >= 0.6:
            stop.set()

    report = go(clock, bus, traj, stop_event=stop, on_cycle=press_stop, stop_time=0.3)
    decel_checks(report, bus, 0.6, 0.3)


def test_a_joint_that_sags_under_load_is_trimmed_onto_its_goal():
    clock, bus, traj = setup()
    bus.offset[2] = -0.03  # a P-only servo holding a load stops 0.03 rad short of its goal
    report = go(clock, bus, traj)
    assert report.reached
    assert abs(bus.q[2] - Q1[2]) < 0.005 + RAD_PER_TICK / 2  # the joint itself is on the goal (to the encoder) ...
    assert report.trim[2] == pytest.approx(0.03, abs=0.005)  # ... because the goal sent leads it
    np.testing.assert_allclose(bus.goal, Q1 + report.trim, atol=1e-12)
    bus.coast(1.0)
    assert abs(bus.q[2] - Q1[2]) < 0.005  # and stays there after run() returns (the bus holds the trimmed goal)


def test_feed_forward_keeps_a_sagging_joint_on_its_path_from_the_first_tick():
    sag = np.array([0.0, 0.03, 0.0, 0.0, 0.0])  # shoulder_lift holds 0.03 rad below its goal
    dips = []
    for offset in (None, lambda q: sag):
        clock, bus, traj = setup()
        bus.offset = -sag
        bus.goal = Q0 + sag  # it has been holding Q0 under that load
        report = go(clock, bus, traj, goal_offset=offset)
        h = report.history
        assert report.reached
        dips.append(Q0[1] - h.measured[:, 1].min())  # shoulder_lift goes up: any dip is the sag
        if offset is not None:
            np.testing.assert_allclose(h.commanded, np.clip(h.desired + sag, LOWER, UPPER), atol=1e-12)
            assert np.all(report.trim == 0.0)  # nothing left for the trim to do
    assert dips[0] > 0.025  # without: it drops by its sag when the loop takes over ...
    assert dips[1] < 2 * RAD_PER_TICK  # ... with: it stays put until the path moves it


def test_without_trim_a_sagging_joint_times_out_unreached():
    clock, bus, traj = setup()
    bus.offset[2] = -0.03
    report = go(clock, bus, traj, trim_time=None, settle_timeout=0.5)
    assert not report.reached and not report.interrupted
    assert report.final_joint_error == pytest.approx(0.03, abs=2 * RAD_PER_TICK)
    assert report.duration == pytest.approx(traj.duration + 0.5, abs=0.02)
    np.testing.assert_array_equal(bus.goal, Q1)


def test_a_sag_beyond_max_trim_times_out_unreached():
    clock, bus, traj = setup()
    bus.offset[2] = -0.15
    report = go(clock, bus, traj, max_trim=0.1, settle_timeout=1.0)
    assert not report.reached
    assert report.trim[2] == pytest.approx(0.1)
    assert report.final_joint_error == pytest.approx(0.05, abs=2 * RAD_PER_TICK)


def test_a_tip_judged_settle_trims_a_joint_the_joint_tolerance_would_leave_off():
    """A joint 4 mrad short is inside the 5 mrad joint tolerance, but 2 mm at a 0.5 m lever:
    judged by the tip, the settle trims it onto its goal (the Koch over the bus ended 2-3 mm off)."""
    lever = 0.5  # [m] from the joint to the tip (TIP_TOLERANCE is then 1 mrad, under a tick)

    def tip_distance(q: np.ndarray) -> float:  # the tip as elbow_flex alone moves it
        return lever * abs(float(q[2] - Q1[2]))

    ends = []
    for judge in (None, tip_distance):
        clock, bus, traj = setup()
        bus.offset[2] = -0.004
        report = go(clock, bus, traj, tip_distance=judge)
        assert report.reached
        ends.append(abs(bus.q[2] - Q1[2]))
        if judge is not None:
            assert report.tip_error < TIP_TOLERANCE
            assert report.trim[2] == pytest.approx(0.004, abs=RAD_PER_TICK)
        else:
            assert math.isnan(report.tip_error)
    assert ends[0] == pytest.approx(0.004, abs=RAD_PER_TICK / 2)  # joints alone: it stays 4 mrad off ...
    assert ends[1] < RAD_PER_TICK  # ... judged by the tip: on its goal to the encoder


def test_a_feed_forward_past_a_limit_is_clipped_reported_and_not_wound_up():
    """The goal sits on elbow_flex's lower limit and its sag pulls it up: the goal sent stays on
    the limit (never beyond), the report says the joint was clipped there, and the trim does not
    wind up against the limit."""
    q1 = Q1.copy()
    q1[2] = LOWER[2]
    clock = Clock()
    bus = KinematicBus(clock, Q0)
    bus.open()
    traj = plan_joint_move(Q0, q1, LIMITS)
    bus.offset[2] = 0.03  # the joint holds 0.03 rad above its goal
    lead = np.zeros(5)
    lead[2] = -0.03
    report = go(clock, bus, traj, goal_offset=lambda q: lead, tip_distance=lambda q: 0.2 * float(np.linalg.norm(q - q1)),
                settle_timeout=0.5)
    assert not report.reached
    sent = np.array(bus.goals_written)
    assert np.all(sent >= LOWER) and np.all(sent <= UPPER)  # nothing outside the limits, ever
    assert bus.goal[2] == LOWER[2]
    assert report.at_limit.tolist() == [False, False, True, False, False]
    assert report.trim[2] == 0.0 and not report.trim_saturated.any()
    assert bus.q[2] == pytest.approx(LOWER[2] + 0.03, abs=RAD_PER_TICK)  # where the physics left it


# ------------------------------------------------------- on the MuJoCo-backed SimDriver
# The shipped SO-101 with its STS3215 firmware model behind the ServoBus. The loop
# runs on the simulation's clock (sim time; sleeps scaled by the sim speed), so
# what is asserted is physics, not wall-clock timing.
SIM_SPEED = 2.0


@pytest.fixture(scope="module")
def so101():
    import mujoco

    from armctl.controller.config import load_arm
    from armctl.controller.kinematics import Chain

    config = load_arm("so101")
    specs = config.servo_specs()
    limits = JointLimits(
        [s.calibration.lower for s in specs],
        [s.calibration.upper for s in specs],
        config.max_velocity,
        config.max_acceleration,
        config.joint_names,
    )
    chain = Chain.from_mjcf(config.mjcf, config.tip)
    model = mujoco.MjModel.from_xml_path(str(config.mjcf))
    return config, specs, limits, chain, model


def sim_bus(so101):
    from armctl.drivers.sim import SimDriver

    config, specs, *_ = so101
    return SimDriver(config.mjcf, specs, real_time_factor=SIM_SPEED, keyframe="home")


def sim_run(bus, traj, **kw) -> MoveReport:
    import time

    world = bus.world
    return run(bus, traj, clock=lambda: world.snapshot().t, sleep=lambda dt: time.sleep(dt / SIM_SPEED), **kw)


def tip(chain, q_bus: np.ndarray) -> np.ndarray:
    return chain.fk(q_bus[: len(chain.joint_names)])[:3, 3]


def so101_goal(so101, bus, target) -> np.ndarray:
    from armctl.controller import ik

    _, _, _, chain, _ = so101
    q = bus.read_positions()
    n = len(chain.joint_names)
    result = ik.solve(chain, target, q[:n], mode="position", timeout=None)  # no wall-clock budget in tests
    assert result.success
    return np.r_[result.q, q[n:]]


def test_sim_move_puts_the_tip_on_target(so101):
    from armctl.controller.checks import check_goal, full_qpos

    _, specs, limits, chain, model = so101
    target = np.array([0.2, 0.0, 0.15])
    with sim_bus(so101) as bus:
        bus.torque(True)
        goal = so101_goal(so101, bus, target)
        assert check_goal(model, full_qpos(model, bus.joint_names, goal), bus.joint_names, np.full(6, 2.94)) == []
        report = sim_run(bus, plan_joint_move(bus.read_positions(), goal, limits))
        truth = np.array(bus.world.snapshot().q)
    assert report.reached and report.final_joint_error < 0.005
    assert np.abs(truth - goal).max() < 0.006  # the physics, not just what the bus reported
    assert np.linalg.norm(tip(chain, truth) - target) < 2e-3


def test_sim_line_with_gravity_feed_forward_stays_on_the_line(so101):
    from armctl.controller import ik
    from armctl.controller.checks import sag_offset
    from armctl.controller.cartesian import plan_line
    from armctl.sim.motors import MOTORS

    _, specs, limits, chain, model = so101
    n = len(chain.joint_names)
    target = np.array([0.2, 0.0, 0.15])
    kp = np.array([MOTORS[s.model].factory_gains_si[0] for s in specs])  # the servos' factory stiffness
    deviations = []
    for offset in (None, sag_offset(model, [s.joint for s in specs], kp)):
        with sim_bus(so101) as bus:
            bus.torque(True)
            q0 = bus.read_positions()

            def solve(p, q):
                r = ik.solve(chain, p, q[:n], mode="position", max_restarts=0, timeout=None)
                return IKOnBus(np.r_[r.q, q[n:]], r.success, r.position_error)

            traj = plan_line(q0, target, solve=solve, fk=lambda q: chain.fk(q[:n]), limits=limits)
            report = sim_run(bus, traj, goal_offset=offset)
        assert report.reached
        measured_tips = np.array([tip(chain, q) for q in report.history.measured])
        deviations.append(_off_line(measured_tips, tip(chain, q0), target).max())
    # P-only servos drop by their sag when the loop takes over; the feed-forward keeps the line.
    # (About 19 mm without and 1 mm with on an idle machine; cycles missed on a loaded one add some to both.)
    assert deviations[0] > 0.01
    assert deviations[1] < 0.3 * deviations[0] and deviations[1] < 0.01


@dataclass(frozen=True)
class IKOnBus:
    q: np.ndarray
    success: bool
    position_error: float


def _off_line(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ab = b - a
    s = np.clip((points - a) @ ab / (ab @ ab), 0, 1)
    return np.linalg.norm(points - (a + s[:, None] * ab), axis=1)


def test_sim_overload_mid_move_stops_naming_the_servo(so101):
    _, _, limits, _, _ = so101
    with sim_bus(so101) as bus:
        bus.torque(True)
        goal = so101_goal(so101, bus, np.array([0.2, 0.0, 0.15]))
        world = bus.world

        def overload_elbow(cycle: Cycle) -> None:
            if cycle.elapsed >= 0.2 and not world.snapshot().errors[2]:
                world.inject_error(2, "overload")

        with pytest.raises(ServoFault, match=r"servo 3 \(elbow_flex\)") as info:
            sim_run(bus, plan_joint_move(bus.read_positions(), goal, limits), on_cycle=overload_elbow)
    assert info.value.servo_id == 3 and "overload" in info.value.errors
    assert 0.2 <= info.value.report.duration < 0.2 + 0.02


def test_sim_joint_held_back_by_a_load_raises_tracking_error(so101):
    _, _, limits, _, _ = so101
    with sim_bus(so101) as bus:
        bus.torque(True)
        goal = so101_goal(so101, bus, np.array([0.2, 0.0, 0.15]))
        q0 = bus.read_positions()
        # A push beyond the servo's 2.94 N·m stall, against shoulder_lift's direction of travel.
        bus.world.set_external_torque(1, -6.0 * np.sign(goal[1] - q0[1]))
        with pytest.raises(TrackingError, match=r"'shoulder_lift' \(servo 2\)") as info:
            sim_run(bus, plan_joint_move(q0, goal, limits), max_tracking_error=0.2, tracking_timeout=0.25)
    assert info.value.joint == "shoulder_lift" and info.value.error > 0.2
    assert not info.value.report.reached


def test_sim_stop_event_halts_the_arm_mid_move(so101):
    import time

    _, _, limits, _, _ = so101
    stop = threading.Event()
    with sim_bus(so101) as bus:
        bus.torque(True)
        goal = so101_goal(so101, bus, np.array([0.2, 0.0, 0.15]))
        q0 = bus.read_positions()
        traj = plan_joint_move(q0, goal, limits)
        report = sim_run(
            bus, traj, stop_event=stop, stop_time=0.2, on_cycle=lambda t: stop.set() if t.elapsed >= traj.duration / 3 else None
        )
        time.sleep(0.3 / SIM_SPEED)  # let the servos catch up with the last goal
        q_a = np.array(bus.world.snapshot().q)
        time.sleep(0.5 / SIM_SPEED)
        q_b = np.array(bus.world.snapshot().q)
    assert report.interrupted and not report.reached
    assert np.abs(q_b - q_a).max() < 0.01  # at rest
    travelled = np.abs(q_a - q0).max() / np.abs(goal - q0).max()
    assert 0.1 < travelled < 0.9  # stopped part-way, not at the start and not at the goal
