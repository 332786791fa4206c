"""What both servo protocols share: a resynchronising frame parser and the reply records.

A servo listening on a bus sees a byte stream, not packets. It hunts for the
header, reads the length, waits for the rest and checks the CRC/checksum;
anything that does not check out costs one byte and the hunt goes on from
the next byte. A packet that does not complete within its own transmission
time plus a grace period (the servo's packet timeout) is given up the same
way, so a truncated request can never hold the parser.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any

from armctl.sim.servos import VirtualServo


@dataclass(frozen=True)
class Packet:
    """A decoded instruction packet (params unstuffed); ``size`` [bytes] on the wire."""

    servo_id: int
    inst: int
    params: bytes
    size: int


@dataclass
class Reply:
    """One reply put on the wire: from servo(s) ``ids``, after ``delay`` [s] (Return Delay Time)."""

    servo_id: int
    data: bytes
    delay: float
    ids: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        if not self.ids:
            self.ids = (self.servo_id,)


@dataclass
class Outcome:
    """What handling one packet produced: its kind and the replies in wire order."""

    kind: str
    replies: list[Reply] = field(default_factory=list)


class FrameParser:
    """Incremental, resynchronising parser; subclasses define the frame format.

    ``feed(data)``, then iterate ``packets()``. ``byte_time`` [s/byte] (10
    bits at the present baud rate) lets a long packet take its time on the
    wire; ``grace`` [s] is added to it. Counters: ``garbage`` bytes skipped,
    ``crc_errors``, ``stale`` incomplete packets given up.
    """

    header: bytes = b""

    def __init__(self, *, grace: float = 0.05, clock: Callable[[], float] = time.monotonic) -> None:
        self.buf = bytearray()
        self.grace = grace
        self.byte_time = 10.0 / 1_000_000
        self.clock = clock
        self._partial_since: float | None = None
        self.garbage = 0
        self.crc_errors = 0
        self.stale = 0

    def feed(self, data: bytes) -> None:
        self.buf += data

    def pending(self) -> bool:
        """True while bytes that may start a packet are buffered."""
        return bool(self.buf)

    def _skip(self, n: int) -> None:
        del self.buf[:n]
        self.garbage += n
        self._partial_since = None

    # subclass interface ---------------------------------------------------
    def _frame_length(self) -> int | None:
        """Total frame length from the buffered header, 0 if the header is impossible, None if too short."""
        raise NotImplementedError

    def _check(self, frame: bytes) -> bool:
        raise NotImplementedError

    def _decode(self, frame: bytes) -> Packet:
        raise NotImplementedError

    # ----------------------------------------------------------------------
    def packets(self) -> Iterator[Packet]:
        buf, head = self.buf, self.header
        while buf:
            i = buf.find(head)
            if i < 0:
                keep = next((k for k in range(len(head) - 1, 0, -1) if buf.endswith(head[:k])), 0)
                if len(buf) > keep:
                    self._skip(len(buf) - keep)
                if buf and self._expired(len(head)):
                    self._skip(len(buf))
                return
            if i:
                self._skip(i)
            total = self._frame_length()
            if total == 0:
                self._skip(1)
                continue
            if total is None or len(buf) < total:
                if self._expired(total or len(head)):
                    self.stale += 1
                    self._skip(1)
                    continue
                return
            frame = bytes(buf[:total])
            if not self._check(frame):
                self.crc_errors += 1
                self._skip(1)
                continue
            del buf[:total]
            self._partial_since = None
            yield self._decode(frame)

    def _expired(self, total: int) -> bool:
        """Whether the incomplete frame at the head has had its time on the wire, plus grace."""
        now = self.clock()
        if self._partial_since is None:
            self._partial_since = now
            return False
        return now - self._partial_since > self.grace + total * self.byte_time


def sync_write(by_id: Mapping[int, VirtualServo], p: bytes, start: int, addr: int, length: int, snap: Any) -> None:
    """Carry out a Sync Write whose (id, ``length`` data bytes) entries begin at ``p[start]``: each servo
    listed writes its bytes at ``addr``. A parameter block that does not divide into whole entries is
    ignored (both vendors' servos take none of it)."""
    step = 1 + length
    if length == 0 or (len(p) - start) % step:
        return
    for k in range(start, len(p), step):
        s = by_id.get(p[k])
        if s is not None:
            s.write(addr, p[k + 1 : k + step], snap, via="sync_write")
