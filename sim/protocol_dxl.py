"""Dynamixel Protocol 2.0 on the servo side: framing, CRC, stuffing, instructions.

Packet: ``FF FF FD 00 | ID | LEN_L LEN_H | INST | PARAMS | CRC_L CRC_H``.
LEN counts INST + (stuffed) PARAMS + CRC. The CRC is CRC-16 with polynomial
0x8005 (no reflection, initial value 0) over every byte before it, header
included, computed on the stuffed bytes. Stuffing: after any ``FF FF FD``
inside INST..PARAMS an extra ``FD`` is inserted, so a header never appears
inside a packet.

The parser resynchronises on the next header after garbage, a bad CRC or a
length that cannot be right, and gives up a packet that does not complete in
time (a servo's packet timeout), so it never hangs on a truncated request.

A packet whose CRC is wrong is not answered, although the Protocol 2.0
status packet lists "CRC Error 0x03": a servo cannot trust the ID of such a
packet, so answering it could put two servos on the line at once. The
source is indirect and only moderately sure: the X-series firmware is closed;
ROBOTIS's own servo-side implementation of Protocol 2.0 (Dynamixel2Arduino,
``src/utility/slave.cpp``: ``rxInstPacket`` hands on a packet only when the
parser returns ``DXL_LIB_OK``, a ``DXL_LIB_ERROR_CRC`` frame is dropped without
a status packet) and the SDKs, which treat a bad frame as no reply (retry on
timeout), agree with it; no ROBOTIS text says an X servo answers 0x03.
"""

from __future__ import annotations

import enum
from collections.abc import Sequence
from typing import Any

from armctl.sim.framing import FrameParser, Outcome, Packet, Reply, sync_write
from armctl.sim.servo_vendor import WriteResult
from armctl.sim.servos import VirtualServo
from armctl.sim.tables import Reg

HEADER = b"\xff\xff\xfd\x00"
BROADCAST_ID = 0xFE
MAX_LENGTH = 1024  # largest LEN field taken [bytes]; the SDK's packet buffers are 1 KiB


class Inst(enum.IntEnum):
    PING = 0x01
    READ = 0x02
    WRITE = 0x03
    REG_WRITE = 0x04
    ACTION = 0x05
    FACTORY_RESET = 0x06
    REBOOT = 0x08
    CLEAR = 0x10
    STATUS = 0x55
    SYNC_READ = 0x82
    SYNC_WRITE = 0x83
    FAST_SYNC_READ = 0x8A
    BULK_READ = 0x92
    BULK_WRITE = 0x93
    FAST_BULK_READ = 0x9A


class Err(enum.IntEnum):
    """Status packet error numbers (low 7 bits); bit 7 is the hardware alert."""

    NONE = 0x00
    RESULT_FAIL = 0x01
    INSTRUCTION = 0x02
    CRC = 0x03
    DATA_RANGE = 0x04
    DATA_LENGTH = 0x05
    DATA_LIMIT = 0x06
    ACCESS = 0x07


ALERT = 0x80

_WRITE_ERR = {
    WriteResult.OK: Err.NONE,
    WriteResult.ACCESS: Err.ACCESS,
    WriteResult.DATA_RANGE: Err.DATA_RANGE,
    WriteResult.DATA_LIMIT: Err.DATA_LIMIT,
    WriteResult.DATA_LENGTH: Err.DATA_LENGTH,
}


def _crc_table() -> tuple[int, ...]:
    table = []
    for i in range(256):
        crc = i << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) if crc & 0x8000 else (crc << 1)
        table.append(crc & 0xFFFF)
    return tuple(table)


_CRC_TABLE = _crc_table()


def crc16(data: bytes | bytearray | Sequence[int], crc: int = 0) -> int:
    """CRC-16/0x8005 (MSB first, init ``crc``) of ``data``, as Protocol 2.0 defines it."""
    t = _CRC_TABLE
    for b in data:
        crc = ((crc << 8) ^ t[((crc >> 8) ^ b) & 0xFF]) & 0xFFFF
    return crc


def stuff(body: bytes) -> bytes:
    """Insert ``FD`` after every ``FF FF FD`` in INST..PARAMS."""
    if b"\xff\xff\xfd" not in body:
        return bytes(body)
    out = bytearray()
    for b in body:
        out.append(b)
        if b == 0xFD and len(out) >= 3 and out[-3] == 0xFF and out[-2] == 0xFF:
            out.append(0xFD)
    return bytes(out)


def unstuff(body: bytes) -> bytes:
    """Remove the ``FD`` that follows each ``FF FF FD`` (inverse of :func:`stuff`)."""
    if b"\xff\xff\xfd\xfd" not in body:
        return bytes(body)
    out = bytearray()
    i, n = 0, len(body)
    while i < n:
        b = body[i]
        out.append(b)
        if b == 0xFD and len(out) >= 3 and out[-3] == 0xFF and out[-2] == 0xFF and i + 1 < n and body[i + 1] == 0xFD:
            i += 1  # skip the stuffed FD
        i += 1
    return bytes(out)


def packet(servo_id: int, inst: int, params: bytes = b"", *, stuffing: bool = True) -> bytes:
    """A complete packet (instruction, or status with ``inst=0x55``): header, stuffed body, CRC."""
    body = bytes([inst]) + bytes(params)
    if stuffing:
        body = stuff(body)
    length = len(body) + 2
    head = HEADER + bytes([servo_id, length & 0xFF, length >> 8])
    frame = head + body
    crc = crc16(frame)
    return frame + bytes([crc & 0xFF, crc >> 8])


def status(servo_id: int, error: int, data: bytes = b"") -> bytes:
    """A status packet: ``INST 0x55 | ERR | DATA``."""
    return packet(servo_id, Inst.STATUS, bytes([error & 0xFF]) + bytes(data))


class Parser(FrameParser):
    """Protocol 2.0 instruction-packet parser (see :class:`sim.framing.FrameParser`)."""

    header = HEADER

    def _frame_length(self) -> int | None:
        if len(self.buf) < 7:
            return None
        length = self.buf[5] | (self.buf[6] << 8)
        return 0 if length < 3 or length > MAX_LENGTH else 7 + length

    def _check(self, frame: bytes) -> bool:
        return crc16(frame[:-2]) == frame[-2] | (frame[-1] << 8)

    def _decode(self, frame: bytes) -> Packet:
        body = unstuff(frame[7:-2])
        return Packet(servo_id=frame[4], inst=body[0], params=body[1:], size=len(frame))


KIND = {
    Inst.PING: "ping", Inst.READ: "read", Inst.WRITE: "write", Inst.REG_WRITE: "reg_write",
    Inst.ACTION: "action", Inst.FACTORY_RESET: "factory_reset", Inst.REBOOT: "reboot", Inst.CLEAR: "clear",
    Inst.SYNC_READ: "sync_read", Inst.SYNC_WRITE: "sync_write", Inst.FAST_SYNC_READ: "fast_sync_read",
    Inst.BULK_READ: "bulk_read", Inst.BULK_WRITE: "bulk_write", Inst.FAST_BULK_READ: "fast_bulk_read",
}


def kind_of(inst: int) -> str:
    """Packet kind name used by faults and counters (``"unknown"`` for other instructions)."""
    return KIND.get(inst, "unknown")  # a status packet (0x55) sent as a request is no instruction either


def _u16(b: bytes, i: int) -> int:
    return b[i] | (b[i + 1] << 8)


class DxlHandler:
    """Answers Protocol 2.0 instructions for the servos that hear the packet.

    ``servos``: the servos that are on the bus at the port's present baud
    rate (a servo at another baud hears only noise), looked up by their
    present ID for each packet.
    """

    protocol = "dynamixel"

    def error_byte(self, servo: VirtualServo, err: int, snap: Any) -> int:
        return (err & 0x7F) | (ALERT if servo.hardware_error(snap) else 0)

    def handle(self, pkt: Packet, servos: Sequence[VirtualServo], snap: Any) -> Outcome:
        kind = kind_of(pkt.inst)
        out = Outcome(kind)
        servos = [s for s in servos if not s.booting(float(snap.t))]  # restarting after a Reboot: deaf
        by_id = {s.id: s for s in servos}
        p = pkt.params
        inst = pkt.inst
        if inst == Inst.STATUS:  # another device's status packet on the line: servos ignore those
            return out
        for s in servos:
            s.heard()  # an instruction packet on the bus: every Bus Watchdog that hears it starts again
        bcast = pkt.servo_id == BROADCAST_ID
        target = None if bcast else by_id.get(pkt.servo_id)
        if not bcast and target is None:
            return out

        # the status decision is taken on receipt: a write of Status Return Level is answered at the old level
        levels = {s.id: s.status_return_level for s in servos}

        def answer(s: VirtualServo, err: int, data: bytes = b"", level: int = 2) -> None:
            # a unicast is answered under the id it was sent to, even if it just changed the ID
            sid = s.id if bcast else pkt.servo_id
            if levels.get(sid, s.status_return_level) >= level:
                out.replies.append(Reply(sid, status(sid, self.error_byte(s, err, snap), data), s.return_delay))

        if inst == Inst.PING:
            for s in ([target] if target else sorted(servos, key=lambda s: s.id)):
                t = s.table
                data = t.pack(Reg.MODEL_NUMBER, t.model_number) + bytes([s.get(Reg.FIRMWARE_VERSION)])
                answer(s, Err.NONE, data, level=0)
        elif inst == Inst.READ:
            if target is None:
                return out
            if len(p) != 4:
                answer(target, Err.DATA_LENGTH, level=1)
                return out
            data = target.read(_u16(p, 0), _u16(p, 2), snap)
            if data is None:
                answer(target, Err.ACCESS, level=1)
            else:
                answer(target, Err.NONE, data, level=1)
        elif inst in (Inst.WRITE, Inst.REG_WRITE):
            if len(p) < 3:
                if target:
                    answer(target, Err.DATA_LENGTH)
                return out
            addr, data = _u16(p, 0), p[2:]
            for s in ([target] if target else list(servos)):
                if inst == Inst.WRITE:
                    res = s.write(addr, data, snap, via="write")
                else:
                    res = s.reg_write(addr, data)
                if target:
                    answer(s, _WRITE_ERR[res])
        elif inst == Inst.ACTION:
            for s in ([target] if target else list(servos)):
                s.action(snap)
                if target:
                    answer(s, Err.NONE)
        elif inst == Inst.REBOOT:
            if target:
                answer(target, Err.NONE)
            for s in ([target] if target else list(servos)):
                s.reboot()
        elif inst == Inst.FACTORY_RESET:
            option = p[0] if p else 0xFF
            if option not in (0xFF, 0x01, 0x02):
                if target:
                    answer(target, Err.DATA_RANGE)
                return out
            if target is None:
                # e-Manual Protocol 2.0 "Factory Reset": with the broadcast ID and option 0xFF (reset all)
                # the instruction is not processed; 0x01 (keep ID) and 0x02 (keep ID and baud) are, unanswered.
                if option == 0xFF:
                    return out
                for s in list(servos):
                    s.factory_reset(keep_id=True, keep_baud=option == 0x02)
                return out
            answer(target, Err.NONE)
            target.factory_reset(keep_id=option in (0x01, 0x02), keep_baud=option == 0x02)
        elif inst == Inst.CLEAR:
            if target is None:
                return out
            if p[:5] != bytes([0x01, 0x44, 0x58, 0x4C, 0x22]):  # option 1 + the key, as dynamixel_sdk sends it
                answer(target, Err.DATA_RANGE)
            else:
                answer(target, Err.NONE if target.clear_multi_turn() else Err.RESULT_FAIL)
        elif inst in (Inst.SYNC_READ, Inst.FAST_SYNC_READ):
            if not bcast or len(p) < 5:
                return out
            addr, length, ids = _u16(p, 0), _u16(p, 2), list(p[4:])
            if inst == Inst.SYNC_READ:
                for sid in ids:
                    s = by_id.get(sid)
                    if s is None:
                        continue
                    data = s.read(addr, length, snap)
                    if data is None:
                        answer(s, Err.ACCESS, level=1)
                    else:
                        answer(s, Err.NONE, data, level=1)
            else:
                self._fast_read(out, [(by_id.get(sid), addr, length) for sid in ids], snap)
        elif inst in (Inst.BULK_READ, Inst.FAST_BULK_READ):
            if not bcast or len(p) % 5:
                return out
            items = [(by_id.get(p[k]), _u16(p, k + 1), _u16(p, k + 3)) for k in range(0, len(p), 5)]
            if inst == Inst.BULK_READ:
                for s, addr, length in items:
                    if s is None:
                        continue
                    data = s.read(addr, length, snap)
                    answer(s, Err.ACCESS if data is None else Err.NONE, data or b"", level=1)
            else:
                self._fast_read(out, items, snap)
        elif inst == Inst.SYNC_WRITE:
            if not bcast or len(p) < 4:
                return out
            sync_write(by_id, p, 4, _u16(p, 0), _u16(p, 2), snap)
        elif inst == Inst.BULK_WRITE:
            if not bcast:
                return out
            k = 0
            while k + 5 <= len(p):
                sid, addr, length = p[k], _u16(p, k + 1), _u16(p, k + 3)
                data = p[k + 5 : k + 5 + length]
                if len(data) < length:
                    break
                s = by_id.get(sid)
                if s is not None:
                    s.write(addr, data, snap, via="bulk_write")
                k += 5 + length
        else:
            if target:
                answer(target, Err.INSTRUCTION)
        return out

    def _fast_read(self, out: Outcome, items: list[tuple[VirtualServo | None, int, int]], snap: Any) -> None:
        """Fast Sync/Bulk Read: one status packet from ID 0xFE carrying every servo's slice.

        Layout: ``INST 0x55 | (ERR ID DATA CRC_L CRC_H)*``, where each slice's
        CRC is the running CRC of the packet up to it, so the last slice's CRC
        is the packet CRC. The body is not byte-stuffed (the servos chain
        their slices; dynamixel_sdk 4.1.0 reads it without unstuffing). A
        servo that is absent or whose Status Return Level is 0 leaves no slice.
        """
        slices: list[tuple[VirtualServo, int, bytes]] = []
        delay = 0.0
        for s, addr, length in items:
            if s is None or s.status_return_level < 1:
                continue
            data = s.read(addr, length, snap)
            err = Err.ACCESS if data is None else Err.NONE
            slices.append((s, self.error_byte(s, err, snap), data if data is not None else bytes(length)))
            delay = max(delay, s.return_delay)
        if not slices:
            return
        length = 1 + sum(len(d) + 4 for _, _, d in slices)
        frame = bytearray(HEADER + bytes([BROADCAST_ID, length & 0xFF, length >> 8, Inst.STATUS]))
        for s, err, data in slices:
            frame += bytes([err, s.id]) + data
            crc = crc16(frame)
            frame += bytes([crc & 0xFF, crc >> 8])
        out.replies.append(Reply(slices[0][0].id, bytes(frame), delay, ids=tuple(s.id for s, _, _ in slices)))
