"""One packet layer per vendor: frames sent, status packets received and parsed, the broadcast ping.

Both the servo bus (:mod:`drivers.serialbus` and its vendor subclasses) and
provisioning (:mod:`drivers.provision`) speak to the servos through these
objects, over an SDK port handler and packet handler:

- :meth:`PacketLayer.send` frames one instruction (the SDK adds header,
  checksum/CRC and byte stuffing) and starts the reply timer;
- :meth:`PacketLayer.rx_packet` takes one framed packet from the SDK and says
  whether it passed framing and checksum; :meth:`PacketLayer.parse` checks a
  status packet's own length field and returns its :class:`Reply`;
- :meth:`PacketLayer.broadcast_ping` asks every servo at once and
  :meth:`PacketLayer.ping_frames` is the one scanner of the reply stream: a
  frame cut short or failing its check counts as corrupt, whatever follows it
  is scanned on (a garbled length field must not hide the servos after it).

Values are never decoded by the SDKs here (the Feetech SDK's byte order is a
module global); the retry loop is :func:`drivers.base.retrying`, one for
everything that talks to servos.
"""

from __future__ import annotations

import abc
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

import dynamixel_sdk as dxl
import scservo_sdk as scs

from armctl.models.errors import CommError

Vendor = Literal["dynamixel", "feetech"]

BROADCAST_ID = 0xFE
INST_PING, INST_READ, INST_WRITE, INST_REBOOT = 0x01, 0x02, 0x03, 0x08
DXL_STATUS = 0x55  # Protocol 2.0 instruction byte of a status packet
DXL_HEADER = b"\xff\xff\xfd\x00"
FEETECH_HEADER = b"\xff\xff"
DXL_PING_SLOT_MS = 3.0  # each id answers a Protocol 2.0 broadcast ping in its own slot [ms] (e-Manual "Ping")
ALERT_BIT = 0x80  # Protocol 2.0 status Error byte bit 7: a hardware error is latched (e-Manual "Status Packet")

INSTRUCTION_ERRORS = {
    1: "result fail (the instruction could not be processed)",
    2: "instruction error (undefined instruction, or action without reg write)",
    3: "CRC error",
    4: "data range error (value outside the register's range)",
    5: "data length error",
    6: "data limit error (goal outside the position limits)",
    7: "access error (read-only register, or EEPROM written with torque on)",
}


@dataclass(frozen=True)
class Reply:
    """A validated status packet: servo id, status/error byte, parameter bytes."""

    id: int
    error: int
    params: bytes


class PacketLayer(abc.ABC):
    """One vendor's packets over an SDK ``port`` (PortHandler) and ``ph`` (PacketHandler)."""

    vendor: ClassVar[Vendor]
    sdk: ClassVar[Any]  # the vendor SDK module (dynamixel_sdk / scservo_sdk): same group-packet API
    header: ClassVar[bytes]  # the bytes every packet starts with
    status_overhead: ClassVar[int]  # bytes of a status packet besides its parameters
    sync_packet_bytes: ClassVar[int]  # bytes of a sync read/write besides its per-servo parameters

    def __init__(self, port: Any, ph: Any) -> None:
        self.port = port
        self.ph = ph

    @classmethod
    def status_reply_bytes(cls, n_params: int) -> int:
        """Length of a status packet with ``n_params`` parameter bytes [bytes]."""
        return cls.status_overhead + n_params

    @abc.abstractmethod
    def frame(self, servo_id: int, instruction: int, params: Sequence[int]) -> list[int]:
        """The instruction packet as the SDK's ``txPacket`` takes it (header and check left for it to fill)."""

    def send(self, servo_id: int, instruction: int, params: Sequence[int], reply_bytes: int | None = None) -> None:
        """Send one instruction packet; start the SDK's reply timer for ``reply_bytes`` bytes (None: leave it)."""
        result = self.ph.txPacket(self.port, self.frame(servo_id, instruction, params))
        if result != self.sdk.COMM_SUCCESS:
            raise CommError(f"sending failed: {self.ph.getTxRxResult(result)}", servo_id=servo_id)
        if reply_bytes is not None:
            self.port.setPacketTimeout(reply_bytes)

    @abc.abstractmethod
    def rx_packet(self) -> tuple[list[int], bool]:
        """One framed packet from the SDK and whether it passed framing/checksum."""

    @abc.abstractmethod
    def parse(self, packet: list[int]) -> Reply:
        """The status packet as a Reply; CommError if its own length field does not fit."""

    @staticmethod
    @abc.abstractmethod
    def read_params(address: int, length: int) -> list[int]: ...

    @staticmethod
    @abc.abstractmethod
    def write_params(address: int, data: Sequence[int]) -> list[int]: ...

    @staticmethod
    def instruction_error(error: int) -> str | None:
        """Text of an instruction (not hardware) error in a status byte, or None (Feetech: a status byte
        carries hardware error bits only)."""
        return None

    # ------------------------------------------------------------------ broadcast ping
    def broadcast_ping(self, window_s: float, quiet_s: float, enough: Callable[[bytes], bool] | None = None) -> bytes:
        """Send a broadcast ping and return the bytes that came back: listening ends after ``window_s``, or
        once the line has been quiet ``quiet_s`` after bytes came in (and ``enough(bytes)`` holds, if given)."""
        self.send(BROADCAST_ID, INST_PING, [])
        start = last = time.monotonic()
        buf = bytearray()
        ready = False
        while True:
            chunk = self.port.readPort(4096)
            now = time.monotonic()
            if chunk:
                buf += chunk
                last = now
                ready = enough is None or enough(bytes(buf))
            elif now - start > window_s or (buf and ready and now - last > quiet_s):
                break
            else:
                time.sleep(0.0002)
        return bytes(buf)

    def ping_frames(self, buf: bytes) -> tuple[list[tuple[int, bytes]], int]:
        """Ping status packets in a byte stream: [(id, parameters)] in order, and how many frames were corrupt
        (failed their check, or were cut short by the end of the stream)."""
        out: list[tuple[int, bytes]] = []
        corrupt = 0
        i = 0
        while (j := buf.find(self.header, i)) >= 0:
            end = self._frame_end(buf, j)
            if end is None:  # the stream ends inside the frame's head: a reply cut short, if any of it came
                corrupt += len(buf) - j > len(self.header)
                break
            valid, reply = self._ping_reply(buf[j:end]) if end <= len(buf) else (False, None)
            if not valid:  # cut short, garbled, or a garbled length field: scan on inside it
                corrupt += 1
                i = j + len(self.header) - 1
                continue
            if reply is not None:
                out.append(reply)
            i = end
        return out, corrupt

    @abc.abstractmethod
    def _frame_end(self, buf: bytes, j: int) -> int | None:
        """Where the frame whose header is at ``j`` ends by its length (None: the stream ends before that says)."""

    @abc.abstractmethod
    def _ping_reply(self, frame: bytes) -> tuple[bool, tuple[int, bytes] | None]:
        """Whether ``frame`` passes its check, and the (id, parameters) of a ping status packet in it."""


class DynamixelPackets(PacketLayer):
    """Protocol 2.0 (``dynamixel_sdk``)."""

    vendor = "dynamixel"
    sdk = dxl
    header = DXL_HEADER
    status_overhead = 11  # header 4, id, length 2, instruction, error, CRC 2
    sync_packet_bytes = 14  # header 4, id, length 2, instruction, address 2, data length 2, CRC 2

    @classmethod
    def packet_handler(cls) -> Any:
        return dxl.PacketHandler(2.0)

    def frame(self, servo_id: int, instruction: int, params: Sequence[int]) -> list[int]:
        n = len(params) + 3  # instruction + params + CRC
        packet = [0] * (n + 7)
        packet[4], packet[5], packet[6], packet[7] = servo_id, n & 0xFF, n >> 8, instruction
        packet[8 : 8 + len(params)] = list(params)
        return packet

    def rx_packet(self) -> tuple[list[int], bool]:
        packet, result = self.ph.rxPacket(self.port, False)
        return list(packet), result == dxl.COMM_SUCCESS

    def parse(self, packet: list[int]) -> Reply:
        if len(packet) < 11:
            raise CommError(f"status packet of {len(packet)} bytes is too short")
        length = packet[5] | (packet[6] << 8)
        if packet[7] != DXL_STATUS or length < 4 or len(packet) < 7 + length:
            raise CommError(f"malformed status packet from servo {packet[4]}", servo_id=packet[4])
        return Reply(packet[4], packet[8], bytes(packet[9 : 9 + length - 4]))

    @staticmethod
    def read_params(address: int, length: int) -> list[int]:
        return [address & 0xFF, address >> 8, length & 0xFF, length >> 8]

    @staticmethod
    def write_params(address: int, data: Sequence[int]) -> list[int]:
        return [address & 0xFF, address >> 8, *data]

    @staticmethod
    def instruction_error(error: int) -> str | None:
        code = error & ~ALERT_BIT
        return INSTRUCTION_ERRORS.get(code, f"error code {code}") if code else None

    def _frame_end(self, buf: bytes, j: int) -> int | None:
        return None if j + 7 > len(buf) else j + 7 + (buf[j + 5] | (buf[j + 6] << 8))

    def _ping_reply(self, frame: bytes) -> tuple[bool, tuple[int, bytes] | None]:
        if len(frame) < 11 or self.ph.updateCRC(0, list(frame), len(frame) - 2) != frame[-2] | (frame[-1] << 8):
            return False, None
        # (an instruction packet, e.g. an echo of the ping, is valid but no reply)
        return True, ((frame[4], bytes(frame[9:-2])) if frame[7] == DXL_STATUS else None)

    @staticmethod
    def ping_model(params: bytes) -> tuple[int, int] | None:
        """(model number, firmware version) of a ping reply's parameters, None if they are not 3 bytes."""
        return (params[0] | (params[1] << 8), params[2]) if len(params) == 3 else None


class FeetechPackets(PacketLayer):
    """STS/SMS and SCS (``scservo_sdk`` 1.0): the same framing; byte order only matters to values."""

    vendor = "feetech"
    sdk = scs
    header = FEETECH_HEADER
    status_overhead = 6  # header 2, id, length, error, checksum
    sync_packet_bytes = 8  # header 2, id, length, instruction, address, data length, checksum

    @classmethod
    def packet_handler(cls, big_endian: bool = False) -> Any:
        # Sets the SDK's global byte order; nothing here depends on it.
        return scs.PacketHandler(1 if big_endian else 0)

    def frame(self, servo_id: int, instruction: int, params: Sequence[int]) -> list[int]:
        packet = [0] * (6 + len(params))
        packet[2], packet[3], packet[4] = servo_id, len(params) + 2, instruction
        packet[5 : 5 + len(params)] = list(params)
        return packet

    def rx_packet(self) -> tuple[list[int], bool]:
        packet, result = self.ph.rxPacket(self.port)
        return list(packet), result == scs.COMM_SUCCESS

    def parse(self, packet: list[int]) -> Reply:
        if len(packet) < 6:
            raise CommError(f"status packet of {len(packet)} bytes is too short")
        length = packet[3]
        if length < 2 or len(packet) < length + 4:
            raise CommError(f"malformed status packet from servo {packet[2]}", servo_id=packet[2])
        return Reply(packet[2], packet[4], bytes(packet[5 : 5 + length - 2]))

    @staticmethod
    def read_params(address: int, length: int) -> list[int]:
        return [address, length]

    @staticmethod
    def write_params(address: int, data: Sequence[int]) -> list[int]:
        return [address, *data]

    def _frame_end(self, buf: bytes, j: int) -> int | None:
        return None if j + 6 > len(buf) else j + 6  # a ping status packet has no parameters

    def status_frames(self, buf: bytes) -> list[tuple[int, int]]:
        """(id, number of data bytes) of every status packet in a byte stream that passes its checksum
        (``FF FF | ID | LEN | ERR | PARAMS | CHK``, LEN = data bytes + 2)."""
        out: list[tuple[int, int]] = []
        i = 0
        while (j := buf.find(self.header, i)) >= 0:
            if j + 4 > len(buf):
                break
            end = j + 4 + buf[j + 3]
            if buf[j + 3] >= 2 and end <= len(buf) and (~sum(buf[j + 2 : end - 1]) & 0xFF) == buf[end - 1]:
                out.append((buf[j + 2], buf[j + 3] - 2))
                i = end
            else:
                i = j + 1
        return out

    def _ping_reply(self, frame: bytes) -> tuple[bool, tuple[int, bytes] | None]:
        valid = frame[3] == 2 and (~sum(frame[2:5]) & 0xFF) == frame[5] and frame[2] < BROADCAST_ID
        return valid, ((frame[2], b"") if valid else None)


PACKETS: dict[Vendor, type[PacketLayer]] = {"dynamixel": DynamixelPackets, "feetech": FeetechPackets}
