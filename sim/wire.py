"""What a real servo bus adds to the bytes: the pty's baud rate, the servos' answer times, a USB adapter.

The port's bit rate is read from the pty (the client set it with termios);
the answer-time figures and the FTDI latency timer are sourced below.
"""

from __future__ import annotations

import fcntl
import math
import random
import struct
import termios

_TCGETS2 = 0x802C542A  # Linux: struct termios2 with the numeric c_ispeed / c_ospeed
_TERMIOS_SPEEDS = {getattr(termios, n): int(n[1:]) for n in dir(termios) if n.startswith("B") and n[1:].isdigit()}


def port_baud(fd: int) -> int | None:
    """The bit rate [bit/s] the pty is set to (the client's setting; master and slave share it)."""
    try:
        buf = bytearray(44)
        fcntl.ioctl(fd, _TCGETS2, buf)
        ispeed, ospeed = struct.unpack_from("II", buf, 36)
        return int(ospeed or ispeed)
    except OSError:
        pass
    try:
        return _TERMIOS_SPEEDS.get(termios.tcgetattr(fd)[5])
    except termios.error:
        return None


# ---------------------------------------------------------------------------- timing a real bus has
# A servo's answer time at Return Delay Time 0, as measured on an AX-12 (Xevelabs, "USB2AX: Dynamixel
# protocol notes", Timing): 18 us (PING) to 22 us (READ) from the stop bit of the instruction's last byte
# to the start bit of the status packet, plus up to the length of the motor-control interrupt (about
# 130 us, every 1 ms) when the instruction ends while it runs. No such figures are published for the
# XL330 / XL430 / STS3215: assumed the same for every servo modelled (an assumption; their firmware runs
# on other chips).
ANSWER_S = 20e-6  # [s] answer time outside the control interrupt
CONTROL_PERIOD_S = 1e-3  # [s] period of the motor-control interrupt
CONTROL_BUSY_S = 130e-6  # [s] length of the motor-control interrupt
MEAN_ANSWER_S = ANSWER_S + CONTROL_BUSY_S ** 2 / (2.0 * CONTROL_PERIOD_S)  # [s] its mean over a random phase


def answer_time(rng: random.Random) -> float:
    """One servo answer time [s] (on top of its Return Delay Time): the answer time plus what is left of
    the control interrupt if the instruction ended inside it (at a random phase of its period)."""
    phase = rng.random() * CONTROL_PERIOD_S
    return ANSWER_S + max(0.0, CONTROL_BUSY_S - phase)


# FTDI AN232B-04 "Data Throughput, Latency and Handshaking", section "Small Amounts of Data and End of
# Buffer Conditions": an FTDI USB-serial chip (FT232R, FT2232C, FT232BM, ...) sends what it received to
# the host when its buffer is full (a 64-byte USB packet: 2 status bytes + 62 data bytes) or when its
# latency timer runs out; the timer counts from the last packet sent to the host and restarts with every
# one (at a time-out the chip sends the 2 status bytes and whatever it holds, even nothing). 16 ms by
# default; 1..255 ms settable ("Adjusting the Receive Buffer Latency Timer"; Linux: sysfs latency_timer).
# The timer holds the receive direction only: the host's requests are not delayed here (USB frames of
# 1 ms on the way out are not modelled either).
USB_PACKET_DATA = 62  # [bytes] data in one full USB packet from the chip
FTDI_DEFAULT_LATENCY_MS = 16  # the latency timer as an FTDI chip comes
LATENCY_MS_MAX = 255  # the largest latency timer an FTDI chip takes [ms]


class UsbAdapter:
    """The receive side of a USB-serial adapter with an FTDI latency timer, as the host sees it.

    ``take(data, at, byte_time)``: bytes that reached the chip, the last at
    ``at`` [s] (one every ``byte_time`` [s] before it; 0 = all at once);
    returns what goes to the host at once (whole 62-byte packets). ``due(now)``:
    what the timer lets through by ``now`` (None if nothing yet);
    ``next_time()``: when that is [s] (None while nothing is held).
    """

    def __init__(self, latency: float, origin: float) -> None:
        if not latency > 0.0:
            raise ValueError(f"latency must be > 0 [s], got {latency!r}")
        self.latency = float(latency)
        self.origin = float(origin)  # when the timer last restarted (a packet went to the host) [s]
        self.held = bytearray()
        self.packets = 0  # USB packets with data sent to the host

    def next_time(self) -> float | None:
        return self.origin + self.latency if self.held else None

    def due(self, now: float) -> bytes | None:
        if not self.held or now < self.origin + self.latency:
            return None
        self.origin += self.latency
        out, self.held = bytes(self.held), bytearray()
        self.packets += 1
        return out

    def take(self, data: bytes, at: float, byte_time: float = 0.0) -> list[bytes]:
        if at > self.origin:  # the empty packets of the time-outs since: the timer restarted with each
            self.origin += self.latency * math.floor((at - self.origin) / self.latency)
        self.held += data
        full = len(self.held) // USB_PACKET_DATA * USB_PACKET_DATA
        if not full:
            return []
        out = [bytes(self.held[k:k + USB_PACKET_DATA]) for k in range(0, full, USB_PACKET_DATA)]
        del self.held[:full]
        self.origin = max(self.origin, at - len(self.held) * byte_time)  # when the last full packet left
        self.packets += len(out)
        return out
