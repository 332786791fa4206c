"""BusServer: the pseudo-terminal and the virtual servos behind it, answering as a chain of real servos.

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
"""

from __future__ import annotations

import heapq
import itertools
import json
import math
import os
import random
import select
import sys
import threading
import time
import tty
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from armctl.sim import protocol_dxl, protocol_feetech
from armctl.sim.control import GoalLog
from armctl.sim.faults import FaultEngine, FaultKind
from armctl.sim.framing import Outcome
from armctl.sim.hand import HandCommands
from armctl.sim.servos import VirtualServo
from armctl.sim.wire import UsbAdapter, answer_time, port_baud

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
