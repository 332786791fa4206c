"""The SO-101's virtual bus (Feetech STS, little-endian) and an SCS bus (big-endian), via scservo_sdk.

scservo_sdk keeps the byte order in a module global set by
``PacketHandler(0|1)`` (the last one created wins), so every test makes its
own handler right before using it.
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest
import scservo_sdk as scs

from armctl.models import arm_dir
from armctl.sim.bus import load_arm
from armctl.sim.server import BusServer
from armctl.sim.servos import VirtualServo
from armctl.sim.tables import table
from armctl.sim.world import World
from armctl.sim.launch import start_bus

ARM = load_arm("so101")
IDS = [j.id for j in ARM.joints]
BAUD = ARM.baud

ADDR_MODEL, ADDR_ID, ADDR_MAX_LIMIT, ADDR_OFFSET = 3, 5, 11, 31
ADDR_PROTECTION_TIME = 35
ADDR_TORQUE, ADDR_ACC, ADDR_GOAL, ADDR_SPEED, ADDR_LOCK = 40, 41, 42, 46, 55
ADDR_PRESENT, ADDR_STATUS = 56, 65


@pytest.fixture(scope="module")
def so101():
    with start_bus("so101") as bus:
        yield bus


@pytest.fixture
def ft(so101):
    port = scs.PortHandler(so101.port)
    assert port.openPort() and port.setBaudRate(BAUD)
    ph = scs.PacketHandler(0)
    yield port, ph
    for i in IDS:
        rx(ph.write1ByteTxRx, port, i, ADDR_TORQUE, 0)
    so101.clear()
    port.closePort()


def rx(call, *args):
    """An SDK call that expects a reply, tried again if the reply was lost.

    A loaded machine can deschedule the bus process past the SDK's ~34 ms
    reply timeout; these tests are about what the replies say, not about
    latency, so a lost reply is retried (every call used is idempotent).
    """
    for _ in range(3):
        out = call(*args)
        if out[-2] not in (scs.COMM_RX_TIMEOUT, scs.COMM_RX_CORRUPT):
            break
    return out


def group(call):
    """A group read (sync/bulk) tried again if a reply was lost; returns the COMM result."""
    for _ in range(3):
        result = call()
        if result not in (scs.COMM_RX_TIMEOUT, scs.COMM_RX_CORRUPT):
            break
    return result


def ok(call, *args):
    """``rx`` that must succeed; returns the status packet's error byte."""
    result, error = rx(call, *args)[-2:]
    assert result == scs.COMM_SUCCESS, scs.PacketHandler(0).getTxRxResult(result)
    return error


def present(port, ph, sid: int) -> int:
    v, result, _ = rx(ph.read2ByteTxRx, port, sid, ADDR_PRESENT)
    assert result == scs.COMM_SUCCESS
    return scs.SCS_TOHOST(v, 15)


def sync_read_positions(port, ph) -> np.ndarray:
    g = scs.GroupSyncRead(port, ph, ADDR_PRESENT, 2)
    for i in IDS:
        g.addParam(i)
    assert group(g.txRxPacket) == scs.COMM_SUCCESS
    return np.array([scs.SCS_TOHOST(g.getData(i, ADDR_PRESENT, 2), 15) for i in IDS])


def test_ping_every_id_reads_the_model_number(ft):
    port, ph = ft
    for i in IDS:
        assert rx(ph.ping, port, i) == (777, scs.COMM_SUCCESS, 0)  # STS3215
    assert ph.ping(port, 42)[1] == scs.COMM_RX_TIMEOUT


def test_read_and_write_single_registers(ft):
    port, ph = ft
    assert ok(ph.write1ByteTxRx, port, 4, ADDR_ACC, 50) == 0
    assert rx(ph.read1ByteTxRx, port, 4, ADDR_ACC) == (50, scs.COMM_SUCCESS, 0)
    assert ok(ph.write2ByteTxRx, port, 4, ADDR_SPEED, scs.SCS_TOSCS(-300, 15)) == 0
    assert scs.SCS_TOHOST(rx(ph.read2ByteTxRx, port, 4, ADDR_SPEED)[0], 15) == -300
    assert rx(ph.read1ByteTxRx, port, 4, ADDR_ID)[0] == 4


def test_read_only_write_is_ignored_without_an_error_bit(ft):
    port, ph = ft
    # Feetech status bytes have no access-error bit: the servo answers and ignores the write
    assert ok(ph.write2ByteTxRx, port, 3, ADDR_MODEL, 1234) == 0
    assert rx(ph.read2ByteTxRx, port, 3, ADDR_MODEL)[0] == 777


def test_sync_read_reports_the_physics_through_the_nominal_calibration(so101, ft):
    port, ph = ft
    def expect(q):
        return np.array([j.zero_ticks + j.direction * qi * 4096 / (2 * math.pi) for j, qi in zip(ARM.joints, q)])

    q0 = so101.q()
    p = sync_read_positions(port, ph)
    e0, e1 = expect(q0), expect(so101.q())  # bracket the read: the limp arm may be settling
    assert np.all(p >= np.minimum(e0, e1) - 1.5) and np.all(p <= np.maximum(e0, e1) + 1.5)


def test_sync_write_goals_reach_them_at_goal_speed_and_hold_against_gravity(so101, ft):
    port, ph = ft
    start = sync_read_positions(port, ph)
    truth = so101.truth()
    dq = [math.copysign(min(0.3, abs(0.5 * (lo + hi) - q) / 2), 0.5 * (lo + hi) - q)
          for q, (lo, hi) in zip(truth["q"], truth["range"])]
    goal = start + np.round([j.direction * d * 4096 / (2 * math.pi) for j, d in zip(ARM.joints, dq)]).astype(int)
    speed = 800  # Goal Speed [step/s]
    w = scs.GroupSyncWrite(port, ph, ADDR_GOAL, 2)
    for i, p in zip(IDS, start):
        w.addParam(i, [scs.SCS_LOBYTE(int(p)), scs.SCS_HIBYTE(int(p))])
    assert w.txPacket() == scs.COMM_SUCCESS
    for i in IDS:
        ok(ph.write2ByteTxRx, port, i, ADDR_SPEED, speed)
        ok(ph.write1ByteTxRx, port, i, ADDR_TORQUE, 1)
    w.clearParam()
    for i, p in zip(IDS, goal):
        w.addParam(i, [scs.SCS_LOBYTE(int(p)), scs.SCS_HIBYTE(int(p))])
    assert w.txPacket() == scs.COMM_SUCCESS
    t_goal = so101.goals()[-1]["t"]
    budget = np.abs(goal - start).max() / speed + 0.5  # [s] the speed's own time plus settling
    while True:
        now = sync_read_positions(port, ph)
        if np.abs(now - goal).max() <= 25:
            break
        assert so101.truth()["t"] - t_goal < budget, f"not there: {now - goal}"
        time.sleep(0.01)
    time.sleep(0.5)
    assert np.abs(sync_read_positions(port, ph) - goal).max() <= 25  # P = 32 sags ~20 ticks under the forearm
    assert [g["raw"] for g in so101.goals()[-6:]] == list(goal)


def test_homing_offset_is_subtracted_and_sign_magnitude(so101, ft):
    port, ph = ft
    sid = 2
    before = present(port, ph, sid)
    ok(ph.write2ByteTxRx, port, sid, ADDR_OFFSET, scs.SCS_TOSCS(-100, 11))  # 0x0864
    assert rx(ph.read2ByteTxRx, port, sid, ADDR_OFFSET)[0] == 0x0864
    assert present(port, ph, sid) - before == pytest.approx(100, abs=2)  # present = actual - offset
    ok(ph.write1ByteTxRx, port, sid, ADDR_TORQUE, 128)  # "set the present position as the middle"
    assert present(port, ph, sid) == pytest.approx(2048, abs=2)
    ok(ph.write2ByteTxRx, port, sid, ADDR_OFFSET, 0)
    assert present(port, ph, sid) == pytest.approx(before, abs=2)


def test_lock_flag_decides_whether_an_eeprom_write_survives_a_power_cycle(so101, ft):
    port, ph = ft
    sid = 5
    assert ok(ph.write1ByteTxRx, port, sid, ADDR_LOCK, 1) == 0
    ok(ph.write2ByteTxRx, port, sid, ADDR_MAX_LIMIT, 3000)
    assert rx(ph.read2ByteTxRx, port, sid, ADDR_MAX_LIMIT)[0] == 3000  # takes effect at once...
    so101.power_cycle([sid])
    assert rx(ph.read2ByteTxRx, port, sid, ADDR_MAX_LIMIT)[0] == 4095  # ...but was not saved
    ok(ph.write1ByteTxRx, port, sid, ADDR_LOCK, 0)
    ok(ph.write2ByteTxRx, port, sid, ADDR_MAX_LIMIT, 3000)
    so101.power_cycle([sid])
    assert rx(ph.read2ByteTxRx, port, sid, ADDR_MAX_LIMIT)[0] == 3000
    ok(ph.write2ByteTxRx, port, sid, ADDR_MAX_LIMIT, 4095)


def test_goal_beyond_the_angle_limit_is_clamped_as_the_firmware_does(so101, ft):
    port, ph = ft
    sid = 5
    p = present(port, ph, sid)
    ok(ph.write2ByteTxRx, port, sid, ADDR_MAX_LIMIT, p + 50)
    ok(ph.write2ByteTxRx, port, sid, ADDR_GOAL, p + 400)
    assert rx(ph.read2ByteTxRx, port, sid, ADDR_GOAL)[0] == p + 50
    last = so101.goals()[-1]
    assert last["raw"] == p + 400 and last["q_applied"] == pytest.approx(
        last["q"] - 350 * 2 * math.pi / 4096, abs=1e-6)
    ok(ph.write2ByteTxRx, port, sid, ADDR_MAX_LIMIT, 4095)


def test_torque_off_the_arm_falls(so101, ft):
    port, ph = ft
    sid, i = 3, IDS.index(3)  # elbow: raise the forearm off its rest, then let go
    lo, hi = so101.truth()["range"][i]
    p = present(port, ph, sid)
    ok(ph.write2ByteTxRx, port, sid, ADDR_GOAL, p)
    ok(ph.write1ByteTxRx, port, sid, ADDR_TORQUE, 1)
    ok(ph.write2ByteTxRx, port, sid, ADDR_SPEED, 1500)
    toward_middle = math.copysign(0.35 * (hi - lo), 0.5 * (lo + hi) - so101.q()[i])
    lifted = p + ARM.joints[i].direction * round(toward_middle * 4096 / (2 * math.pi))
    ok(ph.write2ByteTxRx, port, sid, ADDR_GOAL, lifted)
    so101.wait_until(lambda t: not t["moving"][i] and abs(present(port, ph, sid) - lifted) < 40, timeout=5.0)
    q_held = so101.q()[i]
    ok(ph.write1ByteTxRx, port, sid, ADDR_TORQUE, 0)
    t = so101.wait_until(lambda t: abs(t["q"][i] - q_held) > 0.3, timeout=5.0)
    assert not t["torque_enabled"][i]


def test_impossible_load_trips_overload_in_the_status_byte(so101, ft):
    port, ph = ft
    sid, i = 3, IDS.index(3)
    ok(ph.write1ByteTxRx, port, sid, ADDR_PROTECTION_TIME, 20)  # overload after 0.2 s [10 ms units]
    ok(ph.write2ByteTxRx, port, sid, ADDR_GOAL, present(port, ph, sid))
    ok(ph.write1ByteTxRx, port, sid, ADDR_TORQUE, 1)
    lo, hi = so101.truth()["range"][i]
    # [N·m]; the STS3215 stalls at 2.9. Towards mid-range: a limp arm lies on its joint limits, which
    # would take a load pushing outwards instead of the servo.
    so101.set_load(sid, math.copysign(10.0, 0.5 * (lo + hi) - so101.q()[i]))
    try:
        so101.wait_until(lambda t: "overload" in t["errors"][i], timeout=5.0)
        assert rx(ph.ping, port, sid) == (777, scs.COMM_SUCCESS, scs.ERRBIT_OVERLOAD)
        assert rx(ph.read1ByteTxRx, port, sid, ADDR_STATUS) == (0x20, scs.COMM_SUCCESS, 0x20)
        assert rx(ph.read1ByteTxRx, port, sid, ADDR_TORQUE)[0] == 0  # the servo let go
    finally:
        so101.set_load(sid, 0.0)
        so101.power_cycle([sid])  # Feetech has no reboot instruction: power clears it
    assert rx(ph.ping, port, sid) == (777, scs.COMM_SUCCESS, 0)


# --------------------------------------------------------------------------- SCS (big-endian)
@pytest.fixture(scope="module")
def scs_bus():
    """Two SCS0009 on the planar2 arm's joints, in-process, at 1 Mbit/s."""
    world = World(arm_dir("planar2") / "planar2.xml", ["theta1", "theta2"], ["scs0009", "scs0009"])
    t = table("scs0009")
    servos = [VirtualServo(t, world, i, servo_id=i + 1, baud=1_000_000, factory_zero=512, mount_sign=1)
              for i in range(2)]
    bus = BusServer(world, servos, "feetech")
    path = bus.open()
    world.start()
    th = threading.Thread(target=bus.serve_forever, daemon=True)
    th.start()
    yield path, world
    bus.stop()
    th.join(2)
    world.stop()
    bus.close()


def test_scs_servo_speaks_big_endian(scs_bus):
    path, world = scs_bus
    port = scs.PortHandler(path)
    assert port.openPort() and port.setBaudRate(1_000_000)
    ph = scs.PacketHandler(1)  # SCS: big-endian
    try:
        assert rx(ph.ping, port, 1) == (1284, scs.COMM_SUCCESS, 0)  # read of 05 04 as a big-endian word
        data, result, _ = rx(ph.readTxRx, port, 2, ADDR_PRESENT, 2)
        assert result == scs.COMM_SUCCESS
        expect = 512 + world.snapshot().q[1] * (1024 * 360 / 300) / (2 * math.pi)
        assert (data[0] << 8 | data[1]) == pytest.approx(expect, abs=1.5)  # high byte first
        ok(ph.write2ByteTxRx, port, 1, ADDR_GOAL, 600)
        raw, _, _ = rx(ph.readTxRx, port, 1, ADDR_GOAL, 2)
        assert raw == [0x02, 0x58]
    finally:
        port.closePort()
        scs.PacketHandler(0)  # put the module-global byte order back for the STS tests


def test_a_slide_joint_moves_metres_per_turn_of_ticks():
    # gantry: the lift is a rack and pinion, 0.15 m of travel per servo turn
    lift = load_arm("gantry").joints[0]
    assert lift.travel_per_turn == pytest.approx(0.15)
    with start_bus("gantry") as bus:
        port = scs.PortHandler(bus.port)
        assert port.openPort() and port.setBaudRate(1_000_000)
        ph = scs.PacketHandler(0)
        q0 = bus.q()[0]
        p0 = present(port, ph, lift.id)
        assert p0 == pytest.approx(lift.zero_ticks + lift.direction * q0 / 0.15 * 4096, abs=1.5)
        ok(ph.write2ByteTxRx, port, lift.id, ADDR_GOAL, p0)
        ok(ph.write1ByteTxRx, port, lift.id, ADDR_TORQUE, 1)
        ok(ph.write2ByteTxRx, port, lift.id, ADDR_GOAL, p0 + 1000)
        expected = lift.direction * 1000 / 4096 * 0.15  # [m]
        # settled on the goal, judged from the physics (the Moving flag can drop mid-move on a loaded machine)
        t = bus.wait_until(lambda t: not t["moving"][0] and abs(t["q"][0] - q0 - expected) < 0.001, timeout=5.0)
        assert t["q"][0] - q0 == pytest.approx(expected, abs=0.001)
        port.closePort()
