"""Feetech STS/SCS registers that change what the firmware does (issue 12, section 3).

VirtualServo on the real World, stepped by hand (deterministic, no pty):
voltage and temperature limits with their status bits and the Unloading
Condition, Maximum Acceleration, the dead zones and Minimum Startup Force,
and the Operating Mode range -- each judged from the physics or the status
byte, as a user of the servo would see it. Sources are named in sim/servos.py
and sim/README.md.
"""

from __future__ import annotations

import math

import numpy as np

from armctl.models import arm_dir
from armctl.sim.servo_vendor import WriteResult
from armctl.sim.servos import VirtualServo
from armctl.sim.tables import FEETECH_ERROR_BITS, Reg, table
from armctl.sim.world import World

STEP = 2 * math.pi / 4096  # STS3215 [rad/step]
PAN = 0  # the SO-101's shoulder_pan turns about a vertical axis: no gravity load
VOLTAGE_BIT = 1 << FEETECH_ERROR_BITS["input_voltage"]
OVERHEAT_BIT = 1 << FEETECH_ERROR_BITS["overheating"]


def so101() -> World:
    """The SO-101 at rest with every servo but the pan's holding (limp, its jaw would rest on the table)."""
    names = ["shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper"]
    w = World(arm_dir("so101") / "so101.xml", names, ["sts3215"] * 6, keyframe="rest")
    q = w.snapshot().q
    for i in range(1, w.n):
        w.command(i, goal=float(q[i]), torque_enabled=True)
    return w


def servo(world: World, joint: int = PAN) -> VirtualServo:
    return VirtualServo(table("sts3215"), world, joint, servo_id=joint + 1, baud=1_000_000, factory_zero=2048)


def write(s: VirtualServo, reg: Reg, value: int) -> WriteResult:
    return s.write(s.table.spec(reg).address, s.table.pack(reg, value), s.world.snapshot())


def read(s: VirtualServo, reg: Reg) -> int:
    spec = s.table.spec(reg)
    return s.table.unpack(reg, s.read(spec.address, spec.size, s.world.snapshot()))


def torque_on(s: VirtualServo) -> None:
    write(s, Reg.GOAL_POSITION, read(s, Reg.PRESENT_POSITION))
    write(s, Reg.TORQUE_ENABLE, 1)


def test_the_12v_sts3215_takes_its_own_supply_without_a_voltage_error():
    """SO-101 servos are the 12 V STS3215: Max Input Voltage must be above the 12 V supply."""
    w = so101()
    s = servo(w)
    w.step(0.05)
    volts = read(s, Reg.PRESENT_INPUT_VOLTAGE)
    assert read(s, Reg.MIN_VOLTAGE_LIMIT) <= volts <= read(s, Reg.MAX_VOLTAGE_LIMIT)
    assert not read(s, Reg.HARDWARE_ERROR_STATUS) & VOLTAGE_BIT


def test_voltage_limit_sets_the_status_bit_and_unloading_condition_decides_the_torque():
    w = so101()
    s = servo(w)
    torque_on(s)
    write(s, Reg.MAX_VOLTAGE_LIMIT, 100)  # 10.0 V: the 12 V supply is now too high
    w.step(0.05)
    assert read(s, Reg.HARDWARE_ERROR_STATUS) & VOLTAGE_BIT
    assert read(s, Reg.TORQUE_ENABLE) == 1  # factory Unloading Condition (44) does not unload on voltage
    write(s, Reg.UNLOADING_CONDITION, read(s, Reg.UNLOADING_CONDITION) | VOLTAGE_BIT)
    w.step(0.05)
    assert read(s, Reg.TORQUE_ENABLE) == 0 and not w.snapshot().torque_enabled[PAN]


def test_temperature_limit_raises_overheat_and_unloads():
    w = so101()
    s = servo(w)
    torque_on(s)
    w.step(0.05)
    assert not read(s, Reg.HARDWARE_ERROR_STATUS) & OVERHEAT_BIT
    write(s, Reg.TEMPERATURE_LIMIT, 20)  # [°C]: below the room the servo sits in
    w.step(0.05)
    assert read(s, Reg.HARDWARE_ERROR_STATUS) & OVERHEAT_BIT
    assert not w.snapshot().torque_enabled[PAN]  # factory Unloading Condition 44 has the overheat bit


def test_maximum_acceleration_caps_the_profile():
    w = so101()
    s = servo(w)
    torque_on(s)
    write(s, Reg.ACCELERATION, 0)  # 0: as fast as the motor goes
    write(s, Reg.MAXIMUM_ACCELERATION, 5)  # 5 x 100 steps/s^2 = 0.77 rad/s^2
    q0 = float(w.snapshot().q[PAN])
    write(s, Reg.GOAL_POSITION, read(s, Reg.PRESENT_POSITION) + 1000)
    w.step(0.4)
    cap = 5 * 100 * STEP
    moved = float(w.snapshot().q[PAN]) - q0
    assert 0.0 < moved <= 0.5 * cap * 0.4**2 + 3 * STEP


def test_goal_inside_the_dead_zone_does_not_move_the_servo():
    w = so101()
    s = servo(w)
    torque_on(s)
    w.step(0.2)
    write(s, Reg.CW_DEAD_ZONE, 20)
    write(s, Reg.CCW_DEAD_ZONE, 20)  # [steps]
    p0, q0 = read(s, Reg.PRESENT_POSITION), float(w.snapshot().q[PAN])
    write(s, Reg.GOAL_POSITION, p0 + 15)
    w.step(0.5)
    assert abs(float(w.snapshot().q[PAN]) - q0) < 2 * STEP  # inside the zone: counted as reached
    write(s, Reg.GOAL_POSITION, p0 + 60)
    w.step(0.5)
    reached = read(s, Reg.PRESENT_POSITION)
    assert reached - p0 >= 30 and abs(reached - (p0 + 60)) <= 20 + 2  # it went, and rests inside the zone


def test_minimum_startup_force_breaks_static_friction():
    w = so101()
    s = servo(w)
    write(s, Reg.POSITION_P_GAIN, 1)  # a weak loop: 30 steps of error give 0.75 % duty, below the friction
    write(s, Reg.POSITION_D_GAIN, 0)
    write(s, Reg.MINIMUM_STARTUP_FORCE, 0)
    torque_on(s)
    w.step(0.2)
    p0 = read(s, Reg.PRESENT_POSITION)
    write(s, Reg.GOAL_POSITION, p0 + 30)
    w.step(0.5)
    assert abs(read(s, Reg.PRESENT_POSITION) - p0) <= 1  # stuck: the output cannot beat the gear friction
    write(s, Reg.MINIMUM_STARTUP_FORCE, 100)  # 10 % of full output outside the dead zones
    w.step(0.5)
    assert read(s, Reg.PRESENT_POSITION) - p0 >= 25


def test_sts_operating_mode_outside_0_to_3_is_not_taken():
    w = so101()
    s = servo(w)
    assert write(s, Reg.OPERATING_MODE, 3) is WriteResult.OK and read(s, Reg.OPERATING_MODE) == 3
    write(s, Reg.OPERATING_MODE, 4)
    assert read(s, Reg.OPERATING_MODE) == 3
    write(s, Reg.OPERATING_MODE, 200)
    assert read(s, Reg.OPERATING_MODE) == 3
    write(s, Reg.OPERATING_MODE, 0)
    assert read(s, Reg.OPERATING_MODE) == 0


def test_dead_zone_follows_the_mount_sign():
    """CCW (increasing steps) is the joint's negative direction on a servo mounted the other way round."""
    w = so101()
    s = VirtualServo(table("sts3215"), w, PAN, servo_id=1, baud=1_000_000, factory_zero=2048, mount_sign=-1)
    torque_on(s)
    w.step(0.2)
    write(s, Reg.CW_DEAD_ZONE, 0)
    write(s, Reg.CCW_DEAD_ZONE, 30)
    p0, q0 = read(s, Reg.PRESENT_POSITION), float(w.snapshot().q[PAN])
    write(s, Reg.GOAL_POSITION, p0 + 20)  # inside the CCW zone
    w.step(0.4)
    assert abs(float(w.snapshot().q[PAN]) - q0) < 2 * STEP
    write(s, Reg.GOAL_POSITION, p0 - 20)  # CW: no zone, it goes
    w.step(0.4)
    assert read(s, Reg.PRESENT_POSITION) - p0 <= -15
