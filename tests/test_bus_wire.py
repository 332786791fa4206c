"""The wire as a client sees it: baud rates, hand-built packets, garbage, faults, process life."""

from __future__ import annotations

import json
import math
import os
import termios
import time

import dynamixel_sdk as dxl_sdk
import pytest
import scservo_sdk as scs
import serial

from armctl.sim import protocol_dxl, protocol_feetech
from armctl.sim.launch import start_bus


@pytest.fixture(scope="module")
def so101():
    with start_bus("so101") as bus:
        yield bus


LOST = {scs.COMM_RX_TIMEOUT, scs.COMM_RX_CORRUPT, dxl_sdk.COMM_RX_TIMEOUT, dxl_sdk.COMM_RX_CORRUPT}


def rx(call, *args):
    """An SDK call whose reply is expected, tried again if a loaded machine made it late."""
    for _ in range(3):
        out = call(*args)
        if out[-2] not in LOST:
            break
    return out


def feetech(port_path: str, baud: int) -> tuple[scs.PortHandler, object]:
    port = scs.PortHandler(port_path)
    assert port.openPort() and port.setBaudRate(baud)
    return port, scs.PacketHandler(0)


def exchange(s: serial.Serial, request: bytes, n: int) -> bytes:
    """Write a request, read up to n reply bytes (0.3 s at most)."""
    s.reset_input_buffer()
    s.write(request)
    return s.read(n)


def test_wrong_baud_gets_no_answer_so_a_baud_scan_finds_the_servos(so101):
    found = {}
    for baud in (57_600, 115_200, 500_000, 1_000_000):
        port, ph = feetech(so101.port, baud)
        found[baud] = rx(ph.ping, port, 1)[1] == scs.COMM_SUCCESS
        port.closePort()
    assert found == {57_600: False, 115_200: False, 500_000: False, 1_000_000: True}
    assert so101.counters()["no_listener"] >= 3


def test_plain_pyserial_with_hand_built_packets_pings_and_moves_a_joint(so101):
    sid, i = 1, 0  # shoulder pan: no gravity on it
    with serial.Serial(so101.port, 1_000_000, timeout=0.3) as s:
        assert exchange(s, bytes.fromhex("FF FF 01 02 01 FB"), 6) == bytes.fromhex("FF FF 01 02 00 FC")
        # read Model Number (address 3, 2 bytes): 777 = 09 03
        assert exchange(s, protocol_feetech.packet(sid, 0x02, bytes([3, 2])), 8) == bytes.fromhex(
            "FF FF 01 04 00 09 03 EE")

        def present() -> int:
            r = exchange(s, protocol_feetech.packet(sid, 0x02, bytes([56, 2])), 8)
            assert r[:5] == bytes([0xFF, 0xFF, sid, 4, 0]) and protocol_feetech.checksum(r[2:-1]) == r[-1]
            return r[5] | (r[6] << 8)

        start = present()
        goal = start + 400  # +0.61 rad
        ack = protocol_feetech.packet(sid, 0x00)
        assert exchange(s, protocol_feetech.packet(sid, 0x03, bytes([42, start & 0xFF, start >> 8])), 6) == ack
        assert exchange(s, protocol_feetech.packet(sid, 0x03, bytes([40, 1])), 6) == ack  # torque on
        # Goal Position, Goal Time 0, Goal Speed 1500 step/s in one write from address 42
        body = bytes([42, goal & 0xFF, goal >> 8, 0, 0, 1500 & 0xFF, 1500 >> 8])
        assert exchange(s, protocol_feetech.packet(sid, 0x03, body), 6) == ack
        deadline = time.monotonic() + 5.0
        while abs(present() - goal) > 10:
            assert time.monotonic() < deadline
            time.sleep(0.01)
        assert so101.q()[i] == pytest.approx((goal - 2048) * 2 * math.pi / 4096, abs=0.02)  # physics moved
        exchange(s, protocol_feetech.packet(sid, 0x03, bytes([40, 0])), 6)


def test_broadcast_writes_are_done_but_never_answered(so101):
    with serial.Serial(so101.port, 1_000_000, timeout=0.1) as s:
        assert exchange(s, protocol_feetech.packet(0xFE, 0x03, bytes([41, 77])), 64) == b""
        for sid in range(1, 7):
            r = exchange(s, protocol_feetech.packet(sid, 0x02, bytes([41, 1])), 7)
            assert r[5] == 77
        exchange(s, protocol_feetech.packet(0xFE, 0x03, bytes([41, 0])), 1)


def test_broadcast_ping_every_servo_answers_in_id_order(so101):
    with serial.Serial(so101.port, 1_000_000, timeout=0.2) as s:
        r = exchange(s, protocol_feetech.packet(0xFE, 0x01), 6 * 6)
    assert r == b"".join(protocol_feetech.packet(sid, 0x00) for sid in range(1, 7))


def test_garbage_partial_packets_and_bad_checksums_are_survived(so101):
    before = so101.counters()
    with serial.Serial(so101.port, 1_000_000, timeout=0.3) as s:
        bad = bytearray(protocol_feetech.packet(2, 0x01))
        bad[-1] ^= 0xFF
        noise = bytes(range(256)) + b"\xff\xff\x01" + bytes(bad) + b"\xff\xff\x02\x09\x03\x2a"  # a torn write
        s.write(noise)
        time.sleep(0.1)  # the torn packet times out in the servo
        assert exchange(s, protocol_feetech.packet(2, 0x01), 6) == protocol_feetech.packet(2, 0x00)
    after = so101.counters()
    assert after["crc_errors"] > before["crc_errors"] and after["garbage_bytes"] > before["garbage_bytes"]
    assert so101.alive


def test_reply_faults_as_the_sdk_sees_them(so101):
    port, ph = feetech(so101.port, 1_000_000)
    try:
        so101.inject("drop:id=3:count=1")
        assert ph.ping(port, 3)[1] == scs.COMM_RX_TIMEOUT
        so101.inject("corrupt:id=3:count=1")
        assert ph.ping(port, 3)[1] == scs.COMM_RX_CORRUPT
        so101.inject("truncate:id=3:count=1")
        assert ph.ping(port, 3)[1] in (scs.COMM_RX_CORRUPT, scs.COMM_RX_TIMEOUT)
        so101.inject("stray:id=3:count=1:bytes=5")
        assert rx(ph.ping, port, 3) == (777, scs.COMM_SUCCESS, 0)  # the SDK hunts for the header
        so101.inject("lost:id=4:packet=write:count=1")
        assert ph.write1ByteTxRx(port, 4, 41, 9)[0] == scs.COMM_RX_TIMEOUT
        assert rx(ph.read1ByteTxRx, port, 4, 41)[0] == 0  # the write never arrived
        assert rx(ph.ping, port, 3) == (777, scs.COMM_SUCCESS, 0)
        applied = so101.counters()["faults_applied"]
        assert {k: applied[k] for k in ("drop", "corrupt", "truncate", "stray", "lost")} == dict.fromkeys(
            ("drop", "corrupt", "truncate", "stray", "lost"), 1)
    finally:
        so101.clear()
        port.closePort()


def test_a_late_reply_is_taken_as_the_answer_to_the_next_request(so101):
    # scservo_sdk never discards stale input (clearPort only flushes output) and checks only the id
    port, ph = feetech(so101.port, 1_000_000)
    try:
        so101.inject("late:id=4:count=1:ms=80")
        assert ph.read2ByteTxRx(port, 4, 3)[1] == scs.COMM_RX_TIMEOUT  # Model Number: too late
        time.sleep(0.15)
        value, result, _ = ph.read1ByteTxRx(port, 4, 5)  # the ID register...
        assert (value, result) == (0x09, scs.COMM_SUCCESS)  # ...reads the late model number's low byte
        assert ph.read1ByteTxRx(port, 4, 5)[0] == 4
    finally:
        so101.clear()
        port.closePort()


def test_scheduled_faults_silent_and_hardware_error():
    # servo 3 falls silent 2 s after the bus starts: well after the pings below, whose model-number read
    # scservo_sdk turns into an IndexError if the silence cuts in between (an SDK quirk, not the bus's)
    with start_bus("so101", faults=("silent:id=3:after=2.0", "hwerror:id=2:error=overheating:after=0")) as bus:
        port, ph = feetech(bus.port, 1_000_000)
        assert rx(ph.ping, port, 3) == (777, scs.COMM_SUCCESS, 0)
        bus.wait_until(lambda t: "overheating" in t["errors"][1])
        assert rx(ph.ping, port, 2) == (777, scs.COMM_SUCCESS, scs.ERRBIT_OVERHEAT)
        bus.wait_until(lambda t: t["t"] > 2.1, timeout=10.0)
        assert ph.ping(port, 3)[1] == scs.COMM_RX_TIMEOUT  # gone silent
        assert rx(ph.ping, port, 4)[1] == scs.COMM_SUCCESS
        port.closePort()


def test_vanishing_bus_raises_in_the_client():
    with start_bus("so101") as bus:
        port, ph = feetech(bus.port, 1_000_000)
        bus.inject("vanish")
        bus_gone = time.monotonic() + 5
        while not bus.counters()["vanished"]:
            assert time.monotonic() < bus_gone
            time.sleep(0.02)
        with pytest.raises((OSError, termios.error)):  # EIO, not a COMM code
            ph.ping(port, 1)
        port.ser.close()


def test_a_factory_new_servo_is_found_given_an_id_and_a_baud():
    # the Koch's gripper servo alone on the bus, as it comes out of the box: id 1 at 57600
    with start_bus("koch", servos=["gripper"], factory_new=["gripper"]) as bus:
        ph = dxl_sdk.PacketHandler(2.0)
        port = dxl_sdk.PortHandler(bus.port)
        assert port.openPort()
        found = {}
        for baud in (1_000_000, 57_600):
            port.setBaudRate(baud)
            found[baud] = rx(ph.ping, port, 1)
        assert found[1_000_000][1] == dxl_sdk.COMM_RX_TIMEOUT
        assert found[57_600] == (1200, dxl_sdk.COMM_SUCCESS, 0)
        assert rx(ph.write1ByteTxRx, port, 1, 7, 6) == (dxl_sdk.COMM_SUCCESS, 0)  # ID := 6
        assert rx(ph.write1ByteTxRx, port, 6, 8, 3) == (dxl_sdk.COMM_SUCCESS, 0)  # Baud Rate := 3 (1 Mbit/s)
        assert ph.ping(port, 6)[1] == dxl_sdk.COMM_RX_TIMEOUT  # it answered at the old rate, then switched
        port.setBaudRate(1_000_000)
        assert rx(ph.ping, port, 6) == (1200, dxl_sdk.COMM_SUCCESS, 0)
        port.closePort()


def test_random_factory_zeros_need_calibration_and_stay_inside_one_turn():
    with start_bus("koch", factory_zeros="random", seed=7) as bus:
        ph = dxl_sdk.PacketHandler(2.0)
        port = dxl_sdk.PortHandler(bus.port)
        assert port.openPort() and port.setBaudRate(1_000_000)
        nominal = []
        for k, sid in enumerate(bus.ids):
            info = bus.request("registers", id=sid)
            zero, sign = info["factory_zero"], info["mount_sign"]
            lo, hi = bus.truth()["range"][k]
            for edge in (lo, hi):
                assert 0 <= zero + sign * edge * 4096 / (2 * math.pi) <= 4095  # the range never wraps
            q0 = bus.q()[k]
            present = rx(ph.read4ByteTxRx, port, sid, 132)[0]
            q1 = bus.q()[k]  # the limp arm may still be settling: bracket the read
            ticks = sorted(zero + sign * q * 4096 / (2 * math.pi) for q in (q0, q1))
            assert ticks[0] - 1.5 <= present <= ticks[1] + 1.5
            nominal.append(abs(present - (2048 + q1 * 4096 / (2 * math.pi))) < 5)
        assert not all(nominal)  # not the nominal assembly: calibration is needed
        port.closePort()


def test_dynamixel_garbage_and_stuffed_packets_over_pyserial():
    with start_bus("koch", wire_timing=True, extra_args=("--goal-log", os.devnull)) as bus:
        with serial.Serial(bus.port, 1_000_000, timeout=0.3) as s:
            s.write(b"\xff\xff\xfd\x00\x01\xff\x03" + b"\x00" * 20)  # bogus 1 KiB length
            time.sleep(0.1)
            # Homing Offset = -131073 (0xFFFDFFFF, inside its +-1,044,479 range) contains FF FF FD: sent
            # stuffed, stored unstuffed
            pkt = protocol_dxl.packet(5, 0x03, bytes([20, 0, 0xFF, 0xFF, 0xFD, 0xFF]))
            assert b"\xff\xff\xfd\xfd" in pkt
            assert exchange(s, pkt, 11) == protocol_dxl.status(5, 0)
            r = exchange(s, protocol_dxl.packet(5, 0x02, bytes([20, 0, 4, 0])), 16)
            assert protocol_dxl.unstuff(r[7:-2]) == bytes([0x55, 0, 0xFF, 0xFF, 0xFD, 0xFF])
            assert b"\xff\xff\xfd\xfd" in r  # the reply is stuffed as well
        assert bus.counters()["stale_packets"] >= 1


def test_clean_stop_on_sigterm_and_a_stable_link(tmp_path):
    link = tmp_path / "ttyARM"
    bus = start_bus("so101", extra_args=("--link", str(link)))
    try:
        assert os.path.realpath(link) == bus.port
        port, ph = feetech(str(link), 1_000_000)
        assert rx(ph.ping, port, 6)[1] == scs.COMM_SUCCESS
        port.closePort()
    finally:
        assert bus.stop() == 0
    assert not link.exists() and not link.is_symlink()


def test_goal_log_file_and_control_channel_errors_and_stop(tmp_path):
    log = tmp_path / "goals.jsonl"
    bus = start_bus("so101", extra_args=("--goal-log", str(log)))
    try:
        port, ph = feetech(bus.port, 1_000_000)
        p = rx(ph.read2ByteTxRx, port, 1, 56)[0]
        w = scs.GroupSyncWrite(port, ph, 42, 2)
        w.addParam(1, [p & 0xFF, p >> 8])
        w.addParam(2, [0x00, 0x08])  # 2048
        assert w.txPacket() == scs.COMM_SUCCESS
        time.sleep(0.05)
        port.closePort()
        with pytest.raises(RuntimeError, match="unknown op 'nope'"):
            bus.request("nope")
        with pytest.raises(RuntimeError, match="unknown fault kind"):
            bus.inject("explode:id=1")
        assert bus.truth()["ids"] == [1, 2, 3, 4, 5, 6]  # the channel survives bad requests
        goals = bus.goals()
        assert [(g["servo_id"], g["raw"], g["via"]) for g in goals] == [(1, p, "sync_write"), (2, 2048, "sync_write")]
        assert goals[1]["q"] == pytest.approx(0.0, abs=1e-9)  # 2048 is q = 0 in the nominal assembly
        assert bus.goals(since=1) == goals[1:]
        bus.request("stop")
        assert bus.proc.wait(10) == 0
    finally:
        bus.stop()
    lines = [json.loads(x) for x in log.read_text().splitlines()]
    assert [(g["servo_id"], g["raw"]) for g in lines] == [(1, p), (2, 2048)]
