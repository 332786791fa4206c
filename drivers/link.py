"""A link to servos of one vendor at a baud rate that can change: what provisioning talks through.

The packets are the vendor's :mod:`drivers.packets` layer, the one the servo
bus uses too; what differs from the bus is the timing: no arm configuration
says which servos to expect, so each reply gets a timeout worked out from the
adapter's latency timer and the baud rate (tripled on a retry, for a reply
that came late under load), and reads and writes are retried within a
:class:`drivers.base.RetryPolicy` by :func:`drivers.base.retrying`, the bus's
retry loop.
"""

from __future__ import annotations

import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from typing import Any

from armctl.drivers.base import RetryPolicy, retrying
from armctl.models.errors import CommError, PortError
from armctl.drivers.packets import DXL_PING_SLOT_MS, INST_READ, INST_WRITE, PACKETS, Reply, Vendor
from armctl.drivers.serialport import exclusive_port_handler, latency_timer_ms


class Link:
    """One vendor's packet layer (:mod:`drivers.packets`, as the bus uses it) on ``port``, at a baud rate
    that can change; reads and writes are retried within ``retry`` (:func:`drivers.base.retrying`)."""

    def __init__(self, port: str, vendor: Vendor, retry: RetryPolicy = RetryPolicy()) -> None:
        self.vendor = vendor
        self.port_name = port
        self.retry = retry
        packets = PACKETS[vendor]
        self.port: Any = exclusive_port_handler(packets.sdk.PortHandler, port)
        # the SDK keeps a fixed list of rates; the port itself takes any rate the adapter can do
        self.port.getCFlagBaud = lambda baud: int(baud)
        self.wire = packets(self.port, packets.packet_handler())  # Feetech: framing only; values decoded here
        latency = latency_timer_ms(port)
        self.latency_ms = 2.0 if latency is None else float(latency)
        self.baud: int | None = None

    def set_baud(self, baud: int) -> None:
        if self.baud == baud:
            return
        self.port.baudrate = int(baud)
        try:
            if not self.port.setupPort(int(baud)):
                raise PortError(f"cannot set {self.port_name} to {baud} baud")
        except PortError:
            raise
        except (OSError, ValueError) as e:
            raise PortError(f"cannot set {self.port_name} to {baud} baud: {e}") from e
        self.baud = int(baud)

    def close(self) -> None:
        try:
            self.port.closePort()
        except Exception:  # noqa: BLE001 - closing never raises
            pass

    def __enter__(self) -> "Link":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @contextmanager
    def _guard(self) -> Iterator[None]:
        """OS errors of the port become PortError; the SDK's ``is_using`` flag is always released."""
        self.port.is_using = False
        try:
            yield
        except (OSError, ValueError) as e:
            raise PortError(f"serial port {self.port_name} failed ({e}); was the adapter unplugged?") from e
        finally:
            self.port.is_using = False

    # timing
    def byte_ms(self) -> float:
        assert self.baud is not None
        return 10_000.0 / self.baud

    def reply_timeout_ms(self, reply_bytes: int, slow: bool = False) -> float:
        """How long to wait for one reply [ms]: the adapter's latency both ways, the bytes, the
        servo's default return delay (0.5 ms); ``slow`` triples it for a second try."""
        t = 2.0 * self.latency_ms + 2.0 + reply_bytes * self.byte_ms() + 0.5
        return 3.0 * t + 10.0 if slow else t

    # packets
    def _receive(self, servo_id: int, timeout_ms: float) -> Reply | None:
        """The reply from ``servo_id``, or None if none came in time (others' replies are skipped)."""
        self.port.setPacketTimeoutMillis(timeout_ms)
        deadline = time.monotonic() + timeout_ms / 1000.0
        while True:
            with self._guard():
                try:
                    packet, ok = self.wire.rx_packet()
                except IndexError:  # the Feetech SDK on a short packet
                    return None
            if not ok:
                return None
            try:
                reply: Reply | None = self.wire.parse(packet)
            except CommError:
                reply = None
            if reply is not None and reply.id == servo_id:
                return reply
            remaining = (deadline - time.monotonic()) * 1000.0
            if remaining <= 0:
                return None
            self.port.setPacketTimeoutMillis(remaining)

    def transact(self, servo_id: int, inst: int, params: Sequence[int], n_reply: int, *, slow: bool = False
                 ) -> Reply | None:
        """One request and its validated reply (None if none; a wrong length counts as none)."""
        with self._guard():
            self.wire.send(servo_id, inst, params)
        reply = self._receive(servo_id, self.reply_timeout_ms(self.wire.status_reply_bytes(n_reply), slow))
        if reply is None or len(reply.params) != n_reply:
            return None
        return reply

    def read(self, servo_id: int, address: int, size: int) -> bytes:
        """Raw bytes of a register block; CommError once the retry policy is spent on silent tries."""
        params = self.wire.read_params(address, size)

        def once(attempt: int) -> bytes:
            reply = self.transact(servo_id, INST_READ, params, size, slow=attempt > 1)
            if reply is None:
                raise CommError(f"no reply at {self.baud} baud", servo_id=servo_id)
            return reply.params

        return retrying(self.retry, f"read of address {address}", once, servo_id=servo_id)

    def write(self, servo_id: int, address: int, data: Sequence[int], *, what: str, retry: bool = True) -> None:
        """Write bytes and wait for the acknowledgement (``retry`` False: one try); CommError if none comes
        or the servo refuses the write."""
        params = self.wire.write_params(address, data)

        def once(attempt: int) -> Reply:
            reply = self.transact(servo_id, INST_WRITE, params, 0, slow=attempt > 1)
            if reply is None:
                raise CommError(f"no acknowledgement at {self.baud} baud", servo_id=servo_id, register=what)
            return reply

        policy = self.retry if retry else RetryPolicy(attempts=1, budget=self.retry.budget)
        reply = retrying(policy, f"write of {what}", once, servo_id=servo_id, register=what)
        text = self.wire.instruction_error(reply.error)
        if text:
            raise CommError(f"servo {servo_id} refused the write of {what}: {text}", servo_id=servo_id, register=what)

    def broadcast_ping(self, max_id: int) -> tuple[list[tuple[int, bytes]], int]:
        """Every status packet answering a broadcast ping: [(id, params)] and the count of corrupt frames.

        The window covers the Dynamixel slots up to ``max_id``; listening stops
        early once the line has been quiet for a few slots after the last reply.
        """
        dxl = self.vendor == "dynamixel"
        frame_ms = self.wire.status_reply_bytes(3 if dxl else 0) * self.byte_ms()
        slot = max(DXL_PING_SLOT_MS, frame_ms + 1.0) if dxl else frame_ms + 0.5
        window = (slot * (max_id + 2) if dxl else slot * 4) + 2.0 * self.latency_ms + 3.0
        quiet = 4.0 * slot + 2.0 * self.latency_ms + 2.0
        with self._guard():
            buf = self.wire.broadcast_ping(window / 1000.0, quiet / 1000.0)
        return self.wire.ping_frames(buf)
