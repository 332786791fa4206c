"""Dynamixel X-series driver (Protocol 2.0) over the official ``dynamixel_sdk``.

::

    with DynamixelBus("/dev/ttyUSB0", servos, baud=1_000_000) as bus:
        q = bus.read_positions()          # GroupSyncRead of Present Load/Current, Velocity, Position
        bus.torque(True)
        bus.write_goals(q)                # GroupSyncWrite of Goal Position

Connecting is a handshake: a broadcast ping inventories the bus (ids, model
numbers, and the same id answering twice), unicast pings confirm anything the
broadcast missed, and one HandshakeError lists every missing, duplicate or
wrong servo. Torque is never touched before the handshake passes; then, on
servos whose torque is off, Operating Mode is set to position (3) and,
optionally, Return Delay Time to 0; Profile Velocity/Acceleration come from
the per-joint limits when given.

SDK quirks guarded here (see also drivers/transactions.py):

- a CRC-valid status packet shorter than asked is returned by the SDK as
  COMM_SUCCESS with garbage data: every reply's LEN is checked against the
  request (``GroupSyncRead.rxPacket`` and ``getData`` are never used);
- ``GroupSyncRead`` drops each reply's error byte: replies are collected here,
  so bit 7 (alert) is seen, Hardware Error Status is read and a ServoFault
  names the servo and its error words ("overload", "overheating", ...);
- ``broadcastPing`` keeps one entry per id (a dict), hiding duplicates: the
  broadcast reply stream is parsed by the packet layer's scanner instead
  (:meth:`drivers.packets.PacketLayer.ping_frames`). Duplicate ids are detected
  when the same id replies twice (a bus or emulator that serialises both
  replies), or as corrupt frames when two servos answer at once (real wiring
  garbles both): an id with only corrupt replies is reported as a likely
  duplicate. Two identical servos whose replies coincide perfectly are not
  detectable by any master.
- the SDK's packet timer uses wall-clock time: the port handler here uses the
  monotonic clock;
- a reply that comes late, during a later request, looks valid: the state
  block includes Realtime Tick (120), the servo's own millisecond clock. A
  reply older than the last one used is refused (and retried), and so is one
  made before the request it arrives in was sent, judged against each
  servo's clock as the replies so far place it (``_ServoClock``): a late
  reply whose servo's fresh replies were all lost meanwhile is newer than
  the last one used, yet old. Old positions are never handed on.

Bus Watchdog (e-Manual "Bus Watchdog(98)"): while goals stream (each goal
write within half of ``WATCHDOG_MS`` of the last; torque-on's goal = present
does not count) the servos' watchdog is armed, so a host that dies mid-move (SIGKILL, a crash, a pulled cable)
leaves them stopped where they are ``WATCHDOG_MS`` later instead of driving
on to the last goal. Every packet feeds it. A goal written on its own (the
first, or one after a pause) disarms it first, so a single goal followed by
waiting is always carried out; so does closing the bus (a normal exit holds
as its exit policy says). A stream that just stops lets it trip where the
servos already rest; writing 0 (the disarm) clears that too. At connect a
watchdog error left by a killed run is cleared, each such servo's goal set
to where it stands first, so nothing resumes an old goal.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from typing import Unpack

import dynamixel_sdk as dxl
import numpy as np

from armctl.drivers.base import ServoSpec
from armctl.models.errors import ArmError, CommError, PortError
from armctl.drivers.handshake import Discovery, ask_each, identify, ping_notes
from armctl.drivers.packets import ALERT_BIT, DXL_PING_SLOT_MS, INST_PING, INST_REBOOT, DynamixelPackets, Reply
from armctl.drivers.serialbus import SerialOptions, SerialServoBus
from armctl.drivers.serialport import open_port_handler
from armctl.drivers.tables import Reg, ServoModel, field_of

TICK_WRAP = 32768  # Realtime Tick counts milliseconds modulo this
# How fast a servo's clock may run apart from the host's [s/s]: an assumption, generous for a crystal or a
# trimmed RC oscillator (ROBOTIS does not state Realtime Tick's accuracy).
CLOCK_DRIFT = 0.02
STALE_MARGIN_MS = 3.0  # a reply counts as made before its request only by more than this [ms] (tick rounding)
CLOCK_RESTART_MS = 1000.0  # a reply this much out of line with the servo's clock means it restarted [ms]
WATCHDOG_MS = 100  # Bus Watchdog while goals stream [ms]: a dead host leaves the servos stopped after this
WATCHDOG_UNIT_MS = 20  # one Bus Watchdog count [ms]
WATCHDOG_TRIPPED = -1  # Bus Watchdog reads this once it has stopped the servo
CURRENT_BASED_POSITION = 5  # Operating Mode(11): position control with Goal Current bounding the current
# [s] goal writes closer than this are a stream; a longer gap disarms first (clearing a trip it may have caused).
# Half the watchdog time: the other half is margin for a packet the servo takes in late (a busy virtual bus).
STREAM_GAP_S = 0.5e-3 * WATCHDOG_MS



class DynamixelBus(SerialServoBus):
    """Protocol 2.0 X-series servos (XL330-M288, XL430-W250, XM430-W350, ...) on one port.

    port: serial device (``/dev/ttyUSB0``, ``/dev/serial/by-id/...``, or a
    virtual bus pty); servos: the joints in bus order; baud [bit/s];
    max_velocity [rad/s] / max_acceleration [rad/s^2], shape (n,): written as
    Profile Velocity/Acceleration (None leaves the servos' profile alone);
    return_delay_zero: set Return Delay Time to 0 (EEPROM, torque off only);
    reboot_timeout [s]: how long a rebooted servo may take to answer again.
    """

    vendor = "dynamixel"
    packets = DynamixelPackets
    full_status_level = 2

    def __init__(
        self,
        port: str,
        servos: Sequence[ServoSpec],
        *,
        baud: int = 1_000_000,
        reboot_timeout: float = 3.0,
        **options: Unpack[SerialOptions],
    ) -> None:
        super().__init__(port, servos, baud=baud, **options)
        self.reboot_timeout = reboot_timeout
        self._ticks: dict[int, tuple[int, float]] = {}  # id -> (Realtime Tick [ms], monotonic time) last used
        self._clocks: dict[int, _ServoClock] = {}
        self._watchdog_armed = False
        self._last_goal = -1e9  # monotonic time [s] of the last goal write
        self._torque_goals = False

    def _extra_state_regs(self) -> list[Reg]:
        return [*super()._extra_state_regs(), Reg.REALTIME_TICK]

    def _fresh_replies(self, replies: Mapping[int, Reply], start: int) -> tuple[dict[int, Reply], CommError | None]:
        """Realtime Tick (ms, mod 32768) of a state reply must not be older than the last one used, nor,
        by the servo's clock, older than the request it arrived in.

        A reply that arrives late, during a later request, carries the tick of
        when it was made: it is refused here even when it looks valid in every
        other way (the fresh reply of that request being lost as well).
        """
        now = time.monotonic()
        fresh: dict[int, Reply] = {}
        error: CommError | None = None
        ticks = {}
        for s, m in zip(self.servos, self.models):
            rep = replies.get(s.id)
            if rep is None:
                continue
            tick = field_of(m, Reg.REALTIME_TICK, start, rep.params)
            last = self._ticks.get(s.id)
            if last is not None and now - last[1] < 10.0 and 0 < (last[0] - tick) % TICK_WRAP < TICK_WRAP // 2:
                error = error or CommError(
                    f"servo {s.id} sent state {(last[0] - tick) % TICK_WRAP} ms older than the last reply "
                    "(a late reply to an earlier request)",
                    servo_id=s.id,
                )
                continue
            clock = self._clocks.setdefault(s.id, _ServoClock())
            early = clock.made_before(tick, self._sent_at, now)
            if early is not None:
                error = error or CommError(
                    f"servo {s.id} sent state made {early:.0f} ms before it was asked for "
                    "(a late reply to an earlier request)",
                    servo_id=s.id,
                )
                continue
            ticks[s.id] = (tick, now)
            fresh[s.id] = rep
        self._ticks.update(ticks)
        return fresh, error

    def _newer(self, a: Reply, b: Reply, start: int) -> Reply | None:
        model = self._model_of(a.id)
        ta, tb = (field_of(model, Reg.REALTIME_TICK, start, r.params) for r in (a, b))
        return b if 0 < (tb - ta) % TICK_WRAP < TICK_WRAP // 2 else a

    # ----------------------------------------------------------- packet layer
    def _open_port(self) -> None:
        self._ticks.clear()
        self._clocks.clear()
        port = open_port_handler(dxl.PortHandler, self.port, self.baud)
        self._wire = DynamixelPackets(port, DynamixelPackets.packet_handler())

    def _hardware_errors(self, reply: Reply, model: ServoModel) -> tuple[str, ...]:
        if not reply.error & ALERT_BIT:
            return ()
        bits = self.read_register(reply.id, Reg.HARDWARE_ERROR)
        return model.decode_errors(bits) or (f"hardware alert (Hardware Error Status {bits:#04x})",)

    # ----------------------------------------------------------- discovery
    def _ping(self, servo_id: int) -> tuple[list[int], bool]:
        """Unicast ping: model numbers that answered (two = duplicate) and whether extra bytes were garbled."""
        return identify(self, servo_id, INST_PING, [], 3, lambda p: p[0] | (p[1] << 8))

    def _broadcast_ping(self) -> tuple[dict[int, list[int]], int]:
        """Every status packet answering a broadcast ping: id -> model numbers, and the corrupt frame count.
        Listening ends once every configured id has answered and the line has been quiet a little."""
        wire = self._wire
        wanted = set(self.ids)

        def pings(buf: bytes) -> list[tuple[int, int]]:
            return [(sid, mf[0]) for sid, p in wire.ping_frames(buf)[0] if (mf := wire.ping_model(p)) is not None]

        with self._io("ping"):
            window = (DXL_PING_SLOT_MS * (max(wanted) + 2) + 2 * 16.0 + 2.0) / 1000.0
            buf = wire.broadcast_ping(window, 2 * self.duplicate_window_s, lambda b: wanted <= {i for i, _ in pings(b)})
        found: dict[int, list[int]] = {}
        for sid, model in pings(buf):
            found.setdefault(sid, []).append(model)
        return found, wire.ping_frames(buf)[1]

    def _discover(self) -> Discovery:
        try:
            found, corrupt = self._broadcast_ping()
        except CommError:
            found, corrupt = {}, 0
        asked, bad = ask_each(self, [i for i in self.ids if i not in found], self._ping)  # what the broadcast missed
        found.update(asked)
        return Discovery({k: tuple(v) for k, v in found.items()}, frozenset(bad), ping_notes(corrupt))

    # ----------------------------------------------------------- current limit (grippers)
    holding_modes = frozenset({CURRENT_BASED_POSITION})

    def _set_current_limit(self, i: int, fraction: float) -> bool:
        """Current-based position mode (e-Manual "Operating Mode(11)" = 5) with Goal Current(102) at
        ``fraction`` of the stall current: the servo goes on taking goal positions, its torque bounded.
        Operating Mode is EEPROM, so the servo's torque is off for the write (goal = present first)."""
        s, m = self.servos[i], self.models[i]
        if not m.has(Reg.GOAL_CURRENT) or m.load_unit is None:
            return False
        if self.read_register(s.id, Reg.OPERATING_MODE) != CURRENT_BASED_POSITION:
            was_on = bool(self.read_register(s.id, Reg.TORQUE_ENABLE))
            if was_on:
                self.write_register(s.id, Reg.TORQUE_ENABLE, 0)
            self._write_eeprom(s.id, Reg.OPERATING_MODE, CURRENT_BASED_POSITION)
            if was_on:
                present = self.read_register(s.id, Reg.PRESENT_POSITION)
                self.write_register(s.id, Reg.GOAL_POSITION, present)
                self.write_register(s.id, Reg.TORQUE_ENABLE, 1)
        self.write_register(s.id, Reg.GOAL_CURRENT, round(fraction / m.load_unit))
        return True

    # ----------------------------------------------------------- bus watchdog
    def torque(self, enabled: bool) -> None:
        # Torque on writes goal = present first: that is no goal of a stream (a move's first goal follows at once).
        self._torque_goals = True
        try:
            super().torque(enabled)
        finally:
            self._torque_goals = False

    def _write_goals(self, q: np.ndarray) -> None:
        if not self._torque_goals:
            now = time.monotonic()
            streaming = now - self._last_goal < STREAM_GAP_S
            self._last_goal = now
            if streaming != self._watchdog_armed:
                self._set_watchdog(WATCHDOG_MS // WATCHDOG_UNIT_MS if streaming else 0)
        super()._write_goals(q)

    def _watchdog_values(self, value: int) -> dict[int, int]:
        return {s.id: value for s, m in zip(self.servos, self.models) if m.has(Reg.BUS_WATCHDOG)}

    def _set_watchdog(self, value: int) -> None:
        """Bus Watchdog of every servo: 0 disarms (and clears a trip: e-Manual, only 0 does), 1..127 arm [20 ms]."""
        values = self._watchdog_values(value)
        if values:
            reg = next(m.reg(Reg.BUS_WATCHDOG) for m in self.models if m.has(Reg.BUS_WATCHDOG))
            self._sync_write(reg, values, "bus watchdog")
        self._watchdog_armed = value != 0

    def _watchdog_tripped(self, servo_id: int) -> bool:
        try:
            return self.read_register(servo_id, Reg.BUS_WATCHDOG) == WATCHDOG_TRIPPED
        except PortError:
            raise
        except CommError:
            return False  # firmware older than v38 has no Bus Watchdog (e-Manual): nothing can have tripped

    def _configure(self) -> None:
        super()._configure()
        self._watchdog_armed = False
        tripped = [s for s, m in zip(self.servos, self.models)
                   if m.has(Reg.BUS_WATCHDOG) and self._watchdog_tripped(s.id)]
        if tripped:
            # A run that died mid-move: the servo stopped where it stands; make that its goal before the clear
            # lets goals through, so that a later torque-on (which keeps held goals) cannot resume the old one.
            present = self._read_state().positions
            for s in tripped:
                self.write_register(s.id, Reg.BUS_WATCHDOG, 0)
                i = self.ids.index(s.id)
                q = float(np.clip(present[i], self.lower[i], self.upper[i]))
                self.write_register(s.id, Reg.GOAL_POSITION, s.calibration.rad_to_ticks(q))

    def _configure_ram(self, ids: Sequence[int]) -> None:
        self._watchdog_armed = False  # a reboot put Bus Watchdog back to 0: arm it again with the next goals
        super()._configure_ram(ids)

    def _end_stream(self) -> None:
        # A move that ended holds its last (trimmed) goal: a watchdog left armed would trip 100 ms later
        # and stop each servo where it stands, dropping a loaded joint by its sag.
        if self._watchdog_armed:
            self._set_watchdog(0)

    def _disconnect(self) -> None:
        if self._watchdog_armed and self._port is not None:
            try:
                self._set_watchdog(0)
            except (ArmError, OSError):
                pass  # the port is gone: nothing more can be said to the servos
            self._watchdog_armed = False
        super()._disconnect()

    # ----------------------------------------------------------- reboot
    def _reboot(self, ids: tuple[int, ...]) -> None:
        """Reboot ``ids`` and bring each back as it was: goal = present, torque on where it was on.

        A rebooted servo comes up with torque off and its RAM at defaults (Goal
        Position = present), and after its status packet it answers nothing for
        a while (about 0.4 s on XC330, ROBOTIS-GIT/emanual issue 1698): each is
        pinged until it answers again, within ``reboot_timeout``, else a
        CommError names it. A reboot whose status packet was lost may or may
        not have happened: once the servo answers, it is sent again if its
        hardware alert is still up.
        """
        for sid in ids:
            self._model_of(sid)  # ConfigError for an id that is not configured, before anything is sent
        torque_was = {sid: bool(self.read_register(sid, Reg.TORQUE_ENABLE)) for sid in ids}
        deadline = time.monotonic() + self.reboot_timeout
        pending = list(ids)
        for _ in range(max(1, self.retry_policy.attempts)):  # all restart at once, then each is waited for
            confirmed = {sid: self._send_reboot(sid) for sid in pending}
            alert = {sid: self._await_boot(sid, deadline) for sid in pending}
            pending = [sid for sid in pending if not confirmed[sid] and alert[sid]]
            if not pending:
                break
        self._configure_ram(ids)
        self._restore_torque([sid for sid in ids if torque_was[sid]])

    def _send_reboot(self, servo_id: int) -> bool:
        """Send Reboot once; True if its status packet came (False: it may have rebooted or not)."""
        self._ticks.pop(servo_id, None)  # the Realtime Tick restarts at boot
        self._clocks.pop(servo_id, None)
        self.stats.transactions += 1
        try:
            self._transact(servo_id, INST_REBOOT, [], 0, "reboot")
        except PortError:
            raise
        except CommError:
            self.stats.retries += 1
            return False
        return True

    def _await_boot(self, servo_id: int, deadline: float) -> bool:
        """Ping until the servo answers (CommError past ``deadline`` [monotonic s]); True if its alert bit is up."""
        while True:
            try:
                reply = self._transact(servo_id, INST_PING, [], 3, "ping")
                return bool(reply.error & ALERT_BIT)
            except PortError:
                raise
            except CommError as e:
                if time.monotonic() > deadline:
                    raise CommError(
                        f"servo {servo_id} ({self._joint_of(servo_id)}) did not answer within "
                        f"{self.reboot_timeout:.1f} s after its reboot; check its power and cable",
                        servo_id=servo_id,
                        register="reboot",
                    ) from e
                time.sleep(0.02)

    def _restore_torque(self, ids: Sequence[int]) -> None:
        """Torque back on for rebooted ``ids`` with goal = present (inside the limits), so no joint drops or jumps."""
        if not ids:
            return
        mask = np.array([s.id in ids for s in self.servos])
        present = self.lower.copy()
        for i, s in enumerate(self.servos):
            if mask[i]:
                present[i] = s.calibration.ticks_to_rad(self.read_register(s.id, Reg.PRESENT_POSITION))
        self._refuse_outside_limits(present, mask)
        for i, s in enumerate(self.servos):
            if mask[i]:
                goal = float(np.clip(present[i], self.lower[i], self.upper[i]))
                self.write_register(s.id, Reg.GOAL_POSITION, s.calibration.rad_to_ticks(goal))
                ack = self.write_register(s.id, Reg.TORQUE_ENABLE, 1)
                self._raise_faults({s.id: ack}, None)


def _wrapped_ms(ms: float) -> float:
    """A difference of Realtime Ticks [ms] into -TICK_WRAP/2 .. TICK_WRAP/2."""
    return (ms + TICK_WRAP / 2) % TICK_WRAP - TICK_WRAP / 2


class _ServoClock:
    """Where a servo's Realtime Tick stands against the host's monotonic clock, from its replies.

    ``offset`` [ms] is a lower bound of (tick - host ms) at the same instant: a reply is made before it
    is received, so each reply's (tick - host ms when received) is at most the true offset, and the
    largest seen is the tightest bound; it is let down by ``CLOCK_DRIFT`` over time, as the clocks may
    run apart. A reply made at or after the request was sent has tick >= sent + true offset >= sent +
    offset; one more than ``STALE_MARGIN_MS`` earlier than that was made for an earlier request.
    """

    def __init__(self) -> None:
        self.offset: float | None = None  # [ms] mod TICK_WRAP
        self.at = 0.0  # host monotonic time [s] of ``offset``

    def made_before(self, tick: int, sent: float, received: float) -> float | None:
        """[ms] by which the reply with ``tick`` was made before the request sent at ``sent`` [s] (host
        monotonic), if it clearly was; else None, taking the reply (received by ``received`` [s]) into
        the bound."""
        if self.offset is not None:
            offset = self.offset - CLOCK_DRIFT * 1000.0 * (received - self.at)
            early = _wrapped_ms(sent * 1000.0 + offset - tick)
            if STALE_MARGIN_MS < early < CLOCK_RESTART_MS:
                return early
            if abs(early) >= CLOCK_RESTART_MS:
                self.offset = None  # the servo restarted (a power cycle): its clock is placed anew
        bound = _wrapped_ms(tick - received * 1000.0)
        if self.offset is None:
            self.offset = bound % TICK_WRAP
        else:
            offset = self.offset - CLOCK_DRIFT * 1000.0 * (received - self.at)
            self.offset = (bound if _wrapped_ms(bound - offset) > 0 else offset) % TICK_WRAP
        self.at = received
        return None
