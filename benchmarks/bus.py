"""Control-loop benchmark: ``controller.loop.run`` over the virtual servo bus, against the wire limit.

A tick of the loop samples the trajectory, sync-reads the 6 servos' state,
checks tracking and sync-writes the 6 goals. Here that tick runs through the
real drivers (``DynamixelBus`` on the Koch, ``FeetechBus`` on the SO-101) to
``python -m armctl.sim.bus --wire-timing`` in its own process, at 1 Mbit/s with
Return Delay Time 0 and no USB latency timer (a pty has none). Reported:

- the achieved rate against the wire-limited rate computed from the packets
  the driver sends (10 bits per byte), checked against the bytes the bus counted;
- the client's CPU time per tick (``time.process_time``), the bus process's,
  and how busy the rest of the machine was meanwhile (other load, in cores);
- tick period p50 / p99 / max and the loop's overruns at 100, 200 and 500 Hz,
  and flat out (the loop never sleeps) for the maximum rate; flat out again
  through a modelled USB adapter (``--usb-latency-ms 1`` and ``16``: the
  FTDI latency timer set low, and as it comes);
- where a flat-out tick's time goes, each part measured on its own: the client
  (controller + SDK + driver) on an in-memory port that answers instantly, the
  pty alone (a bare responder process), the emulator (the driver's bytes
  replayed raw, blocking reads, wire timing off) and what ``--wire-timing``
  adds (the same with it on), and how late sim.bus answers against its own
  wire model (the bytes plus the servos' modelled answer times).

Usage::

    python benchmarks/bus.py                       # both vendors, 3 s per cell (about 1 min)
    python benchmarks/bus.py --vendor feetech --seconds 5 --json bus.json
    python benchmarks/bus.py --rates 100,200 --no-breakdown
    python benchmarks/bus.py --usb-latency-ms 16      # the adapter cells at 16 ms only ("" for none)

Run from the repository root (or anywhere: the script puts the repository
first on ``sys.path``). The numbers depend on the machine and its other load.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import math
import os
import platform
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any, Literal

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # run as a script: this checkout's benchmarks package
    sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402
import serial  # noqa: E402

from benchmarks.jsonfile import write_json  # noqa: E402
from armctl.controller.config import load_arm  # noqa: E402
from armctl.controller.loop import run  # noqa: E402
from armctl.controller.trajectory import JointLimits, JointTrajectory, plan_joint_move  # noqa: E402
from armctl.models.errors import ArmError  # noqa: E402
from armctl.drivers.serialbus import SerialServoBus  # noqa: E402
from armctl.drivers.serialport import latency_timer_ms  # noqa: E402
from armctl.drivers.tables import Reg  # noqa: E402
from armctl.sim.wire import MEAN_ANSWER_S  # noqa: E402
from benchmarks.bus_report import format_report, to_json, verdict  # noqa: E402
from armctl.sim.launch import BusHandle, start_bus  # noqa: E402
from armctl.sim.protocol_dxl import crc16  # noqa: E402

Vendor = Literal["dynamixel", "feetech"]
ARMS: dict[str, str] = {"dynamixel": "koch", "feetech": "so101"}  # vendor -> the arm benchmarked
BITS_PER_BYTE = 10  # start bit, 8 data bits, stop bit
MOVE = 0.15  # [rad] each joint travels per loop cell: slow, tracking never trips
CLK_TCK = os.sysconf("SC_CLK_TCK")


# --------------------------------------------------------------------------- the wire limit
@dataclass(frozen=True)
class PacketSizes:
    """Bytes of one tick: a sync write of ``write_data`` bytes per servo and a sync read of
    ``read_data`` bytes per servo, to ``servos`` servos."""

    vendor: Vendor
    servos: int
    write_data: int
    read_data: int
    sync_write: int
    read_request: int
    read_replies: int  # every reply of the sync read together
    fast_read: bool = False

    @property
    def total(self) -> int:
        return self.sync_write + self.read_request + self.read_replies

    def wire_time(self, baud: float) -> float:
        """Time [s] the tick's bytes hold the half-duplex line at ``baud`` [bit/s]."""
        return self.total * BITS_PER_BYTE / baud

    def wire_hz(self, baud: float) -> float:
        """The wire-limited tick rate [Hz]."""
        return 1.0 / self.wire_time(baud)


def packet_sizes(vendor: Vendor, servos: int, write_data: int, read_data: int, *, fast_read: bool = False) -> PacketSizes:
    """One tick's packets (Return Delay Time 0 adds no gaps). Dynamixel 2.0: sync read request 14+N,
    each reply 11+X (fast sync read: one reply 8+N(X+4)), sync write 14+N(1+X). Feetech: sync read
    request 8+N, each reply 6+X, sync write 8+N(1+X)."""
    n, xw, xr = servos, write_data, read_data
    if vendor == "dynamixel":
        replies = 8 + n * (xr + 4) if fast_read else n * (11 + xr)
        return PacketSizes(vendor, n, xw, xr, 14 + n * (1 + xw), 14 + n, replies, fast_read)
    if vendor == "feetech":
        if fast_read:
            raise ValueError("Feetech has no fast sync read")
        return PacketSizes(vendor, n, xw, xr, 8 + n * (1 + xw), 8 + n, n * (6 + xr))
    raise ValueError(f"vendor must be 'dynamixel' or 'feetech', got {vendor!r}")


def driver_packet_sizes(bus: SerialServoBus) -> PacketSizes:
    """Sizes for what this driver sends: its Goal Position register, and the state block read_state() reads."""
    _start, length = bus.state_block
    sizes = packet_sizes(bus.vendor, len(bus.servos), bus.goal_register.size, length)
    told = bus.packet_sizes()
    if (told["sync_write"], told["read_request"], told["read_replies"]) != \
            (sizes.sync_write, sizes.read_request, sizes.read_replies):
        raise RuntimeError(f"the driver's packet sizes {told} differ from the manuals' formulas {sizes}")
    return sizes


# --------------------------------------------------------------------------- CPU accounting
def _proc_cpu(pid: int | None) -> float:
    """User + system CPU [s] of process ``pid``, all threads."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / CLK_TCK
    except (OSError, IndexError, ValueError):
        return math.nan


def _machine_busy() -> float:
    """Busy CPU [s] of every core together since boot (/proc/stat)."""
    try:
        v = [int(x) for x in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
        return (v[0] + v[1] + v[2] + v[5] + v[6] + (v[7] if len(v) > 7 else 0)) / CLK_TCK
    except (OSError, IndexError, ValueError):
        return math.nan


class _Meter:
    """Wall time, client CPU, the peer process's CPU and everybody else's between start() and stop()."""

    def __init__(self, peer_pid: int | None) -> None:
        self.peer_pid = peer_pid
        self.wall = self.cpu = 0.0
        self.peer_cpu = self.other_cores = math.nan
        self._w: float | None = None

    def start(self) -> None:
        self._w, self._c = time.perf_counter(), time.process_time()
        self._m, self._p = _machine_busy(), _proc_cpu(self.peer_pid)

    def stop(self) -> None:
        if self._w is None:  # the cell failed before its first tick ended: nothing was measured
            return
        self.wall = time.perf_counter() - self._w
        self.cpu = time.process_time() - self._c
        self.peer_cpu = _proc_cpu(self.peer_pid) - self._p
        own = self.cpu + (self.peer_cpu if math.isfinite(self.peer_cpu) else 0.0)
        if self.wall > 0:
            self.other_cores = max(0.0, _machine_busy() - self._m - own) / self.wall


# --------------------------------------------------------------------------- cells
Mode = Literal["loop", "driver", "raw", "raw spin"]
Link = Literal["sim.bus", "memory", "bare pty"]


@dataclass
class Cell:
    """One measurement.

    mode: loop (controller.loop.run), driver (write_goals + read_state), raw (the driver's bytes over
    pyserial, blocking reads) or raw spin (the same, polling reads as the SDKs do); link: sim.bus (wire
    timing on or off), memory (an in-memory port answering at once) or bare pty (a responder process
    with canned replies); rate_hz None = flat out. Times [s]; peer CPU: the bus's (responder's) process.
    """

    vendor: Vendor
    mode: Mode
    link: Link
    wire_timing: bool | None
    rate_hz: float | None
    ticks: int = 0
    achieved_hz: float = math.nan
    period_mean: float = math.nan
    period_p50: float = math.nan
    period_p99: float = math.nan
    period_max: float = math.nan
    overruns: int | None = None
    cpu_per_tick: float = math.nan
    peer_cpu_per_tick: float = math.nan
    other_load_cores: float = math.nan
    ratio: float = math.nan  # achieved_hz / the wire-limited rate (over sim.bus only)
    retries: int = 0
    error: str | None = None
    usb_latency_ms: float | None = None  # the bus's modelled USB adapter latency timer (None: no adapter)

    def fill(self, stamps: Sequence[float], meter: _Meter, wire_hz: float) -> None:
        """Periods from tick boundaries ``stamps`` [s] (k + 1 for k ticks); CPU from ``meter`` over those k."""
        t = np.asarray(stamps, dtype=float)
        self.ticks = max(0, t.size - 1)
        if self.ticks:
            period = np.diff(t)
            self.period_mean = float(period.mean())
            self.achieved_hz = 1.0 / self.period_mean
            self.period_p50, self.period_p99 = (float(x) for x in np.percentile(period, [50, 99]))
            self.period_max = float(period.max())
            self.ratio = self.achieved_hz / wire_hz if self.link == "sim.bus" else math.nan
            self.cpu_per_tick = meter.cpu / self.ticks
            self.peer_cpu_per_tick = meter.peer_cpu / self.ticks
        self.other_load_cores = meter.other_cores

    @property
    def label(self) -> str:
        return (self.link + ("" if self.wire_timing is None else f", wire {'on' if self.wire_timing else 'off'}")
                + ("" if self.usb_latency_ms is None else f", USB {self.usb_latency_ms:g} ms"))


def _trajectory(q0: np.ndarray, limits: JointLimits, seconds: float) -> JointTrajectory:
    """A min-jerk joint move of MOVE [rad] per joint towards mid-range, slowed to last ``seconds``."""
    q0 = np.clip(q0, limits.lower, limits.upper)
    towards = np.where(q0 <= 0.5 * (limits.lower + limits.upper), 1.0, -1.0)
    q1 = np.clip(q0 + MOVE * towards, limits.lower + 0.01, limits.upper - 0.01)
    fastest = plan_joint_move(q0, q1, limits).duration
    return plan_joint_move(q0, q1, limits, speed=min(1.0, fastest / seconds) if fastest > 0 else 1.0)


def loop_cell(bus: SerialServoBus, limits: JointLimits, rate_hz: float | None, seconds: float, wire_hz: float,
              link: Link, wire_timing: bool | None, peer_pid: int | None) -> Cell:
    """controller.loop.run streaming a move of ``seconds`` at ``rate_hz`` (None: flat out, no sleep)."""
    cell = Cell(bus.vendor, "loop", link, wire_timing, rate_hz)
    meter = _Meter(peer_pid)
    traj = _trajectory(bus.read_positions(), limits, seconds)

    def on_tick(tick: Any) -> None:
        if tick.index == 0:  # the clocks start as the first tick ends: prepare()'s status read is no tick
            meter.start()

    flat = rate_hz is None
    retries0 = bus.stats.retries
    try:
        # status_every=None: no status polls inside a cell (each adds two sync reads); settle_timeout=0:
        # the cell ends with the trajectory. Flat out keeps the wire-limited period for the loop's
        # windows (as a loop set up for the wire would) but never sleeps.
        report = run(bus, traj, rate_hz=wire_hz if flat else rate_hz, settle_timeout=0.0, status_every=None,
                     on_cycle=on_tick, sleep=(lambda _dt: None) if flat else time.sleep)
    except ArmError as e:
        cell.error = f"{type(e).__name__}: {e}"
        report = getattr(e, "report", None)
    meter.stop()
    if report is not None and report.cycles:
        # history.times: when each tick woke; the meter ran over every tick after the first.
        cell.fill(report.history.times, meter, wire_hz)
        cell.ticks = report.cycles
        cell.overruns = None if flat else report.overruns
    cell.retries = bus.stats.retries - retries0
    return cell


def driver_cell(bus: SerialServoBus, seconds: float, wire_hz: float, link: Link, wire_timing: bool | None,
                peer_pid: int | None) -> Cell:
    """The tick's two transactions without the controller, flat out: write_goals(hold) + read_state()."""
    cell = Cell(bus.vendor, "driver", link, wire_timing, None)
    hold = np.clip(bus.read_positions(), bus.lower, bus.upper)
    stamps: list[float] = []
    meter = _Meter(peer_pid)
    retries0 = bus.stats.retries
    meter.start()
    end = time.perf_counter() + seconds
    try:
        while (now := time.perf_counter()) < end:
            stamps.append(now)
            bus.write_goals(hold)
            bus.read_state()
    except ArmError as e:
        cell.error = f"{type(e).__name__}: {e}"
    stamps.append(time.perf_counter())
    meter.stop()
    cell.fill(stamps, meter, wire_hz)
    cell.retries = bus.stats.retries - retries0
    return cell


def raw_cell(vendor: Vendor, port: str, baud: int, packets: Sequence[bytes], reply_len: int, seconds: float,
             wire_hz: float, link: Link, wire_timing: bool | None, peer_pid: int | None, *, spin: bool = False) -> Cell:
    """The driver's tick packets written as they are; the replies read with blocking pyserial reads, or
    (``spin``) polled with non-blocking reads in a tight loop, the way both SDKs wait for a reply."""
    cell = Cell(vendor, "raw spin" if spin else "raw", link, wire_timing, None)
    stamps: list[float] = []
    meter = _Meter(peer_pid)
    with serial.Serial(port, baud, timeout=0 if spin else 1.0, exclusive=True) as s:
        s.reset_input_buffer()
        meter.start()
        end = time.perf_counter() + seconds
        while (now := time.perf_counter()) < end:
            stamps.append(now)
            for p in packets:
                s.write(p)
            got = bytearray(s.read(reply_len))
            while spin and len(got) < reply_len and time.perf_counter() - now < 1.0:
                got += s.read(reply_len - len(got))
            if len(got) != reply_len:
                cell.error = f"short reply: {len(got)} of {reply_len} bytes"
                break
        stamps.append(time.perf_counter())
        meter.stop()
    cell.fill(stamps, meter, wire_hz)
    return cell


# A pty that answers each tick's request bytes with a canned reply at once: the floor of a round
# trip between two Python processes over a pty, with no servo emulation behind it.
_PTY_RESPONDER = r"""
import os, select, sys, tty
need, reply = int(sys.argv[1]), bytes.fromhex(sys.argv[2])
m, s = os.openpty()
tty.setraw(s)
print(os.ttyname(s), flush=True)
pending = 0
while True:
    ready, _, _ = select.select([m, 0], [], [])
    if 0 in ready and not os.read(0, 64):
        break
    if m in ready:
        pending += len(os.read(m, 65536))
        while pending >= need:
            pending -= need
            os.write(m, reply)
"""


@contextmanager
def pty_responder(request_len: int, reply: bytes) -> Iterator[tuple[str, int]]:
    """(port, pid) of a bare pty responder process; it ends when the block does."""
    proc = subprocess.Popen([sys.executable, "-c", _PTY_RESPONDER, str(request_len), reply.hex()],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        yield proc.stdout.readline().strip(), proc.pid  # type: ignore[union-attr]
    finally:
        proc.stdin.close()  # type: ignore[union-attr]
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


# --------------------------------------------------------------------------- the client's port
@contextmanager
def _recording(bus: SerialServoBus) -> Iterator[list[tuple[str, bytes]]]:
    """Every write and non-empty read of the driver's SDK port handler inside the block, in order."""
    port = bus._port  # noqa: SLF001 - observed only, restored afterwards
    log: list[tuple[str, bytes]] = []
    write, read = port.writePort, port.readPort

    def rec_write(packet: Any) -> Any:
        log.append(("w", bytes(packet)))
        return write(packet)

    def rec_read(length: int) -> Any:
        data = read(length)
        if data:
            log.append(("r", bytes(data)))
        return data

    port.writePort, port.readPort = rec_write, rec_read
    try:
        yield log
    finally:
        port.writePort, port.readPort = write, read


def _answers(log: Sequence[tuple[str, bytes]]) -> dict[bytes, bytes]:
    """Request bytes -> the reply bytes read after its last sending (until the next request)."""
    out: dict[bytes, bytes] = {}
    last: bytes | None = None
    for kind, data in log:
        if kind == "w":
            last = data
            out[last] = b""
        elif last is not None:
            out[last] += data
    return {k: v for k, v in out.items() if v}


class DynamixelTickStamp:
    """Brings a recorded Dynamixel state reply (Protocol 2.0 status packets whose parameters start at
    Realtime Tick) up to date: every servo's tick moves on by the host time since the recording [ms, mod
    32768], as the servo's clock would have, and each CRC is made anew.

    The Dynamixel driver refuses state made before it was asked for, or older than the last it used (a
    late reply to an earlier request): a recording played back unchanged reads as stale, and the drive
    would stop on it. The stamped reply is kept for the millisecond it is valid in (the tick's unit), so
    the memory cells, which time the client, pay the CRCs at most once a millisecond."""

    def __init__(self) -> None:
        self.recorded_at = time.monotonic()
        self._last: tuple[int, bytes, bytes] | None = None  # (elapsed ms, recorded reply, stamped reply)

    def __call__(self, reply: bytes) -> bytes:
        elapsed = int((time.monotonic() - self.recorded_at) * 1000.0)
        if self._last is not None and self._last[0] == elapsed and self._last[1] == reply:
            return self._last[2]
        out = bytearray(reply)
        at = 0
        while at + 11 <= len(out) and out[at:at + 4] == b"\xff\xff\xfd\x00":
            end = at + 7 + out[at + 5] + 256 * out[at + 6]  # the length counts instruction .. CRC
            tick = (int.from_bytes(out[at + 9:at + 11], "little") + elapsed) % 32768  # after id, length, 0x55, error
            out[at + 9:at + 11] = tick.to_bytes(2, "little")
            out[end - 2:end] = crc16(out[at:end - 2]).to_bytes(2, "little")
            at = end
        self._last = (elapsed, reply, bytes(out))
        return self._last[2]


class MemoryPort:
    """A stand-in for the driver's ``serial.Serial``: each known request is answered at once with the reply
    recorded for it on the real bus; anything else (goal writes) gets no answer. No I/O at all.
    ``refresh`` maps a request to a function that brings its recorded reply up to date as it is sent
    (``DynamixelTickStamp`` for the Dynamixel state read)."""

    def __init__(self, answers: dict[bytes, bytes],
                 refresh: dict[bytes, Callable[[bytes], bytes]] | None = None) -> None:
        self.answers = answers
        self.refresh = refresh or {}
        self.rx = bytearray()
        self.is_open = True

    def write(self, data: Any) -> int:
        b = bytes(data)
        reply = self.answers.get(b, b"")
        self.rx += self.refresh[b](reply) if b in self.refresh else reply
        return len(b)

    def read(self, size: int = 1) -> bytes:
        out = bytes(self.rx[:size])
        del self.rx[:size]
        return out

    @property
    def in_waiting(self) -> int:
        return len(self.rx)

    def reset_input_buffer(self) -> None:
        self.rx.clear()

    def reset_output_buffer(self) -> None:
        pass

    def flush(self) -> None:
        pass


@contextmanager
def memory_port(bus: SerialServoBus, answers: dict[bytes, bytes],
                refresh: dict[bytes, Callable[[bytes], bytes]] | None = None) -> Iterator[None]:
    """Swap the driver's serial port for a MemoryPort inside the block (the real one stays open)."""
    port = bus._port  # noqa: SLF001
    real, port.ser = port.ser, MemoryPort(answers, refresh)
    try:
        yield
    finally:
        port.ser = real


# --------------------------------------------------------------------------- one vendor
@dataclass
class VendorResult:
    """Everything measured on one vendor's arm."""

    vendor: Vendor
    arm: str
    baud: int
    sizes: PacketSizes
    counted_in_per_tick: float  # bytes the bus received per tick (sync write + read request)
    counted_out_per_tick: float  # bytes the bus sent per tick (the replies)
    sent_packets: list[int]  # sizes of the packets the driver wrote in one tick [bytes]
    return_delay: list[int]  # Return Delay Time read back from every servo [2 us units]
    latency_timer_ms: int | None  # the port's USB latency timer (None: a pty has none)
    bus_idle_cores: float  # CPU of the bus process with no traffic (its physics thread) [cores]
    wire_hz: float
    cells: list[Cell] = field(default_factory=list)
    breakdown: dict[str, float] = field(default_factory=dict)  # median time per flat-out tick [s] by part
    verdict: str = ""

    def cell(self, mode: Mode, link: Link, wire_timing: bool | None = None, rate_hz: float | None = None,
             usb_latency_ms: float | None = None) -> Cell | None:
        return next((c for c in self.cells if (c.mode, c.link, c.wire_timing, c.rate_hz, c.usb_latency_ms)
                     == (mode, link, wire_timing, rate_hz, usb_latency_ms)), None)


def _limits(arm: str) -> JointLimits:
    cfg = load_arm(arm)
    specs = cfg.servo_specs()
    return JointLimits([s.calibration.lower for s in specs], [s.calibration.upper for s in specs],
                       cfg.max_velocity, cfg.max_acceleration, cfg.joint_names)


def _open(vendor: Vendor, handle: BusHandle, baud: int) -> SerialServoBus:
    """The vendor's driver on the bus, asked to set Return Delay Time 0 (the driver's return_delay_zero)."""
    cfg = load_arm(ARMS[vendor])
    if vendor == "dynamixel":
        from armctl.drivers.dynamixel import DynamixelBus

        return DynamixelBus(handle.port, cfg.servo_specs(), baud=baud, return_delay_zero=True)
    from armctl.drivers.feetech import FeetechBus

    return FeetechBus(handle.port, cfg.servo_specs(), baud=baud, protocol=cfg.protocol, return_delay_zero=True)


def _probe(bus: SerialServoBus, handle: BusHandle, ticks: int = 50) -> tuple[float, float, list[bytes]]:
    """Bytes in / out per tick as the bus counted them over ``ticks`` of write_goals + read_state (again,
    up to 5 times, if the driver had to retry: a retry repeats a request), and the packets of one tick."""
    hold = np.clip(bus.read_positions(), bus.lower, bus.upper)

    def stream(n: int) -> None:
        for _ in range(n):
            bus.write_goals(hold)
            bus.read_state()

    # A stream of goals, not lone ones: the Dynamixel driver arms the servos' Bus Watchdog once goals come
    # close together (and disarms it for a lone goal), with a write of its own that is no tick's; the
    # warm-up ticks take those writes, then the count starts (10 ms later: the bus counts a reply just
    # after writing it; the watchdog gap is 50 ms).
    for _ in range(5):
        stream(3)
        time.sleep(0.01)
        c0, retries = handle.counters(), bus.stats.retries
        stream(ticks)
        time.sleep(0.01)
        c1 = handle.counters()
        if bus.stats.retries == retries:
            break
    with _recording(bus) as log:
        stream(1)
    packets = list(dict.fromkeys(d for k, d in log if k == "w"))  # a retried request once
    return (c1["bytes_in"] - c0["bytes_in"]) / ticks, (c1["bytes_out"] - c0["bytes_out"]) / ticks, packets


def _idle_cores(pid: int, seconds: float) -> float:
    c0 = _proc_cpu(pid)
    time.sleep(seconds)
    return (_proc_cpu(pid) - c0) / seconds


def run_vendor(vendor: Vendor, *, seconds: float = 3.0, rates: Sequence[float] = (100.0, 200.0, 500.0),
               flat_out: bool = True, breakdown: bool = True, baud: int = 1_000_000,
               log: Callable[[str], None] = lambda _s: None) -> VendorResult:
    """Every cell for one vendor's arm: the loop at ``rates`` and flat out with wire timing on, then
    (``breakdown``) the cells that split a flat-out tick into its parts."""
    arm = ARMS[vendor]
    limits = _limits(arm)
    with start_bus(arm, wire_timing=True, baud=baud) as handle:
        pid = handle.proc.pid
        with _open(vendor, handle, baud) as bus:
            bus.torque(True)
            sizes = driver_packet_sizes(bus)
            b_in, b_out, packets = _probe(bus, handle)
            r = VendorResult(vendor, arm, baud, sizes, b_in, b_out, [len(p) for p in packets],
                             [bus.read_register(i, Reg.RETURN_DELAY) for i in bus.ids], latency_timer_ms(handle.port),
                             _idle_cores(pid, min(1.0, seconds)), sizes.wire_hz(baud))
            for rate in [*rates] + ([None] if flat_out else []):
                log(f"{vendor}: loop {'flat out' if rate is None else f'at {rate:g} Hz'}, wire timing on")
                r.cells.append(loop_cell(bus, limits, rate, seconds, r.wire_hz, "sim.bus", True, pid))
            if breakdown:
                log(f"{vendor}: driver only, flat out, wire timing on")
                r.cells.append(driver_cell(bus, seconds, r.wire_hz, "sim.bus", True, pid))
        if breakdown:  # the driver has released the port
            for spin in (False, True):
                log(f"{vendor}: raw pyserial, {'polling' if spin else 'blocking'} reads, wire timing on")
                r.cells.append(raw_cell(vendor, handle.port, baud, packets, sizes.read_replies, seconds, r.wire_hz,
                                        "sim.bus", True, pid, spin=spin))
    if not breakdown:
        r.verdict = verdict(r)
        return r
    with start_bus(arm, wire_timing=False, baud=baud) as handle:
        pid = handle.proc.pid
        with _open(vendor, handle, baud) as bus:
            bus.torque(True)
            log(f"{vendor}: loop flat out, wire timing off")
            r.cells.append(loop_cell(bus, limits, None, seconds, r.wire_hz, "sim.bus", False, pid))
            # A servo that missed a reply in the cell above is suspect for a while, and the Feetech driver's
            # state reads then vary their length (drivers/feetech.py): record once that has passed, so the
            # recorded read is the one the memory cells will send.
            time.sleep(max(0.0, max(bus._suspects.values(), default=0.0) - time.monotonic()))  # noqa: SLF001
            with _recording(bus) as rec:  # the exchanges a loop cell makes, to answer them from memory
                bus.status()
                bus.held_goals()  # controller.loop reads them before its first goal
                bus.read_state()
            answers = _answers(rec)
            # the probe's state read, or (where a servo was suspect during the probe and the Feetech driver
            # asked for a longer block) the same read as recorded now
            state_read = packets[-1] if packets[-1] in answers else next(
                k for k in reversed(list(answers)) if len(k) == len(packets[-1]) and k[:5] == packets[-1][:5])
            reply = answers[state_read]
            refresh = {state_read: DynamixelTickStamp()} if vendor == "dynamixel" else None
            with memory_port(bus, answers, refresh):
                log(f"{vendor}: driver only and loop, flat out, on an in-memory port")
                r.cells.append(driver_cell(bus, seconds, r.wire_hz, "memory", None, None))
                r.cells.append(loop_cell(bus, limits, None, seconds, r.wire_hz, "memory", None, None))
        log(f"{vendor}: raw pyserial, wire timing off")
        r.cells.append(raw_cell(vendor, handle.port, baud, packets, sizes.read_replies, seconds, r.wire_hz,
                                "sim.bus", False, pid))
    log(f"{vendor}: raw pyserial against a bare pty responder")
    with pty_responder(sum(map(len, packets)), reply) as (port, pty_pid):
        r.cells.append(raw_cell(vendor, port, baud, packets, len(reply), seconds, r.wire_hz, "bare pty", None,
                                pty_pid))
    _explain(r)
    return r


def latency_cells(r: VendorResult, latencies_ms: Sequence[float], *, seconds: float,
                  log: Callable[[str], None] = lambda _s: None) -> None:
    """The loop flat out over ``armctl sim-bus --wire-timing --usb-latency-ms MS`` for each MS, added to
    ``r.cells`` (the driver measures the latency at open and allows for it, as on a real adapter)."""
    limits = _limits(r.arm)
    for ms in latencies_ms:
        log(f"{r.vendor}: loop flat out, wire timing on, USB latency timer {ms:g} ms")
        with start_bus(r.arm, wire_timing=True, baud=r.baud, extra_args=["--usb-latency-ms", f"{ms:g}"]) as handle:
            with _open(r.vendor, handle, r.baud) as bus:
                bus.torque(True)
                cell = loop_cell(bus, limits, None, seconds, r.wire_hz, "sim.bus", True, handle.proc.pid)
        cell.usb_latency_ms = ms
        r.cells.append(cell)


def _explain(r: VendorResult) -> None:
    """Split a flat-out tick into parts from the cells' median periods (medians resist load spikes)."""
    def p50(mode: Mode, link: Link, wire: bool | None = None) -> float:
        c = r.cell(mode, link, wire)
        return c.period_p50 if c is not None and not c.error else math.nan

    b = {
        "wire_formula": r.sizes.wire_time(r.baud),
        "controller": p50("loop", "memory") - p50("driver", "memory"),
        "sdk_driver": p50("driver", "memory"),
        "pty": p50("raw", "bare pty"),
        "emulator": p50("raw", "sim.bus", False) - p50("raw", "bare pty"),
        "wire_added": p50("raw", "sim.bus", True) - p50("raw", "sim.bus", False),
        "spin": p50("raw spin", "sim.bus", True) - p50("raw", "sim.bus", True),
        "measured": p50("loop", "sim.bus", True),
    }
    b["sum"] = sum(b[k] for k in ("controller", "sdk_driver", "pty", "emulator", "wire_added", "spin"))
    b["rest"] = b["measured"] - b["sum"]
    # sim.bus against its own wire model: the bytes plus every reply's modelled servo answer time (mean)
    b["answer_model"] = r.sizes.servos * MEAN_ANSWER_S
    b["late"] = p50("raw", "sim.bus", True) - b["wire_formula"] - b["answer_model"] - b["pty"]
    r.breakdown = b
    r.verdict = verdict(r)


# --------------------------------------------------------------------------- the machine
def machine_info() -> dict[str, Any]:
    """CPU, cores, load average, Python and library versions, date and commit."""
    cpu = platform.processor() or platform.machine()
    try:
        cpu = next(line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                   if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    versions = {}
    for dist in ("numpy", "mujoco", "dynamixel-sdk", "feetech-servo-sdk", "pyserial"):
        try:
            versions[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            versions[dist] = "not installed"
    try:
        git = ["git", "-C", str(REPO)]
        commit = subprocess.run([*git, "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                timeout=5).stdout.strip() or "unknown"
        if subprocess.run([*git, "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True,
                          timeout=5).stdout.strip():
            commit += " + uncommitted changes"
    except (OSError, subprocess.SubprocessError):
        commit = "unknown"
    return {"cpu": cpu, "cores": os.cpu_count(), "load_average": list(os.getloadavg()),
            "python": platform.python_version(), "platform": platform.platform(), "versions": versions,
            "commit": commit, "date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--vendor", choices=("dynamixel", "feetech", "both"), default="both",
                   help="dynamixel (Koch, Protocol 2.0), feetech (SO-101, STS) or both (default)")
    p.add_argument("--seconds", type=float, default=3.0, help="length of each cell [s] (default 3)")
    p.add_argument("--rates", default="100,200,500", help="loop rates [Hz], comma list (default 100,200,500)")
    p.add_argument("--no-flat-out", action="store_true", help="skip the flat-out loop cell")
    p.add_argument("--no-breakdown", action="store_true",
                   help="only the loop cells (no driver, raw, memory or bare-pty cells, no breakdown)")
    p.add_argument("--baud", type=int, default=1_000_000, help="bus and servo baud rate [bit/s] (default 1000000)")
    p.add_argument("--usb-latency-ms", default="1,16",
                   help="USB adapter latency timers [ms] for the extra flat-out cells, comma list (default 1,16; '' none)")
    p.add_argument("--json", type=Path, help="also write every result to this JSON file")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        rates = [float(x) for x in args.rates.split(",") if x.strip()]
        latencies = [float(x) for x in args.usb_latency_ms.split(",") if x.strip()]
    except ValueError:
        rates = latencies = [-1.0]
    if not args.seconds > 0 or any(not x > 0 for x in rates + latencies):
        print("bus benchmark: --seconds and every --rates and --usb-latency-ms value must be positive numbers",
              file=sys.stderr)
        return 2
    vendors: list[Vendor] = ["dynamixel", "feetech"] if args.vendor == "both" else [args.vendor]
    machine = machine_info()

    def log(s: str) -> None:
        print(f"  .. {s}", file=sys.stderr, flush=True)

    results = [run_vendor(v, seconds=args.seconds, rates=rates, flat_out=not args.no_flat_out,
                          breakdown=not args.no_breakdown, baud=args.baud, log=log) for v in vendors]
    for r in results:
        latency_cells(r, latencies, seconds=args.seconds, log=log)
    machine["load_average_end"] = list(os.getloadavg())
    print(format_report(machine, results, args.seconds), flush=True)
    if args.json:
        write_json(args.json, to_json(machine, results, args.seconds))
    return 0


if __name__ == "__main__":
    sys.exit(main())
