"""A USB-serial adapter's latency timer on the virtual bus, and armctl's warning about it; the servos'
answer times, and the bus answering a sync read before the sync write ahead of it is carried out.

``armctl sim-bus --usb-latency-ms MS`` holds the replies as an FTDI adapter
does (FTDI AN232B-04: until the latency timer runs out or a 62-byte USB packet
is full). A pseudo-terminal has no sysfs ``latency_timer``, so armctl tells
the latency from the replies at open: at the factory 16 ms it warns with the
fix, at 1 ms it says nothing, and the move completes either way (judged from
the physics).
"""

from __future__ import annotations

import random
import re
from pathlib import Path

import numpy as np
import pytest

from armctl.sim.wire import (
    ANSWER_S,
    CONTROL_BUSY_S,
    MEAN_ANSWER_S,
    USB_PACKET_DATA,
    UsbAdapter,
    answer_time,
)
from armctl.drivers.serialport import MEASURED_LATENCY_WARN_MS, latency_warning, measured_latency_ms
from benchmarks.armctl_cli import TipFK, run_armctl
from armctl.sim.launch import start_bus

TARGETS = {"so101": (0.22, 0.05, 0.12), "koch": (0.13, 0.03, 0.07)}
WARNING = re.compile(r"latency timer of (\S+) seems to be about (\d+) ms .*set it to 1 ms: echo 1 \| sudo tee \S+")


@pytest.mark.parametrize("arm", ["so101", "koch"])
def test_move_warns_about_a_16_ms_adapter_and_not_about_a_1_ms_one(arm: str, tmp_path: Path) -> None:
    """``armctl sim-bus --arm ARM --usb-latency-ms 16``, then ``armctl move X Y Z --port P --arm ARM``: one
    warning on stderr naming the latency and the fix; the arm reaches the target (physics). At
    ``--usb-latency-ms 1``: the same move, no warning."""
    fk = TipFK(arm)
    target = np.array(TARGETS[arm])
    for ms in (16, 1):
        with start_bus(arm, extra_args=["--usb-latency-ms", str(ms)]) as bus:
            r = run_armctl("move", *map(str, target), "--port", bus.port, "--arm", arm,
                           config=tmp_path / "none.toml")
            assert r.returncode == 0, r.stderr
            warnings = [ln for ln in r.stderr.splitlines() if "latency timer" in ln]
            if ms == 16:
                assert len(warnings) == 1, r.stderr
                m = WARNING.search(warnings[0])
                assert m is not None, warnings[0]
                assert m.group(1) == bus.port
                assert 12 <= int(m.group(2)) <= 20, warnings[0]  # the timer the bus was given, as replies show it
            else:
                assert warnings == [], r.stderr
            bus.wait_until(lambda t: not any(t["moving"]), timeout=5.0)
            assert np.linalg.norm(fk(bus.q()) - target) < 0.002, f"{ms} ms: the tip missed the target"


def test_the_measured_warning_names_the_latency_and_the_fix_and_sysfs_comes_first(tmp_path: Path) -> None:
    """Five back-to-back round trips of about 16 ms (one shorter: the first request met the timer mid-way)
    tell a 16 ms timer, with the same fix as the sysfs warning; 1 ms round trips tell nothing; where sysfs
    has the adapter's timer, that is what the warning says."""
    trips = [0.0043, 0.0161, 0.0159, 0.0162, 0.0160]
    ms = measured_latency_ms(trips, wire=0.0003)
    assert ms == pytest.approx(15.7)
    text = latency_warning("/dev/ttyUSB0", tmp_path, measured_ms=ms)
    assert text is not None and "about 16 ms" in text
    assert f"set it to 1 ms: echo 1 | sudo tee {tmp_path / 'ttyUSB0' / 'latency_timer'}" in text
    assert latency_warning("/dev/ttyUSB0", tmp_path, measured_ms=measured_latency_ms([0.0012] * 5, 0.0003)) is None
    assert latency_warning("/dev/ttyUSB0", tmp_path, measured_ms=MEASURED_LATENCY_WARN_MS - 0.1) is None
    (tmp_path / "ttyUSB0").mkdir()
    (tmp_path / "ttyUSB0" / "latency_timer").write_text("1\n")
    assert latency_warning("/dev/ttyUSB0", tmp_path, measured_ms=ms) is None  # sysfs says 1 ms: it is
    (tmp_path / "ttyUSB0" / "latency_timer").write_text("16\n")
    assert "is 16 ms" in (latency_warning("/dev/ttyUSB0", tmp_path, measured_ms=None) or "")


# ------------------------------------------------------------------ the adapter model (no clock: given times)
def test_a_short_reply_waits_for_the_timer_which_restarts_with_every_packet() -> None:
    """A 6-byte reply reaching the chip 3 ms after the timer restarted goes to the host when the timer
    runs out (16 ms after the restart); the next, sent back at once, waits a whole 16 ms."""
    usb = UsbAdapter(0.016, origin=0.0)
    assert usb.take(b"\xff" * 6, at=0.003) == []
    assert usb.due(0.0159) is None
    assert usb.next_time() == pytest.approx(0.016)
    assert usb.due(0.016) == b"\xff" * 6
    assert usb.next_time() is None
    assert usb.take(b"\x01" * 6, at=0.0162) == []  # the next reply, 0.2 ms after the last came
    assert usb.next_time() == pytest.approx(0.032)
    assert usb.due(0.032) == b"\x01" * 6


def test_an_idle_timer_keeps_running_so_a_reply_after_a_pause_waits_less() -> None:
    """With nothing to send, the chip still sends its status bytes every time the timer runs out (and the
    timer restarts): a reply 40.5 ms after the last packet waits for the time-out at 48 ms."""
    usb = UsbAdapter(0.016, origin=0.0)
    assert usb.take(b"\xff" * 6, at=0.0405) == []
    assert usb.next_time() == pytest.approx(0.048)


def test_a_full_usb_packet_goes_at_once_and_the_rest_waits_a_whole_timer() -> None:
    """Six 16-byte replies (96 bytes) of a sync read at 1 Mbit/s: the 62 bytes of a full USB packet go as the
    62nd arrives; the other 34 wait for the timer, restarted by that packet."""
    byte = 10e-6
    usb = UsbAdapter(0.016, origin=0.0)
    sent: list[bytes] = []
    for k in range(6):
        sent += usb.take(bytes([k]) * 16, at=0.001 + (k + 1) * 16 * byte, byte_time=byte)
    assert [len(p) for p in sent] == [USB_PACKET_DATA]
    assert sent[0] == b"".join(bytes([k]) * 16 for k in range(3)) + b"\x03" * 14
    full_at = 0.001 + USB_PACKET_DATA * byte
    assert usb.next_time() == pytest.approx(full_at + 0.016)
    assert usb.due(full_at + 0.016) == b"\x03" * 2 + b"\x04" * 16 + b"\x05" * 16


def test_servo_answer_time_ranges_over_the_control_interrupt() -> None:
    """The answer time at Return Delay Time 0: 20 us, plus up to the 130 us control interrupt when the
    instruction ends inside it (about 13 % of the time at a random phase)."""
    rng = random.Random(7)
    times = np.array([answer_time(rng) for _ in range(20000)])
    assert times.min() >= ANSWER_S and times.max() <= ANSWER_S + CONTROL_BUSY_S
    assert 0.11 < np.mean(times > ANSWER_S) < 0.15
    assert times.mean() == pytest.approx(MEAN_ANSWER_S, rel=0.05)


# ------------------------------------------------------------------ the emulator answering before it applies a write
def _sync_packets(arm: str, ids: list[int], goal: int) -> tuple[bytes, bytes, int, int]:
    """(sync write of Goal Position = ``goal`` to ``ids``, sync read of Goal Position, reply bytes, value offset)."""
    if arm == "koch":  # Protocol 2.0: Goal Position 116, 4 bytes; status 11 + 4 bytes, data from byte 9
        from armctl.sim.protocol_dxl import packet

        write = packet(0xFE, 0x83, bytes([116, 0, 4, 0]) + b"".join(bytes([i]) + goal.to_bytes(4, "little")
                                                                 for i in ids))
        return write, packet(0xFE, 0x82, bytes([116, 0, 4, 0]) + bytes(ids)), 15, 9
    from armctl.sim.protocol_feetech import packet  # STS: Goal Position 42, 2 bytes; status 6 + 2, data from byte 5

    write = packet(0xFE, 0x83, bytes([42, 2]) + b"".join(bytes([i]) + goal.to_bytes(2, "little") for i in ids))
    return write, packet(0xFE, 0x82, bytes([42, 2]) + bytes(ids)), 8, 5


@pytest.mark.parametrize("arm", ["so101", "koch"])
def test_a_sync_read_behind_a_sync_write_of_its_registers_reads_what_was_written(arm: str) -> None:
    """``armctl sim-bus --arm ARM``: a sync write of Goal Position and a sync read of Goal Position sent in one
    write reach the bus together; the read is not answered before the write is carried out (the bus answers
    a sync read first only when it reads other registers), and the goal is taken (goal log)."""
    import serial

    with start_bus(arm) as bus:
        ids = list(bus.ids)
        goal = 2100  # [ticks] near the middle of the turn: inside every joint's limits
        write, read, reply_len, at = _sync_packets(arm, ids, goal)
        with serial.Serial(bus.port, 1_000_000, timeout=1.0) as s:
            s.write(write + read)
            got = s.read(reply_len * len(ids))
        assert len(got) == reply_len * len(ids), got.hex()
        size = 4 if arm == "koch" else 2
        values = [int.from_bytes(got[k * reply_len + at: k * reply_len + at + size], "little") for k in range(len(ids))]
        assert values == [goal] * len(ids)
        logged = [g for g in bus.goals() if g["via"] == "sync_write"]
        assert sorted(g["servo_id"] for g in logged) == sorted(ids) and all(g["raw"] == goal for g in logged)
