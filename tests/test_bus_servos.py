"""Register semantics of VirtualServo on the real World, stepped by hand (deterministic, no pty).

Offsets, reverse mode, wrap, profile and speed registers, goal time,
velocity mode, torque limit, ID/baud and factory reset: what the manuals
say the firmware does, checked against the physics.
"""

from __future__ import annotations

import math

import pytest

from armctl.models import arm_dir
from armctl.sim.servo_vendor import WriteResult
from armctl.sim.servos import VirtualServo
from armctl.sim.tables import Reg, table
from armctl.sim.world import World

TICK = 2 * math.pi / 4096


def koch_world() -> World:
    names = ["shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper"]
    motors = ["xl430-w250", "xl430-w250", "xl330-m288", "xl330-m288", "xl330-m288", "xl330-m288"]
    return World(arm_dir("koch") / "koch.xml", names, motors, keyframe="rest")


def so101_world() -> World:
    names = ["shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper"]
    return World(arm_dir("so101") / "so101.xml", names, ["sts3215"] * 6, keyframe="rest")


def servo(world: World, model: str, joint: int = 0, *, zero: float = 2048, sign: int = 1) -> VirtualServo:
    t = table(model)
    return VirtualServo(t, world, joint, servo_id=joint + 1, baud=1_000_000, factory_zero=zero, mount_sign=sign)


def write(s: VirtualServo, reg: Reg, value: int) -> WriteResult:
    return s.write(s.table.spec(reg).address, s.table.pack(reg, value), s.world.snapshot())


def read(s: VirtualServo, reg: Reg) -> int:
    spec = s.table.spec(reg)
    return s.table.unpack(reg, s.read(spec.address, spec.size, s.world.snapshot()))


def test_dynamixel_present_is_actual_plus_homing_offset():
    w = koch_world()
    s = servo(w, "xl430-w250", zero=1000, sign=-1)
    q = float(w.snapshot().q[0])
    actual = 1000 - q / TICK
    assert read(s, Reg.PRESENT_POSITION) == round(actual)
    assert write(s, Reg.HOMING_OFFSET, -300) is WriteResult.OK
    assert read(s, Reg.PRESENT_POSITION) == round(actual - 300)


def test_dynamixel_reverse_mode_mirrors_position_and_keeps_goals_consistent():
    w = koch_world()
    s = servo(w, "xl430-w250", joint=0)
    normal = read(s, Reg.PRESENT_POSITION)
    assert write(s, Reg.DRIVE_MODE, 1) is WriteResult.OK
    mirrored = read(s, Reg.PRESENT_POSITION)
    assert mirrored == 4096 - normal
    write(s, Reg.GOAL_POSITION, mirrored + 100)  # +100 in reverse mode turns the joint the other way
    assert s.goal_to_q(mirrored + 100) == pytest.approx(float(w.snapshot().q[0]) - 100 * TICK, abs=TICK)


def test_feetech_present_is_actual_minus_offset_and_wraps_at_one_turn():
    w = so101_world()
    s = servo(w, "sts3215", zero=100)  # shoulder pan near the encoder's low end
    actual = read(s, Reg.PRESENT_POSITION)
    assert actual == pytest.approx(100, abs=1)
    write(s, Reg.HOMING_OFFSET, 300)
    assert read(s, Reg.PRESENT_POSITION) == (actual - 300) % 4096  # wraps to ~3896: the classic calibration trap


def test_profile_velocity_register_sets_how_fast_the_joint_moves():
    w = koch_world()
    s = servo(w, "xl430-w250", joint=0)  # shoulder pan: no gravity
    p0 = read(s, Reg.PRESENT_POSITION)
    write(s, Reg.PROFILE_VELOCITY, 50)  # 50 x 0.229 rpm = 1.2 rad/s
    write(s, Reg.GOAL_POSITION, p0)
    write(s, Reg.TORQUE_ENABLE, 1)
    write(s, Reg.GOAL_POSITION, p0 + 400)  # 0.61 rad: half a second at 1.2 rad/s
    w.step(0.25)
    mid = read(s, Reg.PRESENT_POSITION) - p0
    assert 120 < mid < 280  # about half way, not there
    w.step(0.75)
    assert read(s, Reg.PRESENT_POSITION) - p0 == pytest.approx(400, abs=4)
    assert read(s, Reg.MOVING) == 0


def test_feetech_goal_time_spreads_the_move_when_goal_speed_is_zero():
    w = so101_world()
    q = w.snapshot().q
    for i in range(1, w.n):  # the other servos hold the arm up: limp, its jaw would drag on the table
        w.command(i, goal=float(q[i]), torque_enabled=True)
    s = servo(w, "sts3215", joint=0)
    p0 = read(s, Reg.PRESENT_POSITION)
    write(s, Reg.GOAL_POSITION, p0)
    write(s, Reg.TORQUE_ENABLE, 1)
    addr = s.table.spec(Reg.GOAL_POSITION).address  # goal, goal time [ms], goal speed in one write
    s.write(addr, (p0 + 400).to_bytes(2, "little") + (1000).to_bytes(2, "little") + bytes(2), w.snapshot())
    w.step(0.5)
    assert 120 < read(s, Reg.PRESENT_POSITION) - p0 < 280
    w.step(1.0)
    assert read(s, Reg.PRESENT_POSITION) - p0 == pytest.approx(400, abs=6)


def test_velocity_mode_turns_the_joint_at_goal_velocity():
    w = koch_world()
    s = servo(w, "xl430-w250", joint=0)
    assert write(s, Reg.OPERATING_MODE, 1) is WriteResult.OK
    write(s, Reg.TORQUE_ENABLE, 1)
    q0 = float(w.snapshot().q[0])
    write(s, Reg.GOAL_VELOCITY, -40)  # 40 x 0.229 rpm = 0.96 rad/s, negative: the other way
    w.step(0.5)
    q1 = float(w.snapshot().q[0])
    assert q1 - q0 == pytest.approx(-0.96 * 0.5, rel=0.25)
    assert read(s, Reg.PRESENT_VELOCITY) == pytest.approx(-40, abs=6)


def test_torque_limit_zero_lets_gravity_win():
    w = so101_world()
    s = servo(w, "sts3215", joint=2)  # elbow: raise the forearm off its rest, where gravity pulls on it
    p = read(s, Reg.PRESENT_POSITION)
    write(s, Reg.GOAL_POSITION, p)
    write(s, Reg.TORQUE_ENABLE, 1)
    write(s, Reg.GOAL_POSITION, p - 800)
    w.step(1.5)
    held = read(s, Reg.PRESENT_POSITION)
    assert held == pytest.approx(p - 800, abs=40)
    write(s, Reg.TORQUE_LIMIT, 0)
    w.step(1.0)
    assert abs(read(s, Reg.PRESENT_POSITION) - held) > 100
    assert read(s, Reg.TORQUE_ENABLE) == 1  # still "on", just without force


def test_present_load_has_the_sign_of_the_effort_through_the_mount():
    w = so101_world()
    up = servo(w, "sts3215", joint=2, sign=1)
    down = servo(w, "sts3215", joint=3, sign=-1)
    for s in (up, down):
        write(s, Reg.GOAL_POSITION, read(s, Reg.PRESENT_POSITION))
        write(s, Reg.TORQUE_ENABLE, 1)
    w.step(0.5)
    snap = w.snapshot()
    for s in (up, down):
        effort = float(snap.effort[s.joint])
        load = read(s, Reg.PRESENT_LOAD)
        assert load == pytest.approx(s.mount_sign * effort / 2.94 * 1000, abs=15)


def test_id_and_baud_writes_and_factory_reset():
    w = koch_world()
    s = servo(w, "xl330-m288", joint=5)
    assert write(s, Reg.ID, 17) is WriteResult.OK and s.id == 17
    assert write(s, Reg.BAUD_RATE, 4) is WriteResult.OK and s.baud == 2_000_000
    assert write(s, Reg.BAUD_RATE, 9) is WriteResult.DATA_RANGE
    assert write(s, Reg.ID, 253) is WriteResult.DATA_RANGE
    s.factory_reset(keep_id=True, keep_baud=False)
    assert (s.id, s.baud) == (17, 57_600)
    s.factory_reset(keep_id=False, keep_baud=False)
    assert (s.id, s.baud) == (1, 57_600)


def test_dynamixel_shutdown_register_decides_whether_overload_drops_torque():
    w = koch_world()
    s = servo(w, "xl430-w250", joint=0)
    write(s, Reg.SHUTDOWN, 0)  # report overload, keep going
    write(s, Reg.GOAL_POSITION, read(s, Reg.PRESENT_POSITION))
    write(s, Reg.TORQUE_ENABLE, 1)
    w.set_external_torque(0, 5.0)
    w.step(3.0)
    assert read(s, Reg.HARDWARE_ERROR_STATUS) == 0x20
    assert read(s, Reg.TORQUE_ENABLE) == 1


def test_dynamixel_multi_turn_count_is_kept_in_extended_mode():
    w = koch_world()
    s = servo(w, "xl430-w250", joint=0, zero=4000)  # the pan at q=0 sits near the encoder's wrap
    assert write(s, Reg.OPERATING_MODE, 4) is WriteResult.OK  # extended position: no limits, many turns
    p0 = read(s, Reg.PRESENT_POSITION)
    write(s, Reg.GOAL_POSITION, p0)
    write(s, Reg.TORQUE_ENABLE, 1)
    write(s, Reg.GOAL_POSITION, p0 + 300)  # across the 4095/0 wrap of the encoder
    w.step(1.0)
    assert read(s, Reg.PRESENT_POSITION) == pytest.approx(p0 + 300, abs=4)  # 4300-ish, not 200
    write(s, Reg.TORQUE_ENABLE, 0)
    assert s.clear_multi_turn()
    assert read(s, Reg.PRESENT_POSITION) == pytest.approx(p0 + 300 - 4096, abs=4)


# ------------------------------------------------------------------ issue 12: Dynamixel behaviour
def test_dynamixel_time_based_profile_takes_profile_velocity_as_the_move_time():
    """e-Manual "Drive Mode(10)" bit 2 and "Profile Velocity(112)": Profile Velocity is the time span of the
    move [ms] and Profile Acceleration the acceleration time [ms], whatever the distance."""
    w = koch_world()
    s = servo(w, "xl430-w250", joint=0)  # shoulder pan: no gravity
    assert write(s, Reg.DRIVE_MODE, 4) is WriteResult.OK
    write(s, Reg.PROFILE_VELOCITY, 1000)  # the whole move: 1 s
    write(s, Reg.PROFILE_ACCELERATION, 200)  # accelerating for 0.2 s, braking for 0.2 s
    p0 = read(s, Reg.PRESENT_POSITION)
    write(s, Reg.GOAL_POSITION, p0)
    write(s, Reg.TORQUE_ENABLE, 1)
    for distance in (300, 900):
        start = read(s, Reg.PRESENT_POSITION)
        write(s, Reg.GOAL_POSITION, start + distance)
        w.step(0.5)
        assert read(s, Reg.POSITION_TRAJECTORY) - start == pytest.approx(distance / 2, rel=0.05)  # symmetric
        w.step(0.52)
        assert read(s, Reg.POSITION_TRAJECTORY) - start == distance
        w.step(0.5)
        assert read(s, Reg.PRESENT_POSITION) - start == pytest.approx(distance, abs=6)
    assert write(s, Reg.TORQUE_ENABLE, 0) is WriteResult.OK
    assert write(s, Reg.PROFILE_VELOCITY, 32_738) is WriteResult.DATA_RANGE  # time-based: 0..32737 [ms]


def test_dynamixel_current_based_position_mode_limits_torque_not_speed():
    """Operating Mode 5 (current-based position, as LeRobot runs the Koch gripper): Goal Current bounds the
    current, so the torque, the position loop may use: the gripper closes pushing with that current the
    whole way (a PWM duty limit would push less and less as it speeds up), holds an object it can push,
    and gives way to a larger force while still pushing with the set current."""
    def close(goal_current: int, load: float) -> tuple[int, float, int]:
        w = koch_world()
        s = servo(w, "xl330-m288", joint=5)  # gripper
        assert write(s, Reg.OPERATING_MODE, 5) is WriteResult.OK
        write(s, Reg.GOAL_CURRENT, goal_current)
        p0 = read(s, Reg.PRESENT_POSITION)
        write(s, Reg.GOAL_POSITION, p0)
        write(s, Reg.TORQUE_ENABLE, 1)
        w.set_external_torque(5, -load)  # the object pushes back against closing
        q0 = float(w.snapshot().q[5])
        write(s, Reg.GOAL_POSITION, p0 + 400)  # 0.6 rad further closed
        w.step(0.1)
        moving_current = read(s, Reg.PRESENT_CURRENT)
        w.step(1.5)
        return moving_current, float(w.snapshot().q[5]) - q0, read(s, Reg.PRESENT_CURRENT)

    moving_current, moved, _ = close(300, 0.0)  # 300 mA of the 1.47 A stall current: 0.11 N·m
    assert moving_current == pytest.approx(300, rel=0.15)  # under way, still at the set current
    assert moved == pytest.approx(400 * TICK, abs=4 * TICK)
    _, moved, _ = close(300, 0.06)  # an object it can push: there, short by the P loop's sag (0.06 / 1.2 N·m/rad)
    assert 400 * TICK - 0.07 < moved < 400 * TICK
    _, moved, current = close(300, 0.2)  # more than 300 mA can hold: it gives way, pushing with 300 mA
    assert moved < 0
    assert abs(current) == pytest.approx(300, rel=0.1)
