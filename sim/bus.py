"""The virtual servo bus: a pseudo-terminal that answers like a chain of real servos.

``python -m armctl.sim.bus --arm so101`` loads ``models/so101/arm.toml`` and its
MJCF, starts the physics (:class:`sim.world.World`) in a background thread,
opens a pseudo-terminal and prints the slave path (e.g. ``/dev/pts/3``) as
the first line of stdout. Anything that opens that path like a USB serial
adapter -- dynamixel_sdk, scservo_sdk, plain pyserial -- talks Protocol 2.0
(Dynamixel arms) or the Feetech protocol (Feetech arms) to virtual servos
whose control tables are those of the real models (:mod:`sim.tables`) and
whose joints are the physics (:mod:`sim.servos`).

Wire behaviour:

- A servo hears a packet only if the port's baud rate (as the client set it
  with termios; read from the pty master) equals the servo's Baud Rate, so a
  scan over baud rates finds it at one rate only.
- Replies come from the latest physics snapshot (never waiting for a step),
  after the servo's Return Delay Time; with ``--wire-timing`` the half-duplex
  line is modelled too (10 bits per byte at the port's baud rate): a request
  holds the line for its bytes from when it arrives (or when the line is next
  free, behind earlier requests and replies), and each reply is delivered when
  its last byte would have arrived. The time the bus takes to work out an
  answer hides under that wire time, as a servo's does: a broadcast sync
  write that came together with the sync read behind it is carried out once
  that read is answered, unless the read asks for registers it writes (a
  servo answers before it applies what it was told, Xevelabs' AX-12 notes;
  the physics has not stepped in between either way). Each servo also
  takes its own answer time, a little different every time (see
  :func:`answer_time`).
- With ``--usb-latency-ms MS`` the replies reach the host as through a
  USB-serial adapter with an FTDI latency timer (:class:`UsbAdapter`): held
  until the timer runs out or a 62-byte USB packet is full. Default: no
  adapter (the replies go to the pty as the servos send them).
- Broadcast writes are never answered; Status Return Level is honoured
  (as it was when the instruction arrived); sync/bulk reads are answered in
  the order the ids are listed, a broadcast ping in id order. A unicast is
  answered under the id it was sent to, so an ID write is acknowledged by
  the old id (the SDKs check the id of the reply).
- Garbage, partial packets and bad CRC/checksums are skipped up to the next
  header (see the protocol modules); nothing blocks the server.

Around the wire: faults (:mod:`sim.faults`), a goal log (every Goal Position
written, with the physics angle it means), a control channel
(``--control PATH``, a Unix socket speaking JSON lines; see
:class:`ControlServer`) for tests in other processes, and a hand that poses
the limp arm (:mod:`sim.hand`; ``--hand`` reads its commands on stdin) for
trying ``armctl calibrate`` without hardware.
"""

from __future__ import annotations

import argparse
import fcntl
import heapq
import itertools
import json
import math
import os
import random
import select
import signal
import struct
import sys
import termios
import threading
import time
import tty
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from armctl.models import armtoml, scene_path
from armctl.sim import protocol_dxl, protocol_feetech
from armctl.sim.control import ControlServer, GoalLog
from armctl.sim.faults import KEYS, FaultEngine, FaultKind, FaultSpec
from armctl.sim.framing import Outcome
from armctl.sim.hand import HandCommands
from armctl.sim.servos import VirtualServo
from armctl.sim.tables import Vendor, table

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


# ---------------------------------------------------------------------------- arm.toml
@dataclass(frozen=True)
class JointEntry:
    """One ``[[joint]]`` of arm.toml as the bus needs it."""

    name: str
    id: int
    servo: str
    zero_ticks: int
    direction: int
    travel_per_turn: float = 2.0 * math.pi  # [rad] per servo turn; a slide's metres_per_turn [m]


@dataclass(frozen=True)
class ArmEntry:
    """The parts of arm.toml the bus reads: MJCF path, vendor, protocol, baud [bit/s], joints."""

    name: str
    mjcf: Path
    vendor: Vendor
    protocol: str
    baud: int
    rest: str | None
    joints: tuple[JointEntry, ...]


def load_arm(arm: str | Path) -> ArmEntry:
    """Read ``models/<arm>/arm.toml`` (an arm name, a folder or the toml path)."""
    path = armtoml.locate(arm)
    cfg = armtoml.read(path)
    try:
        a = cfg["arm"]
        vendor = Vendor(str(a["vendor"]).lower())
        joints = tuple(
            JointEntry(name=str(j["name"]), id=int(j["id"]), servo=str(j["servo"]).lower(),
                       zero_ticks=int(j.get("zero_ticks", 2048)), direction=int(j.get("direction", 1)),
                       travel_per_turn=float(j.get("metres_per_turn", 2.0 * math.pi)))
            for j in cfg["joint"]
        )
        default_protocol = "2.0" if vendor is Vendor.DYNAMIXEL else "sts"
        entry = ArmEntry(
            name=str(a.get("name", path.parent.name)), mjcf=path.parent / str(a["mjcf"]), vendor=vendor,
            protocol=str(a.get("protocol", default_protocol)).lower(), baud=int(a.get("baud", 1_000_000)),
            rest=(str(a["rest"]) if a.get("rest") else None), joints=joints,
        )
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{path}: needs [arm] mjcf/vendor and [[joint]] name/id/servo entries ({e!r})") from e
    for j in joints:
        if table(j.servo).vendor is not vendor:
            raise ValueError(f"{path}: joint {j.name} has a {j.servo} servo, not a {vendor.value} one")
    return entry


def random_zeros(ranges: np.ndarray, ticks_per_turn: Sequence[float], position_max: Sequence[int],
                 travel_per_turn: Sequence[float], seed: int, margin: int = 32) -> list[tuple[int, int]]:
    """Random (factory_zero [ticks], mount_sign) per joint keeping its whole range inside 0..position_max.

    ranges: (n, 2) joint limits [rad or m] (±inf: most of a turn is assumed);
    travel_per_turn: joint motion per servo turn [rad or m].
    """
    rng = np.random.default_rng(seed)
    out = []
    for (lo, hi), tpt, pmax, travel in zip(ranges, ticks_per_turn, position_max, travel_per_turn):
        if not (math.isfinite(lo) and math.isfinite(hi)):
            lo, hi = -0.45 * travel, 0.45 * travel
        k = tpt / travel
        sign = int(rng.choice([-1, 1]))
        if sign > 0:
            zmin, zmax = margin - lo * k, pmax - margin - hi * k
        else:
            zmin, zmax = margin + hi * k, pmax - margin + lo * k
        if zmin > zmax:  # range wider than the encoder: centre it
            zmin = zmax = 0.5 * (zmin + zmax)
        out.append((int(round(rng.uniform(zmin, zmax))), sign))
    return out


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


# ---------------------------------------------------------------------------- server
_MAX_REPORTS = 20  # internal errors reported one line each; after that only counted


def _report_stderr(line: str) -> None:
    print(f"sim-bus: {line}", file=sys.stderr, flush=True)


class BusServer:
    """The pty and the servos behind it (one protocol per bus).

    world: a started or startable :class:`sim.world.World`; servos: the
    :class:`VirtualServo` on the bus; protocol: ``"dynamixel"`` or ``"feetech"``;
    usb_latency: the adapter's latency timer [s] (0: no adapter, replies go
    to the pty as sent); seed: of the servos' answer times (wire timing).
    """

    def __init__(self, world: Any, servos: Sequence[VirtualServo], protocol: str, *,
                 wire_timing: bool = False, goal_log: GoalLog | None = None,
                 faults: FaultEngine | None = None, link: str | Path | None = None,
                 report: Callable[[str], None] | None = None, hand: HandCommands | None = None,
                 usb_latency: float = 0.0, seed: int = 0) -> None:
        self.world = world
        self.servos = list(servos)
        if protocol == "dynamixel":
            self.handler: Any = protocol_dxl.DxlHandler()
            self.parser: Any = protocol_dxl.Parser()
            self.kind_of = protocol_dxl.kind_of
        elif protocol == "feetech":
            self.handler = protocol_feetech.FeetechHandler()
            self.parser = protocol_feetech.Parser()
            self.kind_of = protocol_feetech.kind_of
        else:
            raise ValueError(f"protocol must be 'dynamixel' or 'feetech', got {protocol!r}")
        self.protocol = protocol
        self.wire_timing = wire_timing
        self.goal_log = goal_log or GoalLog()
        self.faults = faults or FaultEngine()
        self.link = Path(link) if link else None
        self.hand = hand  # the hand on the arm (sim.hand), made on first use of the control channel's hand ops
        self.lock = threading.RLock()  # servo memory: the wire thread vs. the control channel
        self.master: int | None = None
        self.slave: int | None = None
        self.path: str | None = None
        self.vanished = False
        self._stop = threading.Event()
        self._wake_r, self._wake_w = os.pipe()
        self._schedule: list[tuple[float, int, bytes]] = []
        self._line_free = 0.0  # monotonic time [s] at which the modelled line is next idle (wire timing)
        self._rx_time = 0.0  # monotonic time [s] the last input was read: when its packets arrived
        self._seq = itertools.count()
        self._byte_time = 0.0  # [s] per byte at the port's baud rate (wire timing; 0 without)
        self._rng = random.Random(seed)  # the servos' answer times
        self.adapter = UsbAdapter(usb_latency, time.monotonic()) if usb_latency > 0.0 else None
        self.counters: dict[str, Any] = {
            "packets": 0, "replies": 0, "bytes_in": 0, "bytes_out": 0, "bytes_dropped": 0,
            "no_listener": 0, "by_kind": {}, "internal_errors": 0,
        }
        self.report = report or _report_stderr  # where the wire thread says what went wrong (one line each)
        for s in self.servos:
            s.on_goal = self.goal_log

    # -- pty
    def open(self) -> str:
        """Create the pseudo-terminal; returns the slave path (and makes the ``link`` symlink)."""
        if self.link is not None and self.link.exists() and not self.link.is_symlink():
            raise FileExistsError(f"--link {self.link} exists and is not a symlink: not replacing it")
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo, no line discipline: bytes pass as they are
        os.set_blocking(master, False)
        self.master, self.slave = master, slave
        self.path = os.ttyname(slave)
        if self.link is not None:
            if self.link.is_symlink() or self.link.exists():
                self.link.unlink()
            self.link.symlink_to(self.path)
        return self.path

    def close(self) -> None:
        """Close the pty (a client then sees EIO) and remove the link."""
        for fd in (self.master, self.slave):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self.master = self.slave = None
        if self.link is not None and self.link.is_symlink():
            try:
                self.link.unlink()
            except OSError:
                pass

    def stop(self) -> None:
        self._stop.set()
        try:
            os.write(self._wake_w, b"x")
        except OSError:
            pass

    # -- loop
    def serve_forever(self) -> None:
        """Answer packets until :meth:`stop`.

        An error while handling a packet or a fault is reported (one line,
        counted in ``counters["internal_errors"]``) and the loop goes on: the
        bus keeps answering, as a chain of servos would with one of them
        misbehaving.
        """
        while not self._stop.is_set():
            try:
                self._serve_once()
            except Exception as e:  # noqa: BLE001 - the wire must outlive any one bad packet or fault
                self._internal_error(e)
                self._stop.wait(0.001)  # an error that repeats at once must not spin the CPU

    def _internal_error(self, e: BaseException) -> None:
        self.counters["internal_errors"] += 1
        n = self.counters["internal_errors"]
        if n <= _MAX_REPORTS:
            more = "; further errors are only counted" if n == _MAX_REPORTS else ""
            self.report(f"wire thread: {type(e).__name__}: {e} (carrying on{more})")

    def _serve_once(self) -> None:
        """One turn of the loop: wait for input or a due reply, answer, run due faults."""
        now = time.monotonic()
        timeout = 0.05
        if self._schedule:
            timeout = max(0.0, min(timeout, self._schedule[0][0] - now))
        if self.adapter is not None and (due := self.adapter.next_time()) is not None:
            timeout = max(0.0, min(timeout, due - now))
        if self.parser.pending():
            timeout = min(timeout, self.parser.grace / 4)
        fds = [self._wake_r] + ([self.master] if self.master is not None else [])
        try:
            ready, _, _ = select.select(fds, [], [], timeout)
        except (OSError, ValueError):
            ready = []
        if self._wake_r in ready:
            try:
                os.read(self._wake_r, 64)
            except OSError:
                pass
        if self.master is not None and self.master in ready:
            self._receive()
        elif self.master is not None and self.parser.pending():
            self._rx_time = time.monotonic()
            self._dispatch_all(port_baud(self.master))  # lets a stale partial packet expire
        self._flush_due()
        self._run_scheduled_faults()

    def _receive(self) -> None:
        assert self.master is not None
        try:
            data = os.read(self.master, 65536)
        except BlockingIOError:
            return
        except OSError:
            return  # EIO while no client has the slave open (cannot happen while we hold it)
        if not data:
            return
        self._rx_time = time.monotonic()
        self.counters["bytes_in"] += len(data)
        self.parser.feed(data)
        self._dispatch_all(port_baud(self.master))

    def _dispatch_all(self, baud: int | None) -> None:
        if baud:
            self.parser.byte_time = 10.0 / baud
            self._byte_time = self.parser.byte_time if self.wire_timing else 0.0
        held: tuple[Any, list[VirtualServo]] | None = None  # a sync write waiting for the read behind it
        for pkt in self.parser.packets():
            try:
                if held is not None and not self._may_pass(pkt, held[0]):
                    self._carry_out(*held)
                    held = None
                if held is None and self._block(pkt, "sync_write") is not None:
                    held = (pkt, self._dispatch(pkt, baud, hold=True))
                else:
                    self._dispatch(pkt, baud)
            except Exception as e:  # noqa: BLE001 - one bad packet must not cost the ones behind it
                self._internal_error(e)
        if held is not None:
            self._carry_out(*held)

    def _block(self, pkt: Any, kind: str) -> tuple[int, int] | None:
        """(start address, length) of a broadcast ``kind`` packet (sync read / sync write), else None."""
        if pkt.servo_id != 0xFE or self.kind_of(pkt.inst) != kind:
            return None
        p = pkt.params
        if self.protocol == "dynamixel":  # ADDR_L ADDR_H LEN_L LEN_H (Protocol 2.0)
            return (p[0] | p[1] << 8, p[2] | p[3] << 8) if len(p) >= 4 else None
        return (p[0], p[1]) if len(p) >= 2 else None  # Feetech: ADDR LEN

    def _may_pass(self, pkt: Any, write: Any) -> bool:
        """Whether ``pkt`` may be answered before the sync write ``write`` ahead of it is carried out: a
        sync read of other registers (what it reads cannot depend on the write)."""
        read, wrote = self._block(pkt, "sync_read"), self._block(write, "sync_write")
        if read is None or wrote is None:
            return False
        return read[0] + read[1] <= wrote[0] or wrote[0] + wrote[1] <= read[0]

    def _carry_out(self, pkt: Any, hearing: list[VirtualServo]) -> None:
        """A held broadcast sync write, to the servos that heard it when it came (it has no replies)."""
        try:
            with self.lock:
                self.handler.handle(pkt, hearing, self.world.snapshot())
        except Exception as e:  # noqa: BLE001 - as for any packet
            self._internal_error(e)

    def _dispatch(self, pkt: Any, baud: int | None, *, hold: bool = False) -> list[VirtualServo]:
        """Answer one packet (timing and faults included); returns the servos that heard it. ``hold``: a
        broadcast sync write whose effect is left to :meth:`_carry_out` (its place on the line is taken)."""
        kind = self.kind_of(pkt.inst)
        c = self.counters
        c["packets"] += 1
        c["by_kind"][kind] = c["by_kind"].get(kind, 0) + 1
        arrived = self._rx_time
        with self.lock:
            hearing = [s for s in self.servos if s.baud == baud]
            if not hearing:
                c["no_listener"] += 1
            hearing = [s for s in hearing if not self.faults.silent(s.id) and not self.faults.lost(s.id, kind)]
            outcome = Outcome(kind) if hold else self.handler.handle(pkt, hearing, self.world.snapshot())
        if self.wire_timing and baud:
            # The request holds the line for its bytes once the line is free; each reply follows after its
            # Return Delay Time and its answer time, and the client has it when its last byte is through.
            byte_time = 10.0 / baud
            t = max(arrived, self._line_free) + pkt.size * byte_time
            for reply in outcome.replies:
                t += reply.delay + answer_time(self._rng) + len(reply.data) * byte_time
                for item in self.faults.transform(reply.ids, kind, reply.data):
                    self._send_at(t + item.delay, item.data)
                c["replies"] += 1
            self._line_free = t
        else:
            t = arrived
            for reply in outcome.replies:
                t += reply.delay
                for item in self.faults.transform(reply.ids, kind, reply.data):
                    self._send_at(t + item.delay, item.data)
                c["replies"] += 1
        self._flush_due()
        return hearing

    def _send_at(self, due: float, data: bytes) -> None:
        if data:
            heapq.heappush(self._schedule, (due, next(self._seq), data))

    def _flush_due(self) -> None:
        """Write what is due, in one write (a pty read then gets every reply that is there)."""
        now = time.monotonic()
        adapter = self.adapter
        out: list[bytes] = []
        while self._schedule and self._schedule[0][0] <= now + 50e-6:
            due, _, data = heapq.heappop(self._schedule)
            if adapter is None:
                out.append(data)
                continue
            held = adapter.due(due)  # the timer ran out before these bytes came
            if held:
                out.append(held)
            out += adapter.take(data, due, self._byte_time)
        if adapter is not None and (held := adapter.due(now + 50e-6)):
            out.append(held)
        if out:
            self._write(out[0] if len(out) == 1 else b"".join(out))

    def _write(self, data: bytes) -> None:
        if self.master is None:
            return
        try:
            n = os.write(self.master, data)
        except BlockingIOError:
            n = 0
        except OSError:
            n = 0
        self.counters["bytes_out"] += n
        self.counters["bytes_dropped"] += len(data) - n  # nobody reads: the adapter's buffer overflows

    def _run_scheduled_faults(self) -> None:
        for spec in self.faults.due():
            try:
                if spec.kind is FaultKind.HWERROR:
                    for s in self.servos:
                        if spec.servo_id in (None, s.id):
                            self.world.inject_error(s.joint, spec.error)
                elif spec.kind is FaultKind.VANISH:
                    self.vanished = True
                    self.close()
            except Exception as e:  # noqa: BLE001 - reported; the other faults and the wire go on
                self._internal_error(RuntimeError(f"fault {spec.kind.value} failed: {e}"))

    # -- control channel operations (thread-safe)
    def servo(self, key: int | str) -> VirtualServo:
        """A servo by present id (int) or joint name (str)."""
        names = getattr(self.world, "joint_names", ())
        for s in self.servos:
            if (isinstance(key, int) and s.id == key) or (isinstance(key, str) and names[s.joint] == key):
                return s
        raise KeyError(f"no servo {key!r} on the bus; ids: {[s.id for s in self.servos]}")

    def hand_commands(self) -> HandCommands:
        """The hand on the arm (the one ``--hand`` reads stdin for, or a new one)."""
        with self.lock:
            if self.hand is None:
                self.hand = HandCommands(self.world)
            return self.hand

    def truth(self) -> dict[str, Any]:
        """Physics truth of every joint (not what the servos report)."""
        snap = self.world.snapshot()
        with self.lock:
            ids = [s.id for s in self.servos]
            joints = [s.joint for s in self.servos]
        return {
            "t": float(snap.t), "joints": list(self.world.joint_names), "ids": ids, "servo_joint": joints,
            "q": snap.q.tolist(), "qd": snap.qd.tolist(), "goal": snap.goal.tolist(),
            "effort": snap.effort.tolist(), "torque_enabled": [bool(x) for x in snap.torque_enabled],
            "moving": [bool(x) for x in snap.moving], "errors": [sorted(e) for e in snap.errors],
            "temperature": snap.temperature.tolist(), "voltage": snap.voltage.tolist(),
            "external": snap.external.tolist(),
            "range": [[lo if math.isfinite(lo) else None, hi if math.isfinite(hi) else None]
                      for lo, hi in np.asarray(self.world.joint_range).tolist()],
        }

    def registers(self, key: int | str) -> dict[str, Any]:
        with self.lock:
            s = self.servo(key)
            s.refresh(self.world.snapshot())
            return {"id": s.id, "model": s.table.model_key, "baud": s.baud, "hex": bytes(s.mem).hex(),
                    "factory_zero": s.factory_zero, "mount_sign": s.mount_sign, "joint": s.joint}

    def power_cycle(self, keys: Sequence[int | str] | None = None) -> list[int]:
        with self.lock:
            targets = [self.servo(k) for k in keys] if keys else list(self.servos)
            for s in targets:
                self.world.reboot(s.joint)
                s.power_on()
            return [s.id for s in targets]

    def stats(self) -> dict[str, Any]:
        out = json.loads(json.dumps(self.counters))
        out.update(garbage_bytes=self.parser.garbage, crc_errors=self.parser.crc_errors,
                   stale_packets=self.parser.stale, faults_applied=dict(self.faults.applied),
                   vanished=self.vanished, usb_packets=None if self.adapter is None else self.adapter.packets)
        ws = getattr(self.world, "stats", None)
        if ws is not None:
            out["world"] = {"steps": ws.steps, "overruns": ws.overruns, "lag": ws.lag}
        return out


# ---------------------------------------------------------------------------- main
def build(arm: ArmEntry, world: Any, *, factory_zeros: str = "nominal", seed: int = 0,
          baud: int | None = None, servos: Sequence[str] | None = None,
          factory_new: Sequence[str] = ()) -> list[VirtualServo]:
    """The servos of an arm on ``world`` (joint i of the world = joint i of arm.toml)."""
    tables = [table(j.servo) for j in arm.joints]
    if factory_zeros == "random":
        zeros = random_zeros(np.asarray(world.joint_range), [t.ticks_per_turn for t in tables],
                             [t.position_max for t in tables], [j.travel_per_turn for j in arm.joints], seed)
    elif factory_zeros == "nominal":
        zeros = [(j.zero_ticks, j.direction) for j in arm.joints]
    else:
        raise ValueError(f"factory zeros must be 'nominal' or 'random', got {factory_zeros!r}")
    names = [j.name for j in arm.joints]
    for n in list(servos or []) + list(factory_new):
        if n not in names:
            raise ValueError(f"no joint {n!r} in {arm.name}; joints: {', '.join(names)}")
    out = []
    for i, (j, t, (zero, sign)) in enumerate(zip(arm.joints, tables, zeros)):
        if servos and j.name not in servos:
            continue
        new = j.name in factory_new
        sid = 1 if new else j.id
        rate = t.default_baud if new else (baud or arm.baud)
        out.append(VirtualServo(t, world, i, servo_id=sid, baud=rate, factory_zero=zero, mount_sign=sign,
                                travel_per_turn=j.travel_per_turn))
    return out


_HAND_HELP = """\
posing the limp arm by hand (--hand): type these where the bus runs, one per line, e.g. while
`armctl calibrate` waits for Enter in another terminal; each answers one line "hand: ..." once the arm
is there:
  zero                 hold the arm in its zero pose (every joint at 0)
  JOINT ANGLE ...      turn JOINT to ANGLE [deg; mm on a slide] and hold it, e.g. shoulder_pan 20
  sweep [JOINT ...]    from the zero pose, take each joint (default: every one) to both ends, one after
                       the other (folding the arm clear of the floor); then back to the pose held before
  where                the joints' angles now (the physics)
  let go               let go of the arm (it falls where torque is off)
The hand cannot overpower a servo whose torque is on."""


def _positive(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not (math.isfinite(v) and v > 0.0):
        raise argparse.ArgumentTypeError(f"must be a number > 0, got {text!r}")
    return v


def _latency_ms(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not (math.isfinite(v) and 0.0 <= v <= LATENCY_MS_MAX):
        raise argparse.ArgumentTypeError(f"must be a number of ms from 0 to {LATENCY_MS_MAX}, got {text!r}")
    return v


def _natural(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        v = -1
    if v < 0:
        raise argparse.ArgumentTypeError(f"must be a whole number >= 0, got {text!r}")
    return v


def main(argv: Sequence[str] | None = None, prog: str = "python -m armctl.sim.bus",
         parser_class: type[argparse.ArgumentParser] = argparse.ArgumentParser) -> int:
    """``python -m armctl.sim.bus``: serve an arm's virtual servo bus until Ctrl-C / SIGTERM; returns the exit code.

    The slave path of the pty is the first line on stdout. Exit codes: 0
    after a clean stop, 2 for a bad argument or arm file. ``parser_class``:
    the argument parser to use (``armctl sim-bus`` hands in its own, whose
    errors are one line).
    """
    ap = parser_class(prog=prog, description=__doc__.split("\n\n")[0], epilog=_HAND_HELP,
                      formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--arm", default="so101", help="arm name under models/, or a folder / arm.toml path")
    ap.add_argument("--speed", type=_positive, default=1.0, help="simulation real-time factor (> 0, default 1)")
    ap.add_argument("--factory-zeros", choices=("nominal", "random"), default="nominal",
                    help="raw ticks at q=0 and mount signs: arm.toml's (nominal) or random (needs calibration)")
    ap.add_argument("--seed", type=_natural, default=0,
                    help="seed (>= 0) for --factory-zeros random and the servos' answer times (--wire-timing)")
    ap.add_argument("--link", help="also make this symlink to the pty (a stable port name)")
    ap.add_argument("--wire-timing", action="store_true",
                    help="delay replies by the bytes' time on the wire (10 bits per byte at the baud rate)")
    ap.add_argument("--usb-latency-ms", type=_latency_ms, default=0.0, metavar="MS",
                    help="replies reach the host as through a USB-serial adapter whose FTDI latency timer is MS "
                         f"(FTDI chips come with {FTDI_DEFAULT_LATENCY_MS}; 1 when set low): held until the timer "
                         f"runs out or {USB_PACKET_DATA} bytes fill a USB packet (default 0: no adapter)")
    ap.add_argument("--goal-log", help="append every goal written on the wire to this JSON-lines file")
    ap.add_argument("--control", help="Unix socket path of the JSON-lines control channel")
    ap.add_argument("--fault", action="append", default=[], metavar="SPEC",
                    help="fault to inject, KIND[:key=value]..., e.g. silent:id=3:after=1.5 or drop:p=0.1 "
                         "(repeatable); kinds: " + "; ".join(f"{k.value} ({', '.join(KEYS[k])})" for k in FaultKind))
    ap.add_argument("--hand", action="store_true",
                    help="read hand commands on stdin to pose the limp arm (for `armctl calibrate`; see below)")
    ap.add_argument("--baud", type=int, help="baud rate of every servo [bit/s] (default: arm.toml's)")
    ap.add_argument("--servos", help="comma-separated joints whose servos are connected (default: all)")
    ap.add_argument("--factory-new", action="append", default=[], metavar="JOINT",
                    help="this joint's servo is fresh from the factory: id 1 at the model's default baud")
    ap.add_argument("--keyframe", help="initial pose (default: arm.toml's rest keyframe if the MJCF has it)")
    ap.add_argument("--scene", metavar="FILE",
                    help="add a scene's objects to the world: a shipped scene's name (e.g. cube) or an MJCF file")
    ap.add_argument("--exit-on-stdin-eof", action="store_true",
                    help="stop when stdin closes (a test harness that dies takes the bus with it)")
    args = ap.parse_args(argv)

    try:
        faults = [FaultSpec.parse(f) for f in args.fault]
        arm = load_arm(args.arm)
        scene = None if args.scene is None else scene_path(args.scene)
    except (ValueError, KeyError, OSError) as e:
        print(f"{prog}: {e.args[0] if isinstance(e, KeyError) else e}", file=sys.stderr)
        return 2
    protocol = "dynamixel" if arm.vendor is Vendor.DYNAMIXEL else "feetech"
    if args.baud is not None:
        for j in arm.joints:
            t = table(j.servo)
            if args.baud not in t.baud_rates.values():
                print(f"{prog}: {j.servo} cannot run at {args.baud} bit/s; valid: "
                      f"{sorted(t.baud_rates.values())}", file=sys.stderr)
                return 2

    from armctl.sim.world import World

    joints = [j.name for j in arm.joints]
    motors = [j.servo for j in arm.joints]
    keyframe = args.keyframe or arm.rest
    gear = [2.0 * math.pi / j.travel_per_turn for j in arm.joints]  # servo shaft rad per joint unit
    try:
        world = World(arm.mjcf, joints, motors, keyframe=keyframe, transmission=gear, scene=scene)
    except ValueError as e:
        if args.keyframe or "keyframe" not in str(e):
            print(f"{prog}: {e}", file=sys.stderr)
            return 2
        world = World(arm.mjcf, joints, motors, transmission=gear, scene=scene)  # no such keyframe: the default pose
    try:
        servos = build(arm, world, factory_zeros=args.factory_zeros, seed=args.seed, baud=args.baud,
                       servos=[s for s in (args.servos or "").split(",") if s] or None,
                       factory_new=args.factory_new)
    except ValueError as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return 2

    engine = FaultEngine()
    for f in faults:
        engine.install(f)
    try:
        goal_log = GoalLog(args.goal_log)
    except OSError as e:
        print(f"{prog}: cannot open the goal log {args.goal_log}: {e.strerror or e}", file=sys.stderr)
        return 2
    hand = HandCommands(world) if args.hand else None
    bus = BusServer(world, servos, protocol, wire_timing=args.wire_timing, goal_log=goal_log,
                    faults=engine, link=args.link, hand=hand, usb_latency=1e-3 * args.usb_latency_ms, seed=args.seed)
    done = threading.Event()
    control: ControlServer | None = None
    try:
        control = ControlServer(args.control, bus, done.set) if args.control else None
        path = bus.open()
    except OSError as e:
        print(f"{prog}: cannot open the control socket or the pty: {e}", file=sys.stderr)
        if control is not None:
            control.close()
        return 2
    sys.setswitchinterval(0.0005)  # the wire thread answers within ~1 ms while physics runs
    world.start(args.speed)
    if control is not None:
        control.start()
    server = threading.Thread(target=bus.serve_forever, name="sim-bus-wire", daemon=True)
    server.start()

    def _signal(signum: int, frame: Any) -> None:
        done.set()

    signal.signal(signal.SIGTERM, _signal)
    signal.signal(signal.SIGINT, _signal)
    if args.exit_on_stdin_eof or hand is not None:
        def _watch_stdin() -> None:
            # os.read on the raw fd: a daemon thread blocked in sys.stdin would abort interpreter shutdown
            pending = b""
            try:
                while chunk := os.read(0, 4096):
                    if hand is None:
                        continue
                    pending += chunk
                    while b"\n" in pending:
                        line, pending = pending.split(b"\n", 1)
                        if line.strip():
                            print(_hand_reply(hand, line.decode(errors="replace")), flush=True)
            except OSError:
                pass
            if args.exit_on_stdin_eof:
                done.set()

        threading.Thread(target=_watch_stdin, name="sim-bus-stdin", daemon=True).start()
    print(path, flush=True)
    ids = ", ".join(f"{s.id}" for s in servos)
    print(f"sim.bus: {arm.name} ({protocol} {arm.protocol}) on {path}"
          + (f" -> {args.link}" if args.link else "")
          + f"; servos {ids}; control {args.control or 'off'}"
          + (f"; USB latency timer {args.usb_latency_ms:g} ms" if bus.adapter is not None else "")
          + ("; hand: type hand commands here (help lists them)" if hand is not None else ""), flush=True)
    try:
        while not done.wait(0.05):
            pass
    finally:
        bus.stop()
        server.join(timeout=2.0)
        if control is not None:
            control.close()
        world.stop()
        bus.close()
        goal_log.close()
    return 0


def _hand_reply(hand: HandCommands, line: str) -> str:
    """The one-line answer to a hand command typed on stdin (a bad command says what is valid)."""
    try:
        return hand.run(line)
    except ValueError as e:
        return f"hand: {e}"
    except Exception as e:  # noqa: BLE001 - the hand must not take the bus down
        return f"hand: failed: {type(e).__name__}: {e}"


if __name__ == "__main__":
    sys.exit(main())
