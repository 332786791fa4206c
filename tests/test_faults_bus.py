"""Faults on the wire, through the real drivers and the control loop (no CLI).

Each test runs the virtual bus (``armctl sim-bus``) with random factory zeros
and mount signs, a calibration that matches them (so a reply handed to the wrong
servo, or an old one, reads as a wrong angle), and judges what the driver
returned against the physics truth the bus's control channel reports.

SO-101: Feetech STS3215 (no Realtime Tick: stale replies are told apart by id,
length and timing); Koch: Dynamixel Protocol 2.0.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from armctl.controller.arm import Arm
from armctl.controller.target import Target
from armctl.controller.config import load_arm
from armctl.controller.userconfig import write_user_config
from armctl.controller.loop import run as run_loop
from armctl.drivers.base import ExitPolicy, JointState, RetryPolicy, Sample, ServoBus
from armctl.models.errors import CommError, ServoFault
from armctl.sim.launch import BusHandle, start_bus

ARMS = ["so101", "koch"]
TICK = 2 * math.pi / 4096  # [rad] one encoder tick of every servo here
SEED = 11  # factory zeros and mount signs of the virtual buses
# Far targets from the rest pose, reachable without collisions; the move takes 2-3 s at MOVE_SPEED.
FAR = {"so101": (0.25, 0.1, 0.1), "koch": (0.15, 0.05, 0.05)}
MOVE_SPEED = 0.3  # fraction of the joints' velocity limits
# The virtual bus shares two cores with the physics and these tests (and other test runs):
# allow it a stalled reply now and then where the test is not about the retry policy itself.
LOADED_RETRY = RetryPolicy(attempts=4, budget=0.3, silence=0.3)
SILENT_BOUND = 0.150  # [s] from a servo falling silent to the error naming it


# ------------------------------------------------------------------ helpers
def calibrated_arm(handle: BusHandle, arm: str, path: Path) -> Arm:
    """The arm with a user calibration matching the bus's (random) factory zeros and mount signs."""
    config = load_arm(arm)
    cal = {}
    for j in config.joints:
        reg = handle.request("registers", joint=j.name)
        cal[j.name] = {"zero_ticks": int(round(reg["factory_zero"])), "direction": int(reg["mount_sign"])}
    write_user_config(path, config.name, cal)
    return Arm.load(arm, path)


@dataclass
class Timeline:
    """Physics truth polled in a thread: (monotonic before, monotonic after, q [rad]) per sample."""

    handle: BusHandle
    samples: list[tuple[float, float, np.ndarray]] = field(default_factory=list)
    _stop: threading.Event = field(default_factory=threading.Event)
    _thread: threading.Thread | None = None

    def __enter__(self) -> "Timeline":
        def poll() -> None:
            while not self._stop.is_set():
                a = time.monotonic()
                q = self.handle.q()
                self.samples.append((a, time.monotonic(), q))
                self._stop.wait(0.003)

        self._thread = threading.Thread(target=poll, name="truth-timeline", daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        assert self._thread is not None
        self._thread.join(5.0)

    def bounds(self, start: float, end: float) -> tuple[np.ndarray, np.ndarray] | None:
        """Per-joint (min, max) of the physics from the last sample taken before ``start`` to the first
        taken after ``end``: where the joints can have been while a read was on the wire; None if not covered."""
        before = [k for k, (_, b, _) in enumerate(self.samples) if b <= start]
        after = [k for k, (a, _, _) in enumerate(self.samples) if a >= end]
        if not before or not after:
            return None
        seg = np.array([q for _, _, q in self.samples[before[-1] : after[0] + 1]])
        return seg.min(axis=0), seg.max(axis=0)


def record_reads(bus: ServoBus) -> list[tuple[float, float, np.ndarray]]:
    """Wrap ``bus.read_state`` and ``bus.sample`` (the control loop's read): every state the driver hands
    on, with the monotonic time around the call (NaN for a servo a sample had no fresh data from)."""
    reads: list[tuple[float, float, np.ndarray]] = []
    inner, inner_sample = bus.read_state, bus.sample

    def read_state() -> JointState:
        a = time.monotonic()
        state = inner()
        reads.append((a, time.monotonic(), np.array(state.positions)))
        return state

    def sample(budget: float) -> Sample:
        a = time.monotonic()
        got = inner_sample(budget)
        reads.append((a, time.monotonic(), np.where(got.fresh, got.state.positions, np.nan)))
        return got

    bus.read_state = read_state  # type: ignore[method-assign]
    bus.sample = sample  # type: ignore[method-assign]
    return reads


def misread(reads: list[tuple[float, float, np.ndarray]], timeline: Timeline, tol: float = 1.5 * TICK) -> list[str]:
    """Reads outside where the physics was while they were on the wire (± ``tol``), as messages."""
    bad = []
    checked = 0
    for a, b, q in reads:
        span = timeline.bounds(a, b)
        if span is None:
            continue
        checked += 1
        lo, hi = span[0] - tol, span[1] + tol
        out = np.flatnonzero((q < lo) | (q > hi))
        if out.size:
            j = int(out[0])
            bad.append(f"read at {a:.3f}: joint {j} = {q[j]:.4f} rad, physics {lo[j] + tol:.4f} .. {hi[j] - tol:.4f}")
    assert checked >= 0.8 * len(reads), f"the timeline covered only {checked} of {len(reads)} reads"
    return bad


def plan_far(arm: Arm, bus: ServoBus):
    plan = arm.plan(Target.parse(FAR[arm.config.name]), bus.read_positions(), speed=MOVE_SPEED)
    assert plan.trajectory.duration > 1.5, "the test needs a long move"
    return plan


def wait_for_goals(handle: BusHandle, since: int, count: int, timeout: float = 10.0) -> None:
    end = time.monotonic() + timeout
    while len(handle.goals(since)) < count:
        assert time.monotonic() < end, "the move never started streaming goals"
        time.sleep(0.005)


@pytest.fixture(params=ARMS)
def rig(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[tuple[BusHandle, Arm]]:
    with start_bus(request.param, factory_zeros="random", seed=SEED) as handle:
        yield handle, calibrated_arm(handle, request.param, tmp_path / "user.toml")


# ------------------------------------------------------------------ 1 % bad replies
BAD_REPLIES = (
    "drop:p=0.005:seed=1",
    "corrupt:p=0.005:seed=2",
    "truncate:p=0.003:seed=3",
    "late:p=0.003:seed=4",
    "stray:p=0.003:seed=5",
)


def test_one_percent_bad_replies_in_a_long_move_are_retried_and_never_misread(rig) -> None:
    handle, arm = rig
    bus = arm.open_bus(handle.port)
    bus.retry_policy = LOADED_RETRY
    with bus:
        reads = record_reads(bus)
        plan = plan_far(arm, bus)
        bus.torque(True)
        fids = [handle.inject(f) for f in BAD_REPLIES]
        with Timeline(handle) as timeline:
            report = arm.execute(bus, plan)
        applied = {f["kind"]: f["applied"] for f in handle.faults() if f["id"] in fids}
        handle.clear()
    assert report.reached, report
    injected = sum(applied.values())
    bad = misread(reads, timeline)
    assert bad == [], f"{len(bad)} of {len(reads)} reads were not the physics: {bad[:5]}"
    # the faults were there, and the replies they broke cost retries that were counted and reported
    # (two broken replies in one transaction cost one retry; a loaded machine adds some of its own)
    broken = applied["drop"] + applied["corrupt"] + applied["truncate"]
    assert broken >= 5, applied
    assert report.retries >= 0.5 * broken, (report.retries, applied)
    assert len(reads) > 100
    print(f"{arm.config.name}: {injected} faults injected ({applied}), {report.retries} retries, "
          f"{len(reads)} reads checked against the physics, 0 misread")


# ------------------------------------------------------------------ a servo falls silent
def test_retry_budget_bounds_the_time_a_silent_servo_costs(rig) -> None:
    """Regression: the SDK's ~34 ms reply timeout ran on past the retry budget (a 0.05 s budget took 0.08 s)."""
    handle, arm = rig
    bus = arm.open_bus(handle.port)
    with bus:
        bus.retry_policy = RetryPolicy(attempts=3, budget=0.05)
        handle.inject("silent:id=4")
        t0 = time.monotonic()
        with pytest.raises(CommError) as e:
            bus.read_positions()
        elapsed = time.monotonic() - t0
        handle.clear()
    assert e.value.servo_id == 4
    assert elapsed < 0.05 + 0.02, f"a 0.05 s budget took {elapsed * 1000:.0f} ms"


def test_silent_servo_mid_move_is_named_within_150_ms_and_the_others_hold(rig) -> None:
    handle, arm = rig
    bus = arm.open_bus(handle.port)  # the default RetryPolicy, as armctl uses it
    with bus:
        plan = plan_far(arm, bus)
        bus.torque(True)
        mark = len(handle.goals())
        onset: list[float] = []

        def go_silent() -> None:
            wait_for_goals(handle, mark, 6 * 60)  # 60 ticks into the move
            onset.append(time.monotonic())  # the fault acts from its installation on: this is the earliest onset
            handle.inject("silent:id=3")

        t = threading.Thread(target=go_silent)
        t.start()
        with pytest.raises(CommError) as e:
            arm.execute(bus, plan)
        detected = time.monotonic()
        t.join()
        time.sleep(0.05)  # the hold written with the error has no reply: let the bus log it
        after_error = len(handle.goals())
        q_error = handle.q()
        time.sleep(0.5)
        truth = handle.truth()
        last_goals = {g["servo_id"]: g["q"] for g in handle.goals(mark)}
        handle.clear()
    latency = detected - onset[0]
    print(f"{arm.config.name}: silent servo reported {latency * 1000:.0f} ms after it fell silent")
    assert e.value.servo_id == 3 and "servo 3" in str(e.value), e.value
    assert latency < SILENT_BOUND, f"the silent servo was reported {latency * 1000:.0f} ms after it fell silent"
    # nothing streams after the error; the others hold their last goal, torque on (exit policy hold)
    assert len(handle.goals()) == after_error
    q = np.array(truth["q"])
    for i, s in enumerate(arm.specs):
        if s.id == 3:
            continue
        assert truth["torque_enabled"][i], s.joint
        assert abs(q[i] - last_goals[s.id]) < math.radians(2.0), (s.joint, q[i], last_goals[s.id])
        assert abs(q[i] - q_error[i]) < math.radians(5.0), (s.joint, q[i], q_error[i])


def test_torque_off_exit_policy_reaches_every_servo_that_still_answers(rig) -> None:
    """Regression: torque off stopped at the first silent servo, leaving the ones after it powered."""
    handle, arm = rig
    bus = arm.open_bus(handle.port, exit_policy=ExitPolicy.TORQUE_OFF)
    with bus:
        bus.torque(True)
        assert all(handle.truth()["torque_enabled"])
        handle.inject("silent:id=3")
    torque = handle.truth()["torque_enabled"]
    handle.clear()
    assert [on for s, on in zip(arm.specs, torque) if s.id != 3] == [False] * 5, torque


def test_torque_on_while_holding_keeps_every_goal(rig) -> None:
    """Regression: torque on re-targeted holding servos to where they sag, dropping the Koch elbow 4 degrees."""
    handle, arm = rig
    bus = arm.open_bus(handle.port)
    bus.retry_policy = LOADED_RETRY
    with bus:
        plan = arm.plan(Target.parse(FAR[arm.config.name]), bus.read_positions())
        bus.torque(True)
        assert arm.execute(bus, plan).reached
        time.sleep(0.2)
        before = handle.q()
        bus.torque(True)  # e.g. `armctl torque on` on an arm that holds a pose
        time.sleep(0.4)
        after = handle.q()
    assert np.max(np.abs(after - before)) < math.radians(0.3), np.degrees(after - before)


# ------------------------------------------------------------------ hardware error
def test_overload_mid_move_stops_it_naming_servo_and_error_then_reboot_without_a_jump(rig) -> None:
    handle, arm = rig
    # the pan joint: a load beyond stall drives it into its end stop without dragging other joints along
    pan = arm.config.joint("shoulder_pan")
    stall = {"sts3215": 2.94, "xl430-w250": 1.4}[pan.servo]
    i = arm.joint_names.index("shoulder_pan")
    bus = arm.open_bus(handle.port)
    bus.retry_policy = LOADED_RETRY
    with bus:
        plan = arm.plan(Target.parse(FAR[arm.config.name]), bus.read_positions(), speed=0.1)
        bus.torque(True)
        mark = len(handle.goals())

        def overload() -> None:
            wait_for_goals(handle, mark, 6 * 30)
            handle.set_load("shoulder_pan", 2.0 * stall)  # beyond what the servo can hold

        t = threading.Thread(target=overload)
        t.start()
        with pytest.raises(ServoFault) as e:
            # tracking is not what should stop this move: the servo's own protection should
            run_loop(bus, plan.trajectory, max_tracking_error=10.0, goal_offset=arm.sag_offset)
        t.join()
        assert e.value.servo_id == pan.id and e.value.errors == ("overload",), e.value
        # from the state read, or from the status poll when that read missed the servo: either names both
        assert f"servo {pan.id} (shoulder_pan)" in str(e.value) and "overload" in str(e.value), e.value
        truth = handle.truth()
        assert truth["errors"][i] == ["overload"] and not any(truth["errors"][:i] + truth["errors"][i + 1 :])
        handle.set_load("shoulder_pan", 0.0)
        if arm.config.vendor == "feetech":  # no reboot instruction: the driver asks for a power cycle
            with pytest.raises(ServoFault, match="power-cycle"):
                bus.reboot([pan.id])
            handle.power_cycle([pan.id])
        bus.reboot([pan.id])
        assert all(s.ok for s in bus.status())
        # the pan joint, limp since its fault, comes to rest
        before = np.array(handle.wait_until(lambda t: max(map(abs, t["qd"])) < 0.005, timeout=5.0)["q"])
        mark = len(handle.goals())
        bus.torque(True)
        time.sleep(0.4)
        after = handle.truth()
        goals = [g for g in handle.goals(mark) if g["servo_id"] == pan.id]
    assert all(after["torque_enabled"])
    assert goals and abs(goals[0]["q"] - before[i]) < 2 * TICK, "torque came on with a goal that is not present"
    # no jump: P-only servos sag a little under gravity when torque comes on at goal = present
    assert np.max(np.abs(np.array(after["q"]) - before)) < math.radians(3.0), (after["q"], before)
