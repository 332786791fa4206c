"""One behaviour suite for every bus: Dynamixel (Koch on the virtual bus), Feetech (SO-101 on the
virtual bus) and the in-process SimDriver.

What a user would see is checked against the physics (the bus helper's
``truth()``, or the world snapshot), never against what was commanded. The
serial buses run with random factory zeros and mount signs, so a driver only
reads the right angles with the matching calibration.
"""

from __future__ import annotations

import errno
import json
import math
import os
import select
import threading
import time
import tomllib
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import dynamixel_sdk
import mujoco
import numpy as np
import pytest
import scservo_sdk
import serial
from armctl.sim.launch import BusHandle, start_bus, wait_for

from armctl.drivers.base import ExitPolicy, RetryPolicy, ServoBus, ServoSpec
from armctl.drivers.calibration import JointCalibration, from_lerobot
from armctl.drivers.dynamixel import DynamixelBus
from armctl.models.errors import CommError, ConfigError, HandshakeError, LimitError, PortError, ServoFault
from armctl.drivers.feetech import FeetechBus
from armctl.drivers.packets import DynamixelPackets, FeetechPackets
from armctl.drivers.serialport import latency_warning, open_port_handler, open_serial
from armctl.drivers.sim import SimDriver
from armctl.drivers.tables import Reg
from armctl.sim import protocol_dxl, protocol_feetech
from armctl.sim.world import World

REPO = Path(__file__).resolve().parents[1]
SPEED = 4.0  # simulated seconds per wall second
SEED = 5  # factory zeros / mount signs of the serial buses (both signs occur on both arms)
HALF_DEGREE = math.radians(0.5)
TICK = 2 * math.pi / 4096
# The virtual bus shares two cores with the physics and the tests: allow it a stall now and then.
TEST_RETRY = RetryPolicy(attempts=4, budget=0.5)

# Goals for the move test: every joint moves, and the arm balances there, so a
# P-controlled servo's sag under gravity does not hide the driver's accuracy.
GOALS = {
    "so101": np.array([0.3, -0.2, -1.4, 0.1, -0.5, 0.5]),
    "koch": np.array([0.3, -0.1, -1.5, -1.5, -0.5, 0.5]),
}
KINDS = {"dynamixel": ("koch", DynamixelBus), "feetech": ("so101", FeetechBus), "sim": ("so101", SimDriver)}


def arm_config(arm: str) -> tuple[list[dict[str, Any]], Path, dict[str, tuple[float, float]]]:
    folder = REPO / "models" / arm
    cfg = tomllib.loads((folder / "arm.toml").read_text())
    mjcf = folder / cfg["arm"]["mjcf"]
    model = mujoco.MjModel.from_xml_path(str(mjcf))
    limits = {j["name"]: tuple(float(v) for v in model.joint(j["name"]).range) for j in cfg["joint"]}
    return cfg["joint"], mjcf, limits


@dataclass
class Rig:
    """A bus under test and its physics."""

    kind: str
    arm: str
    specs: list[ServoSpec]
    make: Callable[..., ServoBus]
    truth: Callable[[], dict[str, Any]]
    set_error: Callable[[str, str], None]
    set_load: Callable[[str, float], None]
    handle: BusHandle | None = None
    world: World | None = None

    def q(self) -> np.ndarray:
        return np.array(self.truth()["q"])

    def index(self, joint: str) -> int:
        return [s.joint for s in self.specs].index(joint)

    def wait(self, pred: Callable[[dict[str, Any]], bool], timeout: float = 10.0) -> dict[str, Any]:
        return wait_for(self.truth, pred, timeout)

    def settle(self, bus: ServoBus, goal: np.ndarray, tol: float = HALF_DEGREE) -> dict[str, Any]:
        return self.wait(lambda t: bool(np.max(np.abs(np.array(t["q"]) - goal)) < tol))

    def assert_reads_physics(self, bus: ServoBus, offset: np.ndarray | float = 0.0) -> None:
        """The driver's positions lie between the physics just before and just after (± 1.5 ticks)."""
        before = self.q() - offset
        q = bus.read_positions()
        after = self.q() - offset
        lo, hi = np.minimum(before, after) - 1.5 * TICK, np.maximum(before, after) + 1.5 * TICK
        assert np.all((lo <= q) & (q <= hi)), f"read {q}, physics {before} .. {after}"


def serial_rig(kind: str, handle: BusHandle, *, calibrated: bool = True) -> Rig:
    """The serial bus on ``handle``; calibrated: from the bus's factory zeros (else arm.toml's nominal ones)."""
    arm, cls = KINDS[kind]
    joints, _, limits = arm_config(arm)
    specs = serial_specs(arm)
    if calibrated:
        specs = []
        for j in joints:
            reg = handle.request("registers", joint=j["name"])
            cal = JointCalibration(int(round(reg["factory_zero"])), int(reg["mount_sign"]), *limits[j["name"]])
            specs.append(ServoSpec(j["name"], j["id"], j["servo"], cal))

    def make(specs_: list[ServoSpec] | None = None, **kw: Any) -> ServoBus:
        kw.setdefault("retry", TEST_RETRY)
        return cls(handle.port, specs_ or specs, return_delay_zero=True, **kw)

    return Rig(kind, arm, specs, make, handle.truth, handle.set_error, handle.set_load, handle=handle)


def sim_rig() -> tuple[Rig, World]:
    joints, mjcf, limits = arm_config("so101")
    specs = [
        ServoSpec(j["name"], j["id"], j["servo"], JointCalibration(j["zero_ticks"], j["direction"], *limits[j["name"]]))
        for j in joints
    ]
    world = World(mjcf, [s.joint for s in specs], [s.model for s in specs], keyframe="rest")

    def truth() -> dict[str, Any]:
        s = world.snapshot()
        return {"q": s.q.tolist(), "torque_enabled": s.torque_enabled.tolist(), "errors": [sorted(e) for e in s.errors]}

    def make(specs_: list[ServoSpec] | None = None, **kw: Any) -> ServoBus:
        return SimDriver(None, specs_ or specs, world=world, real_time_factor=SPEED, **kw)

    names = [s.joint for s in specs]
    rig = Rig(
        "sim", "so101", specs, make, truth,
        lambda joint, word: world.inject_error(names.index(joint), word),
        lambda joint, torque: world.set_external_torque(names.index(joint), torque),
        world=world,
    )
    return rig, world


@pytest.fixture(params=list(KINDS))
def rig(request: pytest.FixtureRequest) -> Iterator[Rig]:
    if request.param == "sim":
        r, world = sim_rig()
        yield r
        world.close()
        return
    handle = start_bus(KINDS[request.param][0], factory_zeros="random", seed=SEED, real_time_factor=SPEED)
    try:
        yield serial_rig(request.param, handle)
    finally:
        handle.stop()


@pytest.fixture(params=["dynamixel", "feetech"])
def serial_kind(request: pytest.FixtureRequest) -> str:
    return request.param


# ---------------------------------------------------------------- handshake, reading
def test_handshake_and_positions_match_the_physics(rig: Rig) -> None:
    if rig.kind != "sim":  # the virtual bus was built with non-nominal zeros and reversed mounts
        assert {s.calibration.direction for s in rig.specs} == {1, -1}
        assert any(abs(s.calibration.zero_ticks - 2048) > 100 for s in rig.specs)
    with rig.make() as bus:
        assert bus.joint_names == tuple(s.joint for s in rig.specs)
        assert bus.read_positions().shape == (6,)
        rig.assert_reads_physics(bus)
        bus.torque(True)
        time.sleep(0.1)
        rig.assert_reads_physics(bus)
        state = bus.read_state()
        assert state.velocities is not None and state.loads is not None
        assert np.all(np.isfinite(state.loads)) and np.all(np.abs(state.loads) <= 1.0)


def test_move_of_every_joint_ends_at_the_goal_in_physics(rig: Rig) -> None:
    goal = GOALS[rig.arm]
    with rig.make() as bus:
        start = bus.read_positions()
        assert np.all(np.abs(goal - start) > 0.1), "the test goal must move every joint"
        bus.torque(True)
        mark = len(rig.handle.goals()) if rig.handle else 0
        bus.write_goals(goal)
        rig.settle(bus, goal)
        rig.assert_reads_physics(bus)
        if rig.handle:  # what arrived on the wire means the commanded angles, to within half a tick
            wire = {g["servo_id"]: g["q"] for g in rig.handle.goals(since=mark)}
            for s, g in zip(rig.specs, goal):
                assert abs(wire[s.id] - g) <= 0.5 * TICK + 1e-9


def test_goal_outside_the_limits_is_refused_and_nothing_is_sent(rig: Rig) -> None:
    with rig.make() as bus:
        q = bus.read_positions()
        mark = len(rig.handle.goals()) if rig.handle else 0
        bad = q.copy()
        bad[2] = bus.upper[2] + 0.1
        with pytest.raises(LimitError, match="elbow_flex.*outside its limits"):
            bus.write_goals(bad)
        if rig.handle:
            assert rig.handle.goals(since=mark) == []


def test_torque_off_and_on_without_a_jump(rig: Rig) -> None:
    pan = rig.index("shoulder_pan")
    with rig.make() as bus:
        bus.torque(True)
        time.sleep(0.1)
        held = rig.q()
        bus.torque(False)
        assert not any(rig.truth()["torque_enabled"])
        rig.set_load("shoulder_pan", 0.4)  # push the free joint away from where it was held
        rig.wait(lambda t: abs(t["q"][pan] - held[pan]) > 0.25, timeout=5.0)
        rig.set_load("shoulder_pan", 0.0)
        time.sleep(0.3)
        at_enable = rig.q()
        bus.torque(True)  # goal = present first
        # torque is back on and the arm holds where it was, not where it was before
        assert all(rig.truth()["torque_enabled"])
        time.sleep(0.4)
        q = rig.q()
        assert np.max(np.abs(q - at_enable)) < math.radians(2.0)
        assert abs(q[pan] - held[pan]) > 0.2


# ---------------------------------------------------------------- status and faults
def test_status_decodes_hardware_errors(rig: Rig) -> None:
    with rig.make() as bus:
        assert all(s.ok for s in bus.status())
        rig.set_error("elbow_flex", "overload")
        rig.set_error("wrist_flex", "input_voltage")
        status = {s.joint: s for s in bus.status()}
        assert status["elbow_flex"].errors == ("overload",)
        assert status["wrist_flex"].errors == ("input_voltage",)
        assert status["shoulder_pan"].ok and status["shoulder_pan"].voltage > 4.0
        assert status["shoulder_pan"].temperature is not None
        elbow = rig.specs[rig.index("elbow_flex")].id
        with pytest.raises(ServoFault, match=f"servo {elbow} \\(elbow_flex\\): overload") as e:
            bus.read_state()
        assert e.value.servo_id == elbow and e.value.errors == ("overload",)
        if rig.kind == "feetech":
            with pytest.raises(ServoFault, match="power-cycle"):
                bus.reboot()
            rig.handle.power_cycle()
        else:
            bus.reboot()
        assert all(s.ok for s in bus.status())
        bus.read_state()


def test_torque_on_refused_by_a_faulted_servo_raises(rig: Rig) -> None:
    with rig.make() as bus:
        rig.set_error("gripper", "overload")
        with pytest.raises(ServoFault, match="gripper"):
            bus.torque(True)


def test_missing_id_is_named_and_torque_stays_off(serial_kind: str) -> None:
    arm, _ = KINDS[serial_kind]
    joints, _, _ = arm_config(arm)
    present = [j["name"] for j in joints if j["name"] != "wrist_roll"]
    with start_bus(arm, servos=present, real_time_factor=SPEED) as handle:
        rig = serial_rig(serial_kind, handle, calibrated=False)
        with pytest.raises(HandshakeError) as e:
            rig.make().open()
        assert [p for p in e.value.problems if p.startswith("id 5 (wrist_roll")] != []
        assert "no reply" in str(e.value) and "id 5 (wrist_roll" in str(e.value)
        assert len(e.value.problems) == 1
        assert not any(handle.truth()["torque_enabled"])
        assert handle.goals() == []


def test_wrong_model_is_named(rig: Rig) -> None:
    wrong = {"so101": "sts3250", "koch": "xl430-w250"}[rig.arm]
    specs = [
        ServoSpec(s.joint, s.id, wrong if s.joint == "elbow_flex" else s.model, s.calibration) for s in rig.specs
    ]
    if rig.kind == "sim":
        bus = SimDriver(None, specs, world=rig.world)
    else:
        bus = rig.make(specs)
    with pytest.raises(HandshakeError, match=r"elbow_flex.*expected|elbow_flex.*configured") as e:
        bus.open()
    assert len(e.value.problems) == 1
    assert not any(rig.truth()["torque_enabled"])


def test_duplicate_id_is_named(serial_kind: str) -> None:
    arm, _ = KINDS[serial_kind]
    # a brand-new servo (id 1) in place of the elbow: two servos answer to id 1, id 3 is missing
    baud = 57_600 if serial_kind == "dynamixel" else None  # a new Dynamixel listens at 57600
    with start_bus(arm, factory_new=["elbow_flex"], baud=baud, real_time_factor=SPEED) as handle:
        rig = serial_rig(serial_kind, handle, calibrated=False)
        bus = rig.make(baud=baud or 1_000_000)
        with pytest.raises(HandshakeError) as e:
            bus.open()
        text = "\n".join(e.value.problems)
        assert "id 1 (shoulder_pan" in text and "2 servos answer to this id" in text
        assert "id 3 (elbow_flex" in text and "no reply" in text
        assert not any(handle.truth()["torque_enabled"])


def test_a_late_ping_reply_is_not_taken_for_a_duplicate_id(serial_kind: str) -> None:
    """A servo's reply to the broadcast ping comes 34-70 ms late, into the window in which the driver
    pings that id alone: two replies, one servo. Seen as "2 servos answer to this id" failing `armctl
    move` on a bus with 2 % late replies; a duplicate id is named only when a second look shows it too
    (test_duplicate_id_is_named: a real one still is)."""
    with start_bus(KINDS[serial_kind][0], real_time_factor=SPEED) as handle:
        rig = serial_rig(serial_kind, handle)
        failed = []
        for ms in [34 + 4 * k for k in range(10)]:
            handle.inject(f"late:id=1:packet=ping:count=1:ms={ms}")
            try:
                with rig.make(retry=RetryPolicy()):  # armctl's own retry policy
                    pass
            except HandshakeError as e:
                failed.append((ms, e.problems))
            handle.clear()
            time.sleep(0.2)  # the late reply is through before the next try
        assert failed == []


# ---------------------------------------------------------------- wire faults
@pytest.mark.parametrize(
    "fault",
    [
        "truncate:id=3:packet=sync_read:count=1",
        "corrupt:id=3:packet=sync_read:count=1",
        "drop:id=3:packet=sync_read:count=1",
        "stray:id=3:packet=sync_read:count=1",
        "late:id=3:packet=sync_read:count=1",
    ],
)
def test_bad_replies_are_retried_and_never_handed_on(serial_kind: str, fault: str) -> None:
    with start_bus(KINDS[serial_kind][0], factory_zeros="random", seed=SEED, real_time_factor=SPEED) as handle:
        rig = serial_rig(serial_kind, handle)
        with rig.make(max_velocity=[0.5] * 6) as bus:
            bus.torque(True)
            goal = np.clip(bus.read_positions(), bus.lower, bus.upper)
            goal[0] = bus.upper[0] - 0.05 if goal[0] < 0 else bus.lower[0] + 0.05
            bus.write_goals(goal)  # the pan joint sweeps while we read: old data would show
            time.sleep(0.1)
            fid = handle.inject(fault)
            for _ in range(40):
                rig.assert_reads_physics(bus)
            assert [f["applied"] for f in handle.faults() if f["id"] == fid] == [1]
            if not fault.startswith("stray"):  # stray bytes before a reply are skipped, not retried
                assert bus.stats.retries >= 1


def test_dynamixel_refuses_late_replies_by_their_realtime_tick() -> None:
    """Many late replies, some while the fresh one is late too: the tick tells old from new."""
    with start_bus("koch", factory_zeros="random", seed=SEED, real_time_factor=SPEED) as handle:
        rig = serial_rig("dynamixel", handle)
        with rig.make(max_velocity=[0.5] * 6) as bus:
            bus.torque(True)
            goal = np.clip(bus.read_positions(), bus.lower, bus.upper)
            goal[0] = bus.upper[0] - 0.05 if goal[0] < 0 else bus.lower[0] + 0.05
            bus.write_goals(goal)
            time.sleep(0.1)
            fid = handle.inject("late:id=1:packet=sync_read:p=0.3:count=12:seed=2")
            for _ in range(80):
                try:
                    rig.assert_reads_physics(bus)
                except CommError:
                    pass  # refusing is fine; handing on old data is not
            assert [f["applied"] for f in handle.faults() if f["id"] == fid] == [12]


def test_dynamixel_never_hands_on_a_late_reply_when_the_fresh_ones_are_lost() -> None:
    """A reply 40 ms late arriving in a later read, every reply of that servo in between lost: newer than
    the last reply used, yet made before the request it arrives in was sent. Seen as a misread in a long
    move through 1 % bad replies (test_faults_bus); the Realtime Tick, held against the servo's own
    clock, tells it apart."""
    with start_bus("koch", factory_zeros="random", seed=SEED, real_time_factor=SPEED) as handle:
        rig = serial_rig("dynamixel", handle)
        with rig.make(max_velocity=[0.5] * 6, retry=RetryPolicy(attempts=1, budget=0.05)) as bus:
            bus.torque(True)
            goal = np.clip(bus.read_positions(), bus.lower, bus.upper)
            goal[0] = bus.upper[0] - 0.05 if goal[0] < 0 else bus.lower[0] + 0.05
            bus.write_goals(goal)  # the pan joint (id 1) sweeps while we read: old data would show
            time.sleep(0.15)
            stale, handed = [], 0
            for _ in range(6):
                handle.inject("late:id=1:packet=sync_read:count=1:ms=40")
                assert not bus.sample(0.01).fresh[0]  # its reply is on its way, 40 ms late
                drop = handle.inject("drop:id=1:packet=sync_read:count=40")
                end = time.monotonic() + 0.1
                while time.monotonic() < end:  # the late reply comes in one of these reads
                    before = rig.q()[0]
                    sample = bus.sample(0.01)
                    after = rig.q()[0]
                    if sample.fresh[0]:
                        handed += 1
                        q = sample.state.positions[0]
                        if not min(before, after) - 1.5 * TICK <= q <= max(before, after) + 1.5 * TICK:
                            stale.append((round(q, 4), round(before, 4), round(after, 4)))
                handle.clear(drop)
            assert stale == [], f"{len(stale)} of {handed} fresh-looking samples handed on old positions: {stale}"


@pytest.mark.parametrize("speed", [0.5, 0.06])
def test_feetech_never_hands_on_a_late_reply_when_the_fresh_one_is_late_too(speed: float) -> None:
    """A reply 60 ms late, then a fresh one delayed 6 ms (issue 12, section 5): a Feetech reply has no
    time stamp, so no state read asks for a length an unanswered earlier one had while its reply may still
    come. At 0.06 rad/s the check on positions against the velocity is off (under MOVING_RAD_S): the
    lengths alone keep old positions out."""
    with start_bus("so101", factory_zeros="random", seed=SEED, real_time_factor=SPEED) as handle:
        rig = serial_rig("feetech", handle)
        with rig.make(max_velocity=[speed] * 6) as bus:
            bus.torque(True)
            goal = np.clip(bus.read_positions(), bus.lower, bus.upper)
            goal[2] = bus.upper[2] - 0.05 if goal[2] < 0 else bus.lower[2] + 0.05
            bus.write_goals(goal)  # the elbow (id 3) sweeps while we read: old data would show
            time.sleep(0.1)
            late = handle.inject("late:id=3:packet=sync_read:p=0.1:seed=1:ms=60")
            delay = handle.inject("delay:id=3:packet=sync_read:p=0.5:ms=6:seed=2")
            stale = []
            for k in range(164):
                before = rig.q()
                try:
                    q = bus.read_positions()
                except CommError:
                    continue  # refusing is fine; handing on old data is not
                after = rig.q()
                lo, hi = np.minimum(before, after) - 1.5 * TICK, np.maximum(before, after) + 1.5 * TICK
                if not np.all((lo <= q) & (q <= hi)):
                    stale.append((k, q[2], before[2], after[2]))
            applied = {f["id"]: f["applied"] for f in handle.faults()}
            assert applied[late] >= 3 and applied[delay] >= 20, applied
            assert stale == [], f"{len(stale)} of 164 reads handed on old positions: {stale}"


def test_a_silent_servo_is_named_with_register_and_attempts(serial_kind: str) -> None:
    with start_bus(KINDS[serial_kind][0], real_time_factor=SPEED) as handle:
        rig = serial_rig(serial_kind, handle)
        with rig.make() as bus:
            handle.inject("silent:id=4")
            with pytest.raises(CommError) as e:
                bus.read_positions()
            assert e.value.servo_id == 4 and e.value.register == "present position"
            assert 1 <= e.value.attempts <= bus.retry_policy.attempts  # bounded in count (and time)
            assert "servo 4" in str(e.value) and "attempts" in str(e.value)


def test_vanished_port_raises_port_error(serial_kind: str) -> None:
    handle = start_bus(KINDS[serial_kind][0], real_time_factor=SPEED)
    rig = serial_rig(serial_kind, handle)
    bus = rig.make()
    bus.open()
    handle.kill()
    with pytest.raises(CommError, match="unplugged|no reply"):
        for _ in range(3):
            bus.read_positions()
    bus.close()
    handle.stop()


def test_feetech_global_byte_order_does_not_leak_between_buses() -> None:
    with start_bus("so101", factory_zeros="random", seed=SEED, real_time_factor=SPEED) as handle:
        rig = serial_rig("feetech", handle)
        with rig.make() as bus:
            scservo_sdk.PacketHandler(1)  # another (SCS) bus in the process flips the SDK's global byte order
            rig.assert_reads_physics(bus)
            bus.torque(True)
            goal = GOALS["so101"]
            bus.write_goals(goal)
            rig.settle(bus, goal)
        scservo_sdk.PacketHandler(0)


# ---------------------------------------------------------------- calibration through the wire
def test_lerobot_calibration_reads_the_physics_angle(serial_kind: str, tmp_path: Path) -> None:
    """Homing offsets written as LeRobot does (present reads 2047 at the calibration pose)."""
    with start_bus(KINDS[serial_kind][0], factory_zeros="random", seed=SEED, real_time_factor=SPEED) as handle:
        rig = serial_rig(serial_kind, handle)
        entries = {}
        with rig.make() as bus:
            q_cal = np.zeros(len(rig.specs))
            for i, s in enumerate(rig.specs):
                before = rig.q()[i]  # torque is off and the arm may creep: note the pose as it is read
                actual = bus.read_register(s.id, Reg.PRESENT_POSITION)  # homing offset is 0 at the factory
                q_cal[i] = 0.5 * (before + rig.q()[i])
                offset = actual - 2047 if serial_kind == "feetech" else 2047 - actual
                if serial_kind == "feetech":
                    bus._write_eeprom(s.id, Reg.HOMING_OFFSET, offset)
                else:
                    bus.write_register(s.id, Reg.HOMING_OFFSET, offset)
                assert abs(bus.read_register(s.id, Reg.PRESENT_POSITION) - 2047) <= 1
                entries[s.joint] = {"id": s.id, "drive_mode": 0, "homing_offset": offset,
                                    "range_min": 2047 - 900, "range_max": 2047 + 900}
        path = tmp_path / "calib.json"
        path.write_text(json.dumps(entries))
        cals = from_lerobot(path, [s.joint for s in rig.specs], directions=[s.calibration.direction for s in rig.specs])
        specs = [ServoSpec(s.joint, s.id, s.model, cals[s.joint]) for s in rig.specs]
        with rig.make(specs) as bus:
            # armctl's zero is the LeRobot calibration pose
            rig.assert_reads_physics(bus, offset=q_cal)


# ---------------------------------------------------------------- exit policy
@pytest.mark.parametrize("policy", [ExitPolicy.HOLD, ExitPolicy.TORQUE_OFF])
def test_close_applies_the_exit_policy(rig: Rig, policy: ExitPolicy) -> None:
    bus = rig.make(exit_policy=policy)
    with bus:
        bus.torque(True)
    assert not bus.is_open
    truth = rig.truth()
    assert all(truth["torque_enabled"]) == (policy is ExitPolicy.HOLD), truth


def test_rest_exit_policy_glides_to_the_rest_pose_then_releases(rig: Rig) -> None:
    with rig.make(exit_policy=ExitPolicy.REST) as bus:
        bus.torque(True)
        rest = np.clip(bus.read_positions(), bus.lower, bus.upper)
        rest[0] += 0.4 if rest[0] < 0 else -0.4
        bus.rest_pose = rest
    assert not any(rig.truth()["torque_enabled"])
    assert np.max(np.abs(rig.q() - rest)) < math.radians(3.0)


# ---------------------------------------------------------------- ports (no bus)
def test_missing_port_is_named() -> None:
    specs = serial_specs("so101")
    with pytest.raises(PortError, match="/dev/ttyNOPE9 does not exist"):
        FeetechBus("/dev/ttyNOPE9", specs).open()


def test_permission_denied_says_dialout(monkeypatch: pytest.MonkeyPatch) -> None:
    def denied(*a: Any, **k: Any) -> None:
        raise serial.SerialException(errno.EACCES, "could not open port /dev/ttyUSB0: [Errno 13] Permission denied")

    monkeypatch.setattr(serial, "Serial", denied)
    with pytest.raises(PortError, match="permission denied on /dev/ttyUSB0: add your user to the dialout group"):
        DynamixelBus("/dev/ttyUSB0", serial_specs("koch")).open()


def test_port_is_held_exclusively(serial_kind: str) -> None:
    with start_bus(KINDS[serial_kind][0], real_time_factor=SPEED) as handle:
        rig = serial_rig(serial_kind, handle)
        with rig.make():
            with pytest.raises(PortError, match="is busy"):
                rig.make().open()
            with pytest.raises(PortError, match="is busy"):
                open_serial(handle.port, 1_000_000)


def test_latency_timer_warning(tmp_path: Path) -> None:
    (tmp_path / "ttyUSB0").mkdir()
    (tmp_path / "ttyUSB0" / "latency_timer").write_text("16\n")
    warning = latency_warning("/dev/ttyUSB0", tmp_path)
    assert warning is not None and "16 ms" in warning and "set it to 1 ms" in warning
    (tmp_path / "ttyUSB0" / "latency_timer").write_text("1\n")
    assert latency_warning("/dev/ttyUSB0", tmp_path) is None
    assert latency_warning("/dev/pts/9", tmp_path) is None  # not an FTDI adapter


def test_latency_warning_is_exposed_after_open(serial_kind: str, tmp_path: Path) -> None:
    with start_bus(KINDS[serial_kind][0], real_time_factor=SPEED) as handle:
        tty = Path(handle.port).name
        (tmp_path / tty).mkdir()
        (tmp_path / tty / "latency_timer").write_text("16\n")
        rig = serial_rig(serial_kind, handle)
        with rig.make(sysfs=tmp_path) as bus:
            assert bus.latency_warning is not None and "16 ms" in bus.latency_warning
            assert bus.latency_warning in bus.warnings


# ---------------------------------------------------------------- configuration (no bus)
def serial_specs(arm: str) -> list[ServoSpec]:
    joints, _, limits = arm_config(arm)
    return [
        ServoSpec(j["name"], j["id"], j["servo"], JointCalibration(j["zero_ticks"], j["direction"], *limits[j["name"]]))
        for j in joints
    ]


def test_configuration_mistakes_are_refused_before_any_io() -> None:
    specs = serial_specs("so101")
    dup = [specs[0], ServoSpec("elbow_flex", specs[0].id, "sts3215", specs[2].calibration)]
    with pytest.raises(ConfigError, match="configured more than once"):
        FeetechBus("/dev/null", dup)
    with pytest.raises(ConfigError, match="unknown feetech servo model 'xl430-w250'"):
        FeetechBus("/dev/null", [ServoSpec("a", 1, "xl430-w250", specs[0].calibration)])
    with pytest.raises(ConfigError, match="other series"):
        FeetechBus("/dev/null", specs, protocol="scs")
    coarse = JointCalibration(512, 1, -1.0, 1.0, ticks_per_turn=1024)
    with pytest.raises(ConfigError, match="1024 ticks/turn but a sts3215 has 4096"):
        FeetechBus("/dev/null", [ServoSpec("a", 1, "sts3215", coarse)])


def test_broadcast_ping_frames_and_duplicates_are_parsed() -> None:
    status = protocol_dxl.status
    packets = DynamixelPackets(None, dynamixel_sdk.PacketHandler(2.0))
    wire = status(1, 0, bytes([0xB0, 0x04, 46])) + status(1, 0, bytes([0xB0, 0x04, 46])) + status(2, 0, b"\x24\x04\x2e")
    broken = bytearray(status(3, 0, b"\x24\x04\x2e"))
    broken[-1] ^= 0xFF
    frames, corrupt = packets.ping_frames(wire + bytes(broken))
    assert [(sid, packets.ping_model(p)) for sid, p in frames] == [(1, (1200, 46)), (1, (1200, 46)), (2, (1060, 46))]
    assert corrupt == 1


@pytest.mark.parametrize("vendor", ["dynamixel", "feetech"])
def test_broadcast_ping_scan_counts_a_cut_frame_and_reads_on_past_a_garbled_length(vendor: str) -> None:
    """One scanner serves the bus's handshake and ``armctl scan``/``armctl setup-servo``: a reply cut short
    by the end of the listening window is a corrupt reply (two servos on one id, a noisy line), and a frame
    whose length field is garbled does not hide the servos answering after it."""
    if vendor == "dynamixel":
        packets: DynamixelPackets | FeetechPackets = DynamixelPackets(None, dynamixel_sdk.PacketHandler(2.0))
        ping = [protocol_dxl.status(i, 0, b"\xb0\x04\x2e") for i in (1, 2, 3)]
        garbled = bytearray(ping[0])
        garbled[5] = 0xF0  # LEN far past the stream's end
    else:
        packets = FeetechPackets(None, scservo_sdk.PacketHandler(0))
        ping = [protocol_feetech.status(i, 0, b"") for i in (1, 2, 3)]
        garbled = bytearray(ping[0])
        garbled[3] = 0x09
    frames, corrupt = packets.ping_frames(bytes(garbled) + ping[1] + ping[2])
    assert [sid for sid, _ in frames] == [2, 3] and corrupt == 1
    frames, corrupt = packets.ping_frames(ping[0] + ping[1][:-2])
    assert [sid for sid, _ in frames] == [1] and corrupt == 1


def test_a_feetech_state_read_never_takes_the_length_of_another_block_or_grows_past_its_bound() -> None:
    """A servo that keeps missing its replies owes one length after another (``FeetechBus._state_span``):
    the spans grow, but never to the length of the status block the control loop polls (a late reply
    of one would pass for the other: a reply says only its length) nor more than STALE_EXTRA bytes."""
    from armctl.drivers.feetech import STALE_EXTRA

    bus = FeetechBus("/dev/null", serial_specs("so101"))
    start, base = bus.state_block
    status = bus._other_blocks["status"][1]
    assert base < status <= base + 3 + (start - 40)  # the spans down to Torque Enable (40) could reach it
    asked = []
    for _ in range(40):
        span = bus._state_span()
        asked.append(span)
        bus._note_answers({3: span[1]}, {})  # servo 3 misses every read
    lengths = {n for _, n in asked}
    assert status not in lengths and max(lengths) <= base + STALE_EXTRA and len(lengths) == STALE_EXTRA + 1
    assert all(s <= start and s + n >= start + base for s, n in asked)  # every span holds the state block


def test_feetech_leftover_replies_are_counted_by_id_and_length_past_garbage_and_a_bad_checksum() -> None:
    """The bytes a Feetech read throws away are read for the late replies in them (each is one reply the
    driver no longer waits for: ``FeetechBus._state_span``); the frames come from the emulator's encoder."""
    packets = FeetechPackets(None, scservo_sdk.PacketHandler(0))
    late = [protocol_feetech.status(3, 0, bytes(range(11))), protocol_feetech.status(5, 0x20, bytes(13))]
    broken = bytearray(protocol_feetech.status(4, 0, bytes(12)))
    broken[-1] ^= 0xFF
    stream = b"\x00\xff" + late[0] + bytes(broken) + late[1] + late[0][:7]
    assert packets.status_frames(stream) == [(3, 11), (5, 13)]


# ---------------------------------------------------------------- SDK quirks on a bare pty
class OneShotServo:
    """A pty whose other end answers the first request with ``reply`` (a crafted status packet)."""

    def __init__(self, reply: bytes) -> None:
        self.master, self.slave = os.openpty()
        self.port = os.ttyname(self.slave)
        self.reply = reply
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self) -> None:
        r, _, _ = select.select([self.master], [], [], 5.0)
        if r:
            os.read(self.master, 1024)
            os.write(self.master, self.reply)

    def close(self) -> None:
        self.thread.join(1.0)
        os.close(self.master)
        os.close(self.slave)


def test_dynamixel_short_crc_valid_reply_is_refused_where_the_sdk_returns_garbage() -> None:
    short = protocol_dxl.status(1, 0, b"\x10\x02")  # a CRC-valid reply with 2 of the 4 bytes asked for
    servo = OneShotServo(short)
    port = open_port_handler(dynamixel_sdk.PortHandler, servo.port, 1_000_000)
    value, result, _ = dynamixel_sdk.PacketHandler(2.0).read4ByteTxRx(port, 1, 132)
    assert result == dynamixel_sdk.COMM_SUCCESS and value != 0x0210  # the SDK's garbage
    port.closePort()
    servo.close()

    servo = OneShotServo(short)
    bus = DynamixelBus(servo.port, serial_specs("koch"))
    bus._open_port()
    with pytest.raises(CommError, match="servo 1 sent 2 data bytes, expected 4"):
        bus._read_raw(1, bus.models[0].reg(Reg.PRESENT_POSITION), "present position")
    bus._disconnect()
    servo.close()


@pytest.mark.parametrize(("data", "sdk_does"), [(b"\x10", "garbage"), (b"", "IndexError")])
def test_feetech_short_reply_is_a_comm_error(data: bytes, sdk_does: str) -> None:
    scs = scservo_sdk
    short = protocol_feetech.status(1, 0, data)  # a valid checksum, fewer than the two bytes asked for
    servo = OneShotServo(short)
    port = open_port_handler(scs.PortHandler, servo.port, 1_000_000)
    if sdk_does == "IndexError":
        with pytest.raises(IndexError):
            scs.PacketHandler(0).read2ByteTxRx(port, 1, 56)
    else:  # the checksum byte is taken as data
        value, result, _ = scs.PacketHandler(0).read2ByteTxRx(port, 1, 56)
        assert result == scs.COMM_SUCCESS and value == 0x10 | (short[-1] << 8)
    port.closePort()
    servo.close()

    servo = OneShotServo(short)
    bus = FeetechBus(servo.port, serial_specs("so101"))
    bus._open_port()
    with pytest.raises(CommError, match=f"servo 1 sent {len(data)} data bytes, expected 2"):
        bus._read_raw(1, bus.models[0].reg(Reg.PRESENT_POSITION), "present position")
    bus._disconnect()
    servo.close()


class LateServo(OneShotServo):
    """Answers after ``delay`` [s]: longer than one wait of the port's readPort, well within the SDK's timeout."""

    delay = 0.005

    def _serve(self) -> None:
        r, _, _ = select.select([self.master], [], [], 5.0)
        if r:
            os.read(self.master, 1024)
            time.sleep(self.delay)
            os.write(self.master, self.reply)


@pytest.mark.parametrize("vendor", ["dynamixel", "feetech"])
def test_port_waits_for_a_late_reply_and_times_out_without_one(vendor: str) -> None:
    if vendor == "dynamixel":
        base, ph, ok, timeout = dynamixel_sdk.PortHandler, dynamixel_sdk.PacketHandler(2.0), \
            dynamixel_sdk.COMM_SUCCESS, dynamixel_sdk.COMM_RX_TIMEOUT
        reply = protocol_dxl.status(1, 0, b"\x34\x12")
    else:
        base, ph, ok, timeout = scservo_sdk.PortHandler, scservo_sdk.PacketHandler(0), \
            scservo_sdk.COMM_SUCCESS, scservo_sdk.COMM_RX_TIMEOUT
        reply = protocol_feetech.status(1, 0, b"\x34\x12")
    servo = LateServo(reply)
    port = open_port_handler(base, servo.port, 1_000_000)
    value, result, _ = ph.read2ByteTxRx(port, 1, 56)
    assert (result, value) == (ok, 0x1234)
    value, result, _ = ph.read2ByteTxRx(port, 1, 56)  # nobody answers this one
    assert result == timeout
    port.closePort()
    servo.close()


def _settled_counters(handle: Any) -> dict[str, Any]:
    """The bus's byte counters once they stop changing: the bus counts a reply after writing it,
    so a client can hold the reply before the counter moves."""
    last = handle.request("counters")
    deadline = time.monotonic() + 1.0
    while time.monotonic() < deadline:
        time.sleep(0.02)
        now = handle.request("counters")
        if (now["bytes_in"], now["bytes_out"]) == (last["bytes_in"], last["bytes_out"]):
            return now
        last = now
    return last


def test_packet_sizes_are_the_bytes_a_control_tick_puts_on_the_wire(serial_kind: str) -> None:
    arm, _ = KINDS[serial_kind]
    with start_bus(arm, real_time_factor=SPEED) as handle:
        with serial_rig(serial_kind, handle).make() as bus:
            sizes = bus.packet_sizes()
            start, length = bus.state_block
            assert length >= 8 and bus.goal_register.size in (2, 4)
            q = np.clip(bus.read_positions(), bus.lower, bus.upper)  # a joint may rest just past a limit
            before = _settled_counters(handle)
            bus.write_goals(q)
            bus.read_state()
            after = _settled_counters(handle)
    assert after["bytes_in"] - before["bytes_in"] == sizes["sync_write"] + sizes["read_request"]
    assert after["bytes_out"] - before["bytes_out"] == sizes["read_replies"]
    n = 6
    if serial_kind == "dynamixel":  # the manual's formulas: sync write 14+N(1+X), request 14+N, replies N(11+X)
        assert sizes == {"sync_write": 14 + n * 5, "read_request": 14 + n, "read_replies": n * (11 + length)}
    else:  # Feetech: 8+N(1+X), 8+N, N(6+X)
        assert sizes == {"sync_write": 8 + n * 3, "read_request": 8 + n, "read_replies": n * (6 + length)}


# ---------------------------------------------------------------- SCS0009 (no sync read, 1024 steps over 300 deg)
SCS_MJCF = """<mujoco model="scs2">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast"/>
  <default>
    <!-- SCS0009: 0.23 N·m stall; two small links turning about vertical axes (no gravity load). -->
    <joint axis="0 0 1" limited="true" damping="0.05" frictionloss="0.005" armature="0.002"/>
  </default>
  <worldbody>
    <body name="l1" pos="0 0 0.05">
      <joint name="pan" range="-2.0 2.0"/>
      <geom type="box" pos="0.02 0 0" size="0.02 0.008 0.005" mass="0.01"/>
      <body name="l2" pos="0.04 0 0.012">
        <joint name="tilt" range="-2.0 2.0"/>
        <geom type="box" pos="0.02 0 0" size="0.02 0.008 0.005" mass="0.008"/>
        <site name="tip" pos="0.04 0 0"/>
      </body>
    </body>
  </worldbody>
  <keyframe><key name="rest" qpos="0 0"/></keyframe>
</mujoco>
"""
SCS_TOML = """[arm]
name = "scs2"
mjcf = "scs2.xml"
tip = "tip"
base = ""
vendor = "feetech"
protocol = "scs"
baud = 1000000
ik_mode = "position"
tool_axis = [1.0, 0.0, 0.0]
approach = [1.0, 0.0, 0.0]
home = "rest"
rest = "rest"
example_target = [0.06, 0.03, 0.06]

[[joint]]
name = "pan"
id = 1
servo = "scs0009"
direction = 1
zero_ticks = 512

[[joint]]
name = "tilt"
id = 2
servo = "scs0009"
direction = -1
zero_ticks = 512
"""


def test_scs0009_is_read_one_by_one_and_moves_to_the_angle_asked(tmp_path: Path) -> None:
    """An arm of two SCS0009 on the virtual bus (``armctl sim-bus --arm <folder>``), driven by FeetechBus.

    The SCS servos answer no sync read (the emulator stays silent to 0x82, as an
    SCS does): the driver reads them one by one. A step is 300/1024 deg, not
    360/1024 (issue 12, section 3): the angle asked for is the angle in physics.
    """
    (tmp_path / "scs2.xml").write_text(SCS_MJCF)
    (tmp_path / "arm.toml").write_text(SCS_TOML)
    from armctl.controller.config import load_arm

    config = load_arm(tmp_path / "arm.toml")
    specs = config.servo_specs()
    with start_bus(str(tmp_path / "arm.toml"), real_time_factor=SPEED) as handle:
        # the emulator refuses sync read for SCS servos: nothing comes back
        with serial.Serial(handle.port, 1_000_000, timeout=0.05) as raw:
            raw.write(protocol_feetech.packet(0xFE, 0x82, bytes([56, 2, 1, 2])))
            assert raw.read(64) == b""
        with FeetechBus(handle.port, specs, protocol="scs", retry=TEST_RETRY) as bus:
            rig_q = lambda: np.array(handle.truth()["q"])  # noqa: E731
            before = rig_q()
            q = bus.read_positions()
            after = rig_q()
            step = 2 * math.pi / (1024 * 360 / 300)
            assert np.all(np.abs(q - 0.5 * (before + after)) <= 0.5 * np.abs(after - before) + 1.5 * step)
            bus.torque(True)
            goal = np.array([1.0, -0.8])
            bus.write_goals(goal)
            end = time.monotonic() + 10.0
            while np.max(np.abs(rig_q() - goal)) > 2 * step and time.monotonic() < end:
                time.sleep(0.02)
            assert np.max(np.abs(rig_q() - goal)) <= 2 * step, f"physics {rig_q()}, asked {goal}"
            assert np.max(np.abs(bus.read_positions() - rig_q())) <= 2 * step
            bus.torque(False)
