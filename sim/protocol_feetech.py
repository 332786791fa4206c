"""Feetech STS/SMS (little-endian) and SCS (big-endian) protocol, servo side.

Packet: ``FF FF | ID | LEN | INST | PARAMS | CHK`` with LEN = len(PARAMS) + 2
and ``CHK = ~(ID + LEN + INST + sum(PARAMS)) & 0xFF``. A status packet has
the servo's error byte where the instruction goes. The framing is the same
for both series; only the byte order of two-byte registers differs, and that
lives in each servo's control table, so one bus can carry both.

Error byte (scservo_sdk's names): bit 0 input voltage, 1 angle sensor, 2
overheat, 3 over-current, 5 overload. There is no error bit for a bad
instruction, a read-only register or a checksum: the servo stays silent on
a bad checksum and ignores what it cannot do.
"""

from __future__ import annotations

import enum
from collections.abc import Sequence
from typing import Any

from armctl.sim.framing import FrameParser, Outcome, Packet, Reply, sync_write
from armctl.sim.servos import VirtualServo

HEADER = b"\xff\xff"
BROADCAST_ID = 0xFE


class Inst(enum.IntEnum):
    PING = 0x01
    READ = 0x02
    WRITE = 0x03
    REG_WRITE = 0x04
    ACTION = 0x05
    SYNC_READ = 0x82
    SYNC_WRITE = 0x83


KIND = {
    Inst.PING: "ping", Inst.READ: "read", Inst.WRITE: "write", Inst.REG_WRITE: "reg_write",
    Inst.ACTION: "action", Inst.SYNC_READ: "sync_read", Inst.SYNC_WRITE: "sync_write",
}


def kind_of(inst: int) -> str:
    try:
        return KIND[Inst(inst)]
    except ValueError:
        return "unknown"


def checksum(body: bytes | bytearray) -> int:
    """``~sum(ID, LEN, INST/ERR, PARAMS) & 0xFF``."""
    return ~sum(body) & 0xFF


def packet(servo_id: int, inst_or_error: int, params: bytes = b"") -> bytes:
    """A complete packet (instruction, or status with the error byte in place of INST)."""
    body = bytes([servo_id, len(params) + 2, inst_or_error]) + bytes(params)
    return HEADER + body + bytes([checksum(body)])


def status(servo_id: int, error: int, data: bytes = b"") -> bytes:
    return packet(servo_id, error, data)


class Parser(FrameParser):
    """Feetech instruction-packet parser (see :class:`sim.framing.FrameParser`)."""

    header = HEADER

    def _frame_length(self) -> int | None:
        if len(self.buf) < 4:
            return None
        if self.buf[2] == 0xFF:  # FF FF FF ...: the header starts one byte later
            return 0
        length = self.buf[3]
        return 0 if length < 2 else 4 + length

    def _check(self, frame: bytes) -> bool:
        return checksum(frame[2:-1]) == frame[-1]

    def _decode(self, frame: bytes) -> Packet:
        return Packet(servo_id=frame[2], inst=frame[4], params=frame[5:-1], size=len(frame))


class FeetechHandler:
    """Answers Feetech instructions for the servos that hear the packet.

    Response Status Level 0: only PING and READ (and sync read) are answered;
    1 (factory): every instruction to a single id is answered.
    """

    protocol = "feetech"

    def handle(self, pkt: Packet, servos: Sequence[VirtualServo], snap: Any) -> Outcome:
        out = Outcome(kind_of(pkt.inst))
        by_id = {s.id: s for s in servos}
        p, inst = pkt.params, pkt.inst
        bcast = pkt.servo_id == BROADCAST_ID
        target = None if bcast else by_id.get(pkt.servo_id)
        if not bcast and target is None:
            return out

        levels = {s.id: s.status_return_level for s in servos}  # as on receipt of the instruction

        def answer(s: VirtualServo, data: bytes = b"", *, always: bool = False) -> None:
            sid = s.id if bcast else pkt.servo_id  # answered under the id addressed, even after an ID write
            if always or levels.get(sid, s.status_return_level) >= 1:
                out.replies.append(Reply(sid, status(sid, s.hardware_error(snap), data), s.return_delay))

        if inst == Inst.PING:
            for s in ([target] if target else sorted(servos, key=lambda s: s.id)):
                answer(s, always=True)
        elif inst == Inst.READ:
            if target is None or len(p) != 2:
                return out
            data = target.read(p[0], p[1], snap)
            if data is not None:
                answer(target, data, always=True)
        elif inst in (Inst.WRITE, Inst.REG_WRITE):
            if len(p) < 2:
                return out
            for s in ([target] if target else list(servos)):
                if inst == Inst.WRITE:
                    s.write(p[0], p[1:], snap, via="write")
                else:
                    s.reg_write(p[0], p[1:])
                if target:
                    answer(s)
        elif inst == Inst.ACTION:
            for s in ([target] if target else list(servos)):
                s.action(snap)
                if target:
                    answer(s)
        elif inst == Inst.SYNC_READ:
            if not bcast or len(p) < 3:
                return out
            addr, length = p[0], p[1]
            for sid in p[2:]:
                s = by_id.get(sid)
                if s is None or s.table.endian == "big":
                    # SCS (big-endian) servos have no Sync Read (LeRobot's feetech driver: "'Sync Read' is not
                    # available with Feetech motors using Protocol 1"); a Feetech status byte has no
                    # bit for an unknown instruction, so the servo stays silent (assumed, as for a
                    # bad checksum: no reply is documented for either).
                    continue
                data = s.read(addr, length, snap)
                if data is not None:
                    answer(s, data, always=True)
        elif inst == Inst.SYNC_WRITE:
            if not bcast or len(p) < 2:
                return out
            sync_write(by_id, p, 2, p[0], p[1], snap)
        return out
