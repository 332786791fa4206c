"""Fuzzing both ends of the wire with hypothesis: no crash, no hang, nothing taken from a bad frame.

- The virtual bus's instruction parsers (``sim/framing.py`` with the Dynamixel
  2.0 and Feetech framings) get random bytes mixed with real packets in
  random chunks: every packet they yield is a valid frame that was on the
  line, and a quiet line drains.
- The servo-side handlers get random instructions for real control tables:
  every reply is a valid status frame from a servo on the bus.
- The drivers' reply validation (``drivers/transactions.py`` over the official
  SDKs' framing) reads random status streams through a fake port: it
  returns exactly the replies asked for -- each one a valid frame of that id
  and length found on the line -- or raises CommError; never anything else.
Every case is timed: each must finish well within ``BOUND`` seconds.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import dynamixel_sdk as dxl_sdk
import pytest
import scservo_sdk as scs_sdk
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from armctl.drivers.base import ServoSpec
from armctl.drivers.calibration import JointCalibration
from armctl.drivers.dynamixel import DynamixelBus
from armctl.models.errors import CommError
from armctl.drivers.feetech import FeetechBus
from armctl.drivers.packets import DynamixelPackets
from armctl.sim import protocol_dxl, protocol_feetech
from armctl.sim.bus import build, load_arm
from armctl.sim.framing import Packet
from armctl.sim.world import World

BOUND = 0.25  # [s] for one fuzzed case; a real answer takes microseconds to a few milliseconds
FUZZ = settings(max_examples=150, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
PROTOCOLS = {"dynamixel": protocol_dxl, "feetech": protocol_feetech}


class FakeClock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def timed(fn: Callable[[], Any]) -> Any:
    t0 = time.perf_counter()
    out = fn()
    elapsed = time.perf_counter() - t0
    assert elapsed < BOUND, f"took {elapsed * 1000:.0f} ms"
    return out


# ------------------------------------------------------------------ strategies
def frames(proto: Any, *, status: bool) -> st.SearchStrategy[bytes]:
    """Valid packets, and the same mangled: a flipped byte, cut short, or a wild length."""
    valid = st.builds(
        lambda sid, code, params: (proto.status(sid, code, params) if status else proto.packet(sid, code, params)),
        st.integers(0, 8) | st.sampled_from([0xFD, 0xFE, 0xFF]),
        st.integers(0, 0xFF),  # instruction, or the status packet's error byte
        st.binary(max_size=24) | st.sampled_from([b"\xff\xff\xfd", b"\xff\xff\xfd\xfd", b"\xff\xff"]),
    )

    def mangle(frame: bytes, how: int, where: int, byte: int) -> bytes:
        i = where % len(frame)
        if how == 0:
            return frame
        if how == 1:
            return frame[:i] + bytes([frame[i] ^ (byte or 1)]) + frame[i + 1 :]
        if how == 2:
            return frame[:i]
        return frame[:i] + bytes([byte]) + frame[i:]  # a byte too many

    return st.builds(mangle, valid, st.integers(0, 3), st.integers(0, 1 << 16), st.integers(0, 0xFF))


def streams(proto: Any, *, status: bool) -> st.SearchStrategy[list[bytes]]:
    return st.lists(frames(proto, status=status) | st.binary(max_size=16), max_size=12)


def chunked(data: bytes, cuts: list[int]) -> list[bytes]:
    out, i = [], 0
    for c in cuts:
        if i >= len(data):
            break
        out.append(data[i : i + c])
        i += c
    if i < len(data):
        out.append(data[i:])
    return out


# ------------------------------------------------------------------ the bus's parser
@pytest.mark.parametrize("name", list(PROTOCOLS))
@FUZZ
@given(data=st.data())
def test_bus_parser_yields_only_frames_that_were_on_the_line_and_drains(name: str, data: st.DataObject) -> None:
    proto = PROTOCOLS[name]
    pieces = data.draw(streams(proto, status=False))
    line = b"".join(pieces)
    cuts = data.draw(st.lists(st.integers(1, 64), max_size=20))
    clock = FakeClock()
    parser = proto.Parser(clock=clock)
    got: list[Packet] = []
    for chunk in chunked(line, cuts):
        parser.feed(chunk)
        got += timed(lambda: list(parser.packets()))
        clock.t += 1e-4
    for _ in range(len(line) + 8):  # a quiet line: whatever is left must age out
        clock.t += 1.0
        got += timed(lambda: list(parser.packets()))
        if not parser.pending():
            break
    assert not parser.pending(), f"{len(parser.buf)} bytes never aged out"
    for p in got:
        assert proto.packet(p.servo_id, p.inst, p.params) in line, p  # a valid frame, byte for byte on the line


# ------------------------------------------------------------------ the servos' handlers
@pytest.fixture(scope="module")
def benches() -> dict[str, tuple[Any, World, Any]]:
    out = {}
    for name, arm in (("dynamixel", "koch"), ("feetech", "so101")):
        entry = load_arm(arm)
        world = World(entry.mjcf, [j.name for j in entry.joints], [j.servo for j in entry.joints], keyframe="rest")
        handler = protocol_dxl.DxlHandler() if name == "dynamixel" else protocol_feetech.FeetechHandler()
        out[name] = (entry, world, handler)
    yield out
    for _, world, _ in out.values():
        world.close()


INSTRUCTIONS = {
    "dynamixel": [i.value for i in protocol_dxl.Inst] + [0x00, 0x07, 0x7F, 0xFF],
    "feetech": [i.value for i in protocol_feetech.Inst] + [0x00, 0x06, 0x08, 0x7F, 0xFF],
}


@pytest.mark.parametrize("name", list(PROTOCOLS))
@FUZZ
@given(data=st.data())
def test_servo_handlers_answer_any_instruction_with_valid_status_frames(name: str, benches, data: st.DataObject) -> None:
    entry, world, handler = benches[name]
    servos = build(entry, world)  # fresh control tables each time: the fuzz may rewrite ids, bauds, EEPROM
    ids = {s.id for s in servos}
    for _ in range(data.draw(st.integers(1, 4))):
        sid = data.draw(st.sampled_from(sorted(ids)) | st.sampled_from([0, 7, 0xFD, 0xFE]))
        inst = data.draw(st.sampled_from(INSTRUCTIONS[name]))
        params = data.draw(st.binary(max_size=40) | st.builds(_structured, st.sampled_from(sorted(ids)),
                                                               st.integers(0, 160), st.integers(0, 12)))
        pkt = Packet(sid, inst, params, size=len(params) + 10)
        outcome = timed(lambda: handler.handle(pkt, servos, world.snapshot()))
        for reply in outcome.replies:
            assert set(reply.ids) <= ids | {s.id for s in servos}, reply
            _assert_status_frame(name, reply.data, reply.servo_id)


def _structured(sid: int, address: int, length: int) -> bytes:
    """Parameters shaped like a real read / sync read / write (address, length, ids) for one servo."""
    return bytes([address & 0xFF, address >> 8, length, 0, sid, sid + 1])


def _assert_status_frame(name: str, data: bytes, sid: int) -> None:
    if name == "dynamixel":
        assert data[:4] == protocol_dxl.HEADER and data[7] == protocol_dxl.Inst.STATUS, data.hex()
        length = data[5] | (data[6] << 8)
        assert len(data) == 7 + length
        assert protocol_dxl.crc16(data[:-2]) == data[-2] | (data[-1] << 8), data.hex()
        assert data[4] in (sid, protocol_dxl.BROADCAST_ID)
    else:
        assert data[:2] == protocol_feetech.HEADER and data[2] == sid, data.hex()
        assert len(data) == 4 + data[3]
        assert protocol_feetech.checksum(data[2:-1]) == data[-1], data.hex()


# ------------------------------------------------------------------ the drivers' reply validation
class FakePort:
    """Just enough of an SDK PortHandler: the line's bytes in given chunks; the reply timer
    runs out only once the line is quiet (a few empty reads), so nothing here waits for real."""

    def __init__(self, chunks: list[bytes]) -> None:
        self.chunks = list(chunks)
        self.is_using = False
        self.packet_start_time = 0.0
        self.packet_timeout = 34.0
        self.quiet = 0
        self.ser = self

    # serial side (the drivers' drain: pyserial's in_waiting, read and reset_input_buffer)
    @property
    def in_waiting(self) -> int:
        return self.getBytesAvailable()

    def read(self, size: int) -> bytes:
        return bytes(self.readPort(size))

    def reset_input_buffer(self) -> None:
        self.chunks.clear()

    # SDK side
    def readPort(self, length: int) -> list[int]:  # noqa: N802
        if not self.chunks or length <= 0:
            self.quiet += 1
            return []
        head = self.chunks[0]
        take, rest = head[:length], head[length:]
        if rest:
            self.chunks[0] = rest
        else:
            self.chunks.pop(0)
        return list(take)

    def getBytesAvailable(self) -> int:  # noqa: N802
        return sum(len(c) for c in self.chunks)

    def isPacketTimeout(self) -> bool:  # noqa: N802
        return not self.chunks and self.quiet >= 3

    def getCurrentTime(self) -> float:  # noqa: N802
        return time.monotonic() * 1000.0

    def setPacketTimeout(self, n: int) -> None:  # noqa: N802
        self.quiet = 0

    def setPacketTimeoutMillis(self, ms: float) -> None:  # noqa: N802
        self.quiet = 0

    def clearPort(self) -> None:  # noqa: N802
        pass

    def writePort(self, packet: list[int]) -> int:  # noqa: N802
        return len(packet)


def driver(name: str) -> Any:
    ids = [1, 2, 3]
    if name == "dynamixel":
        specs = [ServoSpec(f"j{i}", i, "xl330-m288", JointCalibration(2048, 1, -1.0, 1.0)) for i in ids]
        bus = DynamixelBus("fuzz", specs)
        bus._wire = bus.packets(None, dxl_sdk.PacketHandler(2.0))  # the port: each case's FakePort
    else:
        specs = [ServoSpec(f"j{i}", i, "sts3215", JointCalibration(2048, 1, -1.0, 1.0)) for i in ids]
        bus = FeetechBus("fuzz", specs)
        bus._wire = bus.packets(None, scs_sdk.PacketHandler(0))
    bus.settle_s = 0.0  # the drain's wait for stragglers: none come from a fake line
    return bus


@pytest.mark.parametrize("name", list(PROTOCOLS))
@FUZZ
@given(data=st.data())
def test_driver_takes_only_whole_valid_replies_of_the_right_servo_and_length(name: str, data: st.DataObject) -> None:
    proto = PROTOCOLS[name]
    bus = driver(name)
    length = data.draw(st.sampled_from([2, 4, 8]))
    expect = {i: length for i in bus.ids}
    # a line of status frames: the right ones (mostly), others from other ids or of other lengths,
    # mangled ones, junk between, in any order
    def right(sid: int) -> st.SearchStrategy[bytes]:
        return st.builds(lambda err, p: proto.status(sid, err, p), st.sampled_from([0, 0, 0, 0, 0x80, 0x01, 0x20]),
                         st.binary(min_size=length, max_size=length))

    pieces = data.draw(st.lists(frames(proto, status=True) | st.binary(max_size=12), max_size=6))
    for sid in data.draw(st.permutations(bus.ids)):
        if data.draw(st.integers(0, 5)):  # now and then a servo's reply is missing altogether
            pieces.insert(data.draw(st.integers(0, len(pieces))), data.draw(right(sid)))
    line = b"".join(pieces)
    port = FakePort(chunked(line, data.draw(st.lists(st.integers(1, 40), max_size=16))))
    bus._wire.port = port
    if data.draw(st.booleans()):
        bus._suspects = {i: time.monotonic() + 1.0 for i in bus.ids}  # after a failure: watch for late replies

    def collect() -> dict[int, Any] | CommError:
        try:
            with bus._io("fuzz"):
                return bus._collect(expect, "fuzz")
        except CommError as e:
            return e

    got = timed(collect)  # anything but CommError propagates and fails the test
    event("refused" if isinstance(got, CommError) else "taken")
    if isinstance(got, CommError):
        return
    assert sorted(got) == sorted(expect)
    for sid, reply in got.items():
        assert reply.id == sid and len(reply.params) == length
        assert proto.status(sid, reply.error, reply.params) in line, (sid, reply)  # a whole valid frame on the line


@FUZZ
@given(pieces=streams(protocol_dxl, status=True))
def test_dynamixel_broadcast_ping_scan_yields_only_whole_valid_status_frames(pieces: list[bytes]) -> None:
    line = b"".join(pieces)
    wire = DynamixelPackets(None, dxl_sdk.PacketHandler(2.0))
    found, corrupt = timed(lambda: wire.ping_frames(line))
    for sid, params in found:  # each one a whole, CRC-valid status packet on the line
        n = len(params) + 4
        head = protocol_dxl.HEADER + bytes([sid, n & 0xFF, n >> 8, protocol_dxl.Inst.STATUS])
        starts = [j for j in range(len(line)) if line.startswith(head, j)]
        assert any(
            len(f := line[j : j + 7 + n]) == 7 + n and protocol_dxl.crc16(f[:-2]) == f[-2] | (f[-1] << 8)
            and f[9:-2] == params
            for j in starts
        ), (sid, params.hex(), line.hex())


# ------------------------------------------------------------------ the virtual bus over its pty
@pytest.fixture(scope="module")
def lines() -> dict[str, tuple[Any, Any]]:
    import serial

    from armctl.sim.launch import start_bus

    with start_bus("koch") as koch, start_bus("so101") as so101:
        out = {}
        for name, handle in (("dynamixel", koch), ("feetech", so101)):
            out[name] = (handle, serial.Serial(handle.port, 1_000_000, timeout=0.05))
        yield out
        for _, port in out.values():
            port.close()


def _line_noise(name: str) -> st.SearchStrategy[list[bytes]]:
    if name == "dynamixel":  # status packets are never instructions there: any id will do
        return streams(protocol_dxl, status=True)
    # a Feetech status packet reads as an instruction to its id: only ids that are not on the bus
    other = st.builds(protocol_feetech.status, st.integers(7, 20), st.integers(0, 0xFF), st.binary(max_size=12))
    return st.lists(other | st.binary(max_size=16), max_size=12)


@pytest.mark.parametrize("name", list(PROTOCOLS))
@settings(max_examples=25, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow,
                                                                                    HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_virtual_bus_keeps_answering_whatever_is_on_the_line(name: str, lines, data: st.DataObject) -> None:
    """Regression: a status-shaped packet killed the Dynamixel bus's wire thread (it never answered again)."""
    handle, port = lines[name]
    proto = PROTOCOLS[name]
    port.write(b"".join(data.draw(_line_noise(name))))
    time.sleep(0.08)  # a partial frame is given up after its own time on the wire plus 50 ms
    port.reset_input_buffer()
    port.write(proto.packet(1, 0x01))  # ping servo 1
    reply = port.read(14 if name == "dynamixel" else 6)
    assert reply[:5] == (protocol_dxl.HEADER + b"\x01" if name == "dynamixel" else b"\xff\xff\x01\x02\x00"), (
        reply.hex(), handle.stderr[-500:])
