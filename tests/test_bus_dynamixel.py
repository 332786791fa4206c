"""The Koch arm's virtual bus (Dynamixel Protocol 2.0) driven by the unmodified dynamixel_sdk.

Everything goes through a real pseudo-terminal: the SDK opens the bus's
slave path exactly like /dev/ttyUSB0. The physics (MuJoCo) is behind it.
"""

from __future__ import annotations

import math
import time

import dynamixel_sdk as sdk
import numpy as np
import pytest
import serial

from armctl.sim.bus import load_arm
from motion_oracle import profile_duration
from armctl.sim.launch import start_bus

ARM = load_arm("koch")
IDS = [j.id for j in ARM.joints]
MODEL_NUMBERS = {"xl430-w250": 1060, "xl330-m288": 1200, "xm430-w350": 1020}

ADDR_TORQUE, ADDR_LED, ADDR_RETURN_LEVEL, ADDR_HW_ERROR = 64, 65, 68, 70
ADDR_OPERATING_MODE, ADDR_MAX_LIMIT, ADDR_MIN_LIMIT = 11, 48, 52
ADDR_PROFILE_VELOCITY, ADDR_GOAL, ADDR_MOVING, ADDR_PRESENT = 112, 116, 122, 132
ADDR_POSITION_D, ADDR_POSITION_P = 80, 84


@pytest.fixture(scope="module")
def koch():
    with start_bus("koch") as bus:
        yield bus


@pytest.fixture
def dxl(koch):
    port = sdk.PortHandler(koch.port)
    assert port.openPort() and port.setBaudRate(ARM.baud)
    ph = sdk.PacketHandler(2.0)
    yield port, ph
    for i in IDS:  # leave the arm limp and at defaults for the next test
        rx(ph.write1ByteTxRx, port, i, ADDR_TORQUE, 0)
    koch.clear()
    port.closePort()


def rx(call, *args):
    """An SDK call that expects a reply, tried again if the reply was lost.

    A loaded machine can deschedule the bus process past the SDK's ~34 ms
    reply timeout; these tests are about what the replies say, not about
    latency, so a lost reply is retried (every call used is idempotent).
    """
    for _ in range(3):
        out = call(*args)
        if out[-2] not in (sdk.COMM_RX_TIMEOUT, sdk.COMM_RX_CORRUPT):
            break
    return out


def group(call):
    """A group read (sync/bulk) tried again if a reply was lost; returns the COMM result."""
    for _ in range(3):
        result = call()
        if result not in (sdk.COMM_RX_TIMEOUT, sdk.COMM_RX_CORRUPT):
            break
    return result


def ok(call, *args):
    """``rx`` that must succeed; returns the status packet's error byte."""
    result, error = rx(call, *args)[-2:]
    assert result == sdk.COMM_SUCCESS, sdk.PacketHandler(2.0).getTxRxResult(result)
    return error


def expected_ticks(q: np.ndarray) -> np.ndarray:
    """Present Position of each servo at physics angles q with the nominal assembly of arm.toml."""
    return np.array([j.zero_ticks + j.direction * qi * 4096 / (2 * math.pi) for j, qi in zip(ARM.joints, q)])


def sync_read_positions(port, ph, ids=IDS) -> np.ndarray:
    g = sdk.GroupSyncRead(port, ph, ADDR_PRESENT, 4)
    for i in ids:
        g.addParam(i)
    assert group(g.txRxPacket) == sdk.COMM_SUCCESS
    raw = [g.getData(i, ADDR_PRESENT, 4) for i in ids]
    return np.array([r - (1 << 32) if r & (1 << 31) else r for r in raw])


def test_ping_every_id_reads_the_model_numbers(dxl):
    port, ph = dxl
    for j in ARM.joints:
        model, result, error = rx(ph.ping, port, j.id)
        assert (model, result, error) == (MODEL_NUMBERS[j.servo], sdk.COMM_SUCCESS, 0)
    _, result, _ = rx(ph.ping, port, 99)
    assert result == sdk.COMM_RX_TIMEOUT


def test_broadcast_ping_every_servo_answers_in_id_order(dxl):
    port, ph = dxl
    found, result = ph.broadcastPing(port)
    assert result == sdk.COMM_SUCCESS
    assert list(found) == sorted(IDS)
    assert [found[j.id][0] for j in ARM.joints] == [MODEL_NUMBERS[j.servo] for j in ARM.joints]


def test_ping_reply_byte_for_byte_over_plain_pyserial(koch):
    with serial.Serial(koch.port, ARM.baud, timeout=0.5) as s:
        s.reset_input_buffer()
        s.write(bytes.fromhex("FF FF FD 00 01 03 00 01 19 4E"))  # the e-Manual's ping of id 1
        reply = s.read(14)
    # XL430-W250: model 1060 (24 04), firmware 46 (2E), CRC 0xDFFE
    assert reply == bytes.fromhex("FF FF FD 00 01 07 00 55 00 24 04 2E FE DF")


def test_read_and_write_single_registers(dxl):
    port, ph = dxl
    assert rx(ph.read2ByteTxRx, port, 3, 0) == (1200, sdk.COMM_SUCCESS, 0)
    assert ok(ph.write1ByteTxRx, port, 3, ADDR_LED, 1) == 0
    assert rx(ph.read1ByteTxRx, port, 3, ADDR_LED) == (1, sdk.COMM_SUCCESS, 0)
    assert ok(ph.write4ByteTxRx, port, 3, ADDR_PROFILE_VELOCITY, 77) == 0
    assert rx(ph.read4ByteTxRx, port, 3, ADDR_PROFILE_VELOCITY) == (77, sdk.COMM_SUCCESS, 0)
    assert ok(ph.write1ByteTxRx, port, 3, ADDR_LED, 0) == 0


def test_read_only_and_torque_on_eeprom_writes_answer_access_error(dxl):
    port, ph = dxl
    assert ok(ph.write2ByteTxRx, port, 2, 0, 1234) == 0x07  # Model Number is read-only
    assert rx(ph.read2ByteTxRx, port, 2, 0)[0] == 1060
    assert ok(ph.write4ByteTxRx, port, 2, ADDR_PRESENT, 0) == 0x07
    ok(ph.write1ByteTxRx, port, 2, ADDR_TORQUE, 1)
    assert ok(ph.write1ByteTxRx, port, 2, ADDR_OPERATING_MODE, 4) == 0x07  # EEPROM while torque is on
    assert rx(ph.read1ByteTxRx, port, 2, ADDR_OPERATING_MODE)[0] == 3
    ok(ph.write1ByteTxRx, port, 2, ADDR_TORQUE, 0)
    assert ok(ph.write1ByteTxRx, port, 2, ADDR_OPERATING_MODE, 3) == 0  # torque off: accepted
    assert ok(ph.write1ByteTxRx, port, 2, ADDR_OPERATING_MODE, 2) == 0x04  # no mode 2: data range


def test_an_eeprom_write_survives_a_power_cycle_and_ram_comes_back_at_its_defaults(koch, dxl):
    """ROBOTIS e-Manual (X-series Control Table): the EEPROM area keeps what was written through a power
    cycle, the RAM area starts at its initial values."""
    port, ph = dxl
    sid = 4
    ok(ph.write4ByteTxRx, port, sid, ADDR_MAX_LIMIT, 3000)  # EEPROM (torque is off)
    ok(ph.write1ByteTxRx, port, sid, ADDR_LED, 1)  # RAM
    assert rx(ph.read4ByteTxRx, port, sid, ADDR_MAX_LIMIT)[0] == 3000
    koch.power_cycle([sid])
    try:
        assert rx(ph.read4ByteTxRx, port, sid, ADDR_MAX_LIMIT)[0] == 3000
        assert rx(ph.read1ByteTxRx, port, sid, ADDR_LED)[0] == 0
    finally:
        ok(ph.write4ByteTxRx, port, sid, ADDR_MAX_LIMIT, 4095)


def test_goal_outside_the_position_limits_is_refused_and_logged(koch, dxl):
    port, ph = dxl
    sid = 4
    present = rx(ph.read4ByteTxRx, port, sid, ADDR_PRESENT)[0]
    ok(ph.write4ByteTxRx, port, sid, ADDR_MAX_LIMIT, present + 100)
    ok(ph.write4ByteTxRx, port, sid, ADDR_GOAL, present)
    ok(ph.write1ByteTxRx, port, sid, ADDR_TORQUE, 1)
    q_before = koch.q()[IDS.index(sid)]
    assert ok(ph.write4ByteTxRx, port, sid, ADDR_GOAL, present + 500) == 0x06  # data limit error
    time.sleep(0.2)
    assert koch.q()[IDS.index(sid)] == pytest.approx(q_before, abs=0.01)
    last = koch.goals()[-1]
    assert (last["servo_id"], last["raw"], last["q_applied"]) == (sid, present + 500, None)
    assert last["q"] == pytest.approx(q_before + 500 * 2 * math.pi / 4096 * ARM.joints[IDS.index(sid)].direction,
                                      abs=0.01)
    ok(ph.write1ByteTxRx, port, sid, ADDR_TORQUE, 0)
    ok(ph.write4ByteTxRx, port, sid, ADDR_MAX_LIMIT, 4095)


def test_sync_read_reports_the_physics_through_the_nominal_calibration(koch, dxl):
    port, ph = dxl
    q0 = koch.q()
    present = sync_read_positions(port, ph)
    q1 = koch.q()  # the limp arm may be settling: the reading lies between the two truths
    lo, hi = np.minimum(expected_ticks(q0), expected_ticks(q1)), np.maximum(expected_ticks(q0), expected_ticks(q1))
    assert np.all(present >= lo - 1.5) and np.all(present <= hi + 1.5)


def test_sync_write_goals_reach_them_in_the_time_the_servo_speed_implies_and_hold(koch, dxl):
    port, ph = dxl
    start = sync_read_positions(port, ph)
    truth = koch.truth()
    # towards the middle of each joint's range, up to 0.3 rad: every goal well inside the limits
    dq = [math.copysign(min(0.3, abs(0.5 * (lo + hi) - q) / 2), 0.5 * (lo + hi) - q)
          for q, (lo, hi) in zip(truth["q"], truth["range"])]
    delta = np.round([j.direction * d * 4096 / (2 * math.pi) for j, d in zip(ARM.joints, dq)]).astype(int)
    goal = start + delta
    v_raw = 60  # Profile Velocity [0.229 rpm] = 1.44 rad/s
    for i in IDS:
        ok(ph.write4ByteTxRx, port, i, ADDR_PROFILE_VELOCITY, v_raw)
    for j in ARM.joints:
        if j.servo == "xl330-m288":  # the small servos' factory P gain sags under the arm: stiffen them
            ok(ph.write2ByteTxRx, port, j.id, ADDR_POSITION_P, 1500)
            ok(ph.write2ByteTxRx, port, j.id, ADDR_POSITION_D, 600)
    w = sdk.GroupSyncWrite(port, ph, ADDR_GOAL, 4)
    for i, p in zip(IDS, start):
        w.addParam(i, list(int(p).to_bytes(4, "little", signed=True)))
    assert w.txPacket() == sdk.COMM_SUCCESS  # goal = present before torque on: no jump
    for i in IDS:
        ok(ph.write1ByteTxRx, port, i, ADDR_TORQUE, 1)
    w.clearParam()
    for i, p in zip(IDS, goal):
        w.addParam(i, list(int(p).to_bytes(4, "little", signed=True)))
    assert w.txPacket() == sdk.COMM_SUCCESS
    t_goal = koch.goals()[-1]["t"]  # sim time the last goal hit the servo [s]
    # the profile's own duration at 1.44 rad/s, and a generous allowance for settling against gravity
    v = v_raw * 0.229 * 2 * math.pi / 60
    budget = profile_duration(np.abs(delta).max() * 2 * math.pi / 4096, v, math.inf) + 0.5
    while True:
        now = sync_read_positions(port, ph)
        t = koch.truth()["t"]
        if np.abs(now - goal).max() <= 20:
            break
        assert t - t_goal < budget, f"not there after {t - t_goal:.2f} s sim time: {now - goal}"
        time.sleep(0.01)
    time.sleep(0.5)  # holding against gravity
    assert np.abs(sync_read_positions(port, ph) - goal).max() <= 20
    logged = {g["servo_id"]: g for g in koch.goals()[-6:]}
    for i, p in zip(IDS, goal):
        assert logged[i]["raw"] == p and logged[i]["via"] == "sync_write"


def test_fast_sync_read_and_bulk_read_agree_with_sync_read(koch, dxl):
    port, ph = dxl
    g = sdk.GroupSyncRead(port, ph, ADDR_PRESENT, 4)
    for i in IDS:
        g.addParam(i)
    assert group(g.fastSyncRead) == sdk.COMM_SUCCESS
    fast = np.array([g.getData(i, ADDR_PRESENT, 4) for i in IDS])
    assert np.abs(fast - sync_read_positions(port, ph)).max() <= 3
    b = sdk.GroupBulkRead(port, ph)
    b.addParam(1, ADDR_PRESENT, 4)
    b.addParam(3, 0, 2)
    b.addParam(5, ADDR_MOVING, 1)
    assert group(b.txRxPacket) == sdk.COMM_SUCCESS
    assert abs(b.getData(1, ADDR_PRESENT, 4) - fast[0]) <= 3
    assert b.getData(3, 0, 2) == 1200 and b.getData(5, ADDR_MOVING, 1) in (0, 1)
    assert group(b.fastBulkRead) == sdk.COMM_SUCCESS and b.getData(3, 0, 2) == 1200


def test_bulk_write_and_reg_write_action(koch, dxl):
    port, ph = dxl
    bw = sdk.GroupBulkWrite(port, ph)
    bw.addParam(5, ADDR_LED, 1, [1])
    bw.addParam(6, ADDR_PROFILE_VELOCITY, 4, list((33).to_bytes(4, "little")))
    assert bw.txPacket() == sdk.COMM_SUCCESS
    assert rx(ph.read1ByteTxRx, port, 5, ADDR_LED)[0] == 1
    assert rx(ph.read4ByteTxRx, port, 6, ADDR_PROFILE_VELOCITY)[0] == 33
    assert ok(ph.regWriteTxRx, port, 5, ADDR_LED, 1, [0]) == 0
    assert rx(ph.read1ByteTxRx, port, 5, ADDR_LED)[0] == 1  # registered, not yet done
    assert rx(ph.read1ByteTxRx, port, 5, 69)[0] == 1  # Registered Instruction flag
    ph.action(port, sdk.BROADCAST_ID)  # broadcast: no status comes back
    assert rx(ph.read1ByteTxRx, port, 5, ADDR_LED)[0] == 0


def test_status_return_level_one_answers_reads_only(dxl):
    port, ph = dxl
    ok(ph.write1ByteTxRx, port, 6, ADDR_RETURN_LEVEL, 1)
    result, _ = ph.write1ByteTxRx(port, 6, ADDR_LED, 1)
    assert result == sdk.COMM_RX_TIMEOUT  # the write was done but not answered
    assert rx(ph.read1ByteTxRx, port, 6, ADDR_LED) == (1, sdk.COMM_SUCCESS, 0)
    assert rx(ph.ping, port, 6)[1] == sdk.COMM_SUCCESS
    ph.write1ByteTxOnly(port, 6, ADDR_RETURN_LEVEL, 2)
    time.sleep(0.01)
    assert ok(ph.write1ByteTxRx, port, 6, ADDR_LED, 0) == 0


def test_impossible_load_trips_overload_and_reboot_clears_it(koch, dxl):
    port, ph = dxl
    sid, i = 2, IDS.index(2)  # shoulder lift: XL430-W250, 1.4 N·m stall
    ok(ph.write4ByteTxRx, port, sid, ADDR_GOAL, ph.read4ByteTxRx(port, sid, ADDR_PRESENT)[0])
    ok(ph.write1ByteTxRx, port, sid, ADDR_TORQUE, 1)
    koch.set_load(sid, 5.0)  # [N·m], far beyond what the motor can give
    try:
        t = koch.wait_until(lambda t: "overload" in t["errors"][i], timeout=10.0)
        assert not t["torque_enabled"][i]
        _, result, error = rx(ph.ping, port, sid)
        assert result == sdk.COMM_SUCCESS and error & 0x80  # hardware alert bit in every status
        assert rx(ph.read1ByteTxRx, port, sid, ADDR_HW_ERROR)[0] == 0x20  # bit 5: overload
        assert rx(ph.read1ByteTxRx, port, sid, ADDR_TORQUE)[0] == 0
    finally:
        koch.set_load(sid, 0.0)
    ok(ph.write1ByteTxRx, port, sid, ADDR_TORQUE, 1)
    assert rx(ph.read1ByteTxRx, port, sid, ADDR_TORQUE)[0] == 0  # refused until a reboot
    assert rx(ph.reboot, port, sid)[0] == sdk.COMM_SUCCESS
    # a real Dynamixel answers nothing for about 0.4 s while it restarts (ROBOTIS-GIT/emanual issue 1698)
    assert rx(ph.ping, port, sid)[1] == sdk.COMM_RX_TIMEOUT
    end = time.monotonic() + 3.0
    while (answer := rx(ph.ping, port, sid))[1] != sdk.COMM_SUCCESS and time.monotonic() < end:
        time.sleep(0.02)
    assert answer == (1060, sdk.COMM_SUCCESS, 0)
    assert rx(ph.read1ByteTxRx, port, sid, ADDR_HW_ERROR)[0] == 0
    assert koch.truth()["errors"][i] == []


# ------------------------------------------------------------------ issue 12: values, limits and errors
ADDR_RETURN_DELAY, ADDR_HOMING, ADDR_MIN_VOLTAGE, ADDR_MAX_VOLTAGE, ADDR_TEMP_LIMIT = 9, 20, 34, 32, 31
ADDR_PWM_LIMIT, ADDR_GOAL_PWM, ADDR_GOAL_CURRENT, ADDR_GOAL_VELOCITY, ADDR_WATCHDOG = 36, 100, 102, 104, 98
ADDR_VELOCITY_LIMIT, ADDR_SHUTDOWN, ADDR_PWM_SLOPE = 44, 63, 62
DATA_RANGE, DATA_LIMIT, ALERT = 0x04, 0x06, 0x80


def dxl_status(sid: int, error: int, params: bytes = b"") -> bytes:
    """A status packet as the e-Manual's Protocol 2.0 page lays it out, CRC from dynamixel_sdk's own table."""
    body = [0xFF, 0xFF, 0xFD, 0x00, sid, (len(params) + 4) & 0xFF, (len(params) + 4) >> 8, 0x55, error, *params]
    crc = sdk.PacketHandler(2.0).updateCRC(0, body, len(body))
    return bytes(body + [crc & 0xFF, crc >> 8])


def dxl_instruction(sid: int, inst: int, params: bytes = b"") -> bytes:
    body = [0xFF, 0xFF, 0xFD, 0x00, sid, (len(params) + 3) & 0xFF, (len(params) + 3) >> 8, inst, *params]
    crc = sdk.PacketHandler(2.0).updateCRC(0, body, len(body))
    return bytes(body + [crc & 0xFF, crc >> 8])


@pytest.mark.parametrize("sid,addr,size,bad", [
    (3, ADDR_RETURN_DELAY, 1, 255),        # Return Delay Time 0..254
    (1, ADDR_HOMING, 4, 2_000_000),        # Homing Offset ±1,044,479
    (2, ADDR_MAX_LIMIT, 4, 5000),          # Max Position Limit 0..4095
    (4, ADDR_LED, 1, 2),                   # LED 0..1
    (1, ADDR_MAX_VOLTAGE, 2, 150),         # XL430-W250 Max Voltage Limit 60..140 [0.1 V]
    (5, ADDR_PWM_SLOPE, 1, 0),             # XL330-M288 PWM Slope 1..255
    (6, ADDR_WATCHDOG, 1, 200),            # Bus Watchdog 0..127 (its -1 is the servo's to set)
])
def test_a_write_outside_the_registers_range_answers_data_range_and_changes_nothing(dxl, sid, addr, size, bad):
    """e-Manual control tables (XL330-M288, XL430-W250): "Range" column; Protocol 2.0 status error 0x04."""
    port, ph = dxl
    read = {1: ph.read1ByteTxRx, 2: ph.read2ByteTxRx, 4: ph.read4ByteTxRx}[size]
    write = {1: ph.write1ByteTxRx, 2: ph.write2ByteTxRx, 4: ph.write4ByteTxRx}[size]
    before = rx(read, port, sid, addr)[0]
    assert ok(write, port, sid, addr, bad & ((1 << (8 * size)) - 1)) == DATA_RANGE
    assert rx(read, port, sid, addr)[0] == before


def test_data_range_answer_byte_for_byte_over_plain_pyserial(koch):
    """``LED = 2`` to id 1: the status packet carries error 0x04 (Protocol 2.0, "Status Packet")."""
    with serial.Serial(koch.port, ARM.baud, timeout=0.5) as s:
        s.reset_input_buffer()
        s.write(dxl_instruction(1, 0x03, bytes([ADDR_LED, 0, 2])))
        reply = s.read(11)
    assert reply == dxl_status(1, DATA_RANGE)


def test_goal_pwm_current_velocity_beyond_their_limit_are_refused(dxl):
    """|Goal PWM| > PWM Limit, |Goal Current| > Current Limit, |Goal Velocity| > Velocity Limit: Data Limit
    Error, as Goal Position outside the position limits (the value is not taken)."""
    port, ph = dxl
    ok(ph.write2ByteTxRx, port, 3, ADDR_PWM_LIMIT, 500)
    try:
        pwm = rx(ph.read2ByteTxRx, port, 3, ADDR_GOAL_PWM)[0]
        assert ok(ph.write2ByteTxRx, port, 3, ADDR_GOAL_PWM, 600) == DATA_LIMIT
        assert ok(ph.write2ByteTxRx, port, 3, ADDR_GOAL_PWM, (-600) & 0xFFFF) == DATA_LIMIT
        assert rx(ph.read2ByteTxRx, port, 3, ADDR_GOAL_PWM)[0] == pwm
        assert ok(ph.write2ByteTxRx, port, 3, ADDR_GOAL_PWM, 400) == 0
    finally:
        ok(ph.write2ByteTxRx, port, 3, ADDR_PWM_LIMIT, 885)
        ok(ph.write2ByteTxRx, port, 3, ADDR_GOAL_PWM, 885)
    assert ok(ph.write2ByteTxRx, port, 4, ADDR_GOAL_CURRENT, 1751) == DATA_LIMIT  # XL330 Current Limit 1750
    limit = rx(ph.read4ByteTxRx, port, 1, ADDR_VELOCITY_LIMIT)[0]
    assert ok(ph.write4ByteTxRx, port, 1, ADDR_GOAL_VELOCITY, limit + 1) == DATA_LIMIT
    assert rx(ph.read4ByteTxRx, port, 1, ADDR_GOAL_VELOCITY)[0] == 0


def test_a_packet_with_a_bad_crc_is_not_answered_and_changes_nothing(koch):
    """A corrupt packet cannot be trusted for its id: no status packet at all (see sim/protocol_dxl.py for how
    sure that is), and the write is not done."""
    packet = bytearray(dxl_instruction(4, 0x03, bytes([ADDR_LED, 0, 1])))
    packet[-1] ^= 0x5A
    with serial.Serial(koch.port, ARM.baud, timeout=0.2) as s:
        s.reset_input_buffer()
        s.write(bytes(packet))
        assert s.read(11) == b""
        s.write(dxl_instruction(4, 0x02, bytes([ADDR_LED, 0, 1, 0])))
        assert s.read(12) == dxl_status(4, 0, b"\x00")


def test_indirect_data_reaches_the_register_its_indirect_address_names(koch, dxl):
    """e-Manual "Indirect Address/Data": Indirect Address n defaults to the address of Indirect Data n;
    pointing it at LED (65) makes Indirect Data n act as LED; four of them read Present Position."""
    port, ph = dxl
    assert rx(ph.read2ByteTxRx, port, 1, 168)[0] == 224  # XL430-W250 Indirect Address 1 -> Indirect Data 1
    assert rx(ph.read2ByteTxRx, port, 3, 168)[0] == 208  # XL330-M288: 20 pairs, data from 208
    assert rx(ph.read2ByteTxRx, port, 1, 632)[0] == 661  # Indirect Address 56: the XL430 table ends at 661
    assert rx(ph.read1ByteTxRx, port, 1, 661) == (0, sdk.COMM_SUCCESS, 0)
    try:
        ok(ph.write2ByteTxRx, port, 3, 168, ADDR_LED)
        assert ok(ph.write1ByteTxRx, port, 3, 208, 1) == 0
        assert rx(ph.read1ByteTxRx, port, 3, ADDR_LED)[0] == 1
        assert ok(ph.write1ByteTxRx, port, 3, 208, 2) == DATA_RANGE  # LED's range, inherited
        for k in range(4):
            ok(ph.write2ByteTxRx, port, 1, 170 + 2 * k, ADDR_PRESENT + k)
        via_indirect = rx(ph.read4ByteTxRx, port, 1, 225)[0]
        direct = rx(ph.read4ByteTxRx, port, 1, ADDR_PRESENT)[0]
        assert abs(via_indirect - direct) <= 2
        assert direct == pytest.approx(expected_ticks(koch.q())[0], abs=2)
    finally:
        ok(ph.write1ByteTxRx, port, 3, ADDR_LED, 0)
        ok(ph.write2ByteTxRx, port, 3, 168, 208)
        for k in range(4):
            ok(ph.write2ByteTxRx, port, 1, 170 + 2 * k, 225 + k)


def test_bus_watchdog_stops_a_servo_whose_host_goes_quiet_and_refuses_goals_until_cleared(koch, dxl):
    """e-Manual "Bus Watchdog(98)": with torque on and no instruction packet for the set time (x 20 ms) the
    servo stops, the register reads -1 and goal writes answer Data Range Error until 0 is written."""
    port, ph = dxl
    sid, i = 1, IDS.index(1)
    present = rx(ph.read4ByteTxRx, port, sid, ADDR_PRESENT)[0]
    ok(ph.write4ByteTxRx, port, sid, ADDR_GOAL, present)
    ok(ph.write4ByteTxRx, port, sid, ADDR_PROFILE_VELOCITY, 20)  # 4.6 rpm: 0.48 rad/s, a slow move
    ok(ph.write1ByteTxRx, port, sid, ADDR_TORQUE, 1)
    ok(ph.write1ByteTxRx, port, sid, ADDR_WATCHDOG, 5)  # 100 ms
    q0 = koch.q()[i]
    ok(ph.write4ByteTxRx, port, sid, ADDR_GOAL, present + 1000)  # 1.5 rad away: 3 s at that speed
    time.sleep(1.0)  # nothing on the bus
    q1 = koch.q()[i]
    assert abs(q1 - q0) < 0.48 * 0.35  # stopped within ~0.1 s (+ the acceleration and a loaded host)
    time.sleep(0.5)
    assert koch.q()[i] == pytest.approx(q1, abs=0.01)  # and it stays stopped
    assert rx(ph.read1ByteTxRx, port, sid, ADDR_WATCHDOG)[0] == 0xFF  # -1
    assert ok(ph.write4ByteTxRx, port, sid, ADDR_GOAL, present + 10) == DATA_RANGE
    assert ok(ph.write1ByteTxRx, port, sid, ADDR_WATCHDOG, 0) == 0
    assert ok(ph.write4ByteTxRx, port, sid, ADDR_GOAL, present) == 0
    koch.wait_until(lambda t: abs(t["q"][i] - q0) < 0.01, timeout=5.0)
    ok(ph.write4ByteTxRx, port, sid, ADDR_PROFILE_VELOCITY, 0)


def test_broadcast_factory_reset_is_refused_only_for_option_ff():
    """e-Manual Protocol 2.0 "Factory Reset": broadcast ID with option 0xFF (reset all) is not processed;
    0x02 (keep ID and baud) broadcast is, without a status packet."""
    with start_bus("koch") as bus:
        port = sdk.PortHandler(bus.port)
        assert port.openPort() and port.setBaudRate(ARM.baud)
        ph = sdk.PacketHandler(2.0)
        try:
            for sid in IDS:
                ok(ph.write1ByteTxRx, port, sid, ADDR_RETURN_DELAY, 7)
            port.writePort(list(dxl_instruction(0xFE, 0x06, b"\xff")))
            time.sleep(0.1)
            assert [rx(ph.read1ByteTxRx, port, sid, ADDR_RETURN_DELAY)[0] for sid in IDS] == [7] * len(IDS)
            port.writePort(list(dxl_instruction(0xFE, 0x06, b"\x02")))
            time.sleep(0.3)
            assert [rx(ph.read1ByteTxRx, port, sid, ADDR_RETURN_DELAY)[0] for sid in IDS] == [250] * len(IDS)
        finally:
            port.closePort()


def test_voltage_and_temperature_limits_raise_their_errors_and_shutdown_decides_torque():
    """e-Manual "Min/Max Voltage Limit", "Temperature Limit", "Shutdown": outside the limits the Input Voltage
    (bit 0) / Overheating (bit 2) bit is set and every status packet carries the alert bit; torque goes off
    where Shutdown names the error (XL330-M288 default 53 has bit 0, XL430-W250 default 52 has not)."""
    with start_bus("koch") as bus:
        port = sdk.PortHandler(bus.port)
        assert port.openPort() and port.setBaudRate(ARM.baud)
        ph = sdk.PacketHandler(2.0)
        try:
            assert rx(ph.read1ByteTxRx, port, 3, ADDR_SHUTDOWN)[0] == 53
            assert rx(ph.read1ByteTxRx, port, 1, ADDR_SHUTDOWN)[0] == 52
            ok(ph.write2ByteTxRx, port, 1, ADDR_MIN_VOLTAGE, 120)  # 12.0 V: above the XL430's 11.1 V supply
            ok(ph.write2ByteTxRx, port, 3, ADDR_MAX_VOLTAGE, 40)  # 4.0 V: below the XL330's 5 V supply
            ok(ph.write1ByteTxRx, port, 5, ADDR_TEMP_LIMIT, 20)  # below the 25 °C the servo is at
            for sid in (1, 3, 5):
                ok(ph.write4ByteTxRx, port, sid, ADDR_GOAL, rx(ph.read4ByteTxRx, port, sid, ADDR_PRESENT)[0])
                ok(ph.write1ByteTxRx, port, sid, ADDR_TORQUE, 1)
            bus.wait_until(lambda t: all(t["errors"][IDS.index(s)] for s in (1, 3, 5)), timeout=5.0)
            time.sleep(0.05)
            assert rx(ph.read1ByteTxRx, port, 1, ADDR_HW_ERROR)[:2] == (0x01, sdk.COMM_SUCCESS)
            assert rx(ph.read1ByteTxRx, port, 3, ADDR_HW_ERROR)[:2] == (0x01, sdk.COMM_SUCCESS)
            assert rx(ph.read1ByteTxRx, port, 5, ADDR_HW_ERROR)[:2] == (0x04, sdk.COMM_SUCCESS)
            assert rx(ph.ping, port, 1)[2] & ALERT
            torque = {sid: rx(ph.read1ByteTxRx, port, sid, ADDR_TORQUE)[0] for sid in (1, 3, 5)}
            assert torque == {1: 1, 3: 0, 5: 0}  # overheating is in both defaults; input voltage only in 53
            assert bus.truth()["torque_enabled"][IDS.index(1)] and not bus.truth()["torque_enabled"][IDS.index(3)]
        finally:
            port.closePort()
