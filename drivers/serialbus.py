"""The SI bus of the SDK-backed drivers (Dynamixel and Feetech): what the controller sees of a serial bus.

Positions [rad], velocities [rad/s], loads and servo status, decoded from the
registers that :class:`drivers.transactions.SerialTransactions` reads and
writes (replies matched, validated, retried there). Here:

- the state block, sampled in sync reads within a control tick's budget
  (``sample``; a lost reply costs only its own servo);
- hardware errors raised as one ServoFault naming every servo and its error
  words, each confirmed by a second read of the error register first
  (``_confirm_faults``: a corrupt reply can pass a one-byte checksum);
- torque on and off (off goes to every servo at once, then is confirmed),
  held goals, status, and the rest pose of the exit policy
  (:func:`drivers.motion.glide_to`).

Connecting (handshake, configuration) is :mod:`drivers.handshake`; vendor
subclasses provide discovery, hardware-error decoding and reboot.
"""

from __future__ import annotations

import abc
import functools
import math
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import ClassVar, Unpack

import numpy as np
from numpy.typing import ArrayLike

from armctl.drivers.base import BusOptions, JointState, Sample, ServoSpec, ServoStatus
from armctl.models.errors import CommError, ConfigError, PortError, ServoFault
from armctl.drivers.handshake import Discovery, configure, configure_ram, handshake, measure_latency_ms
from armctl.drivers.motion import glide_to, per_joint
from armctl.drivers.packets import Reply
from armctl.drivers.serialport import USB_SERIAL_SYSFS, latency_timer_ms, latency_warning
from armctl.drivers.tables import Reg, Register, ServoModel, field_of
from armctl.drivers.transactions import SerialTransactions

FIRST_PASS_SHARE = 0.6  # of a control tick's read budget, the longest its first sync read waits for replies


class SerialOptions(BusOptions, total=False):
    """The keyword options of :class:`SerialServoBus` (``**options: Unpack[SerialOptions]`` in the vendors')."""

    max_velocity: ArrayLike | None
    max_acceleration: ArrayLike | None
    return_delay_zero: bool
    sysfs: Path


class SerialServoBus(SerialTransactions):
    """Common behaviour of the SDK-backed drivers (see the module docstring)."""

    full_status_level: ClassVar[int]  # Status Return Level at which every instruction is answered
    # Operating Modes besides position_mode a servo may keep while its torque is on (a gripper holding in
    # current-based position mode): they take goal positions too
    holding_modes: ClassVar[frozenset[int]] = frozenset()

    def __init__(
        self,
        port: str,
        servos: Sequence[ServoSpec],
        *,
        baud: int,
        max_velocity: ArrayLike | None = None,
        max_acceleration: ArrayLike | None = None,
        return_delay_zero: bool = False,
        sysfs: Path = USB_SERIAL_SYSFS,
        **options: Unpack[BusOptions],
    ) -> None:
        super().__init__(port, servos, baud=baud, **options)
        ids = [s.id for s in self.servos]
        dup = sorted({i for i in ids if ids.count(i) > 1})
        if dup:
            raise ConfigError(f"servo ids must be unique; {', '.join(map(str, dup))} configured more than once")
        for s, m in zip(self.servos, self.models):
            if not 0 <= s.id <= 252:
                raise ConfigError(f"joint {s.joint!r}: servo id {s.id} is outside 0..252")
            if s.calibration.ticks_per_turn != m.ticks_per_turn:
                raise ConfigError(
                    f"joint {s.joint!r}: calibration has {s.calibration.ticks_per_turn} ticks/turn but a "
                    f"{m.key} has {m.ticks_per_turn}; fix the calibration"
                )
        goal = {m.reg(Reg.GOAL_POSITION) for m in self.models}
        if len(goal) != 1:
            raise ConfigError("all servos on one bus must share the Goal Position register (mixed series?)")
        self._goal_reg: Register = goal.pop()
        self.max_velocity = per_joint(max_velocity, len(self.servos), "max_velocity")
        self.max_acceleration = per_joint(max_acceleration, len(self.servos), "max_acceleration")
        self.return_delay_zero = return_delay_zero
        self.sysfs = Path(sysfs)
        self.warnings: list[str] = []
        self.latency_warning: str | None = None
        self._direction = np.array([s.calibration.direction for s in self.servos], dtype=float)
        self._state_block = self._span([Reg.PRESENT_POSITION, Reg.PRESENT_VELOCITY, *self._extra_state_regs()])

    @property
    def state_block(self) -> tuple[int, int]:
        """(start address, length) [bytes] of the block ``read_state()`` sync-reads from every servo."""
        return self._state_block

    @property
    def goal_register(self) -> Register:
        """The Goal Position register ``write_goals()`` sync-writes (address, size [bytes])."""
        return self._goal_reg

    def packet_sizes(self) -> dict[str, int]:
        """Bytes one control tick puts on the wire [bytes]: ``sync_write`` (the goals), ``read_request``
        (the state's sync read) and ``read_replies`` (every servo's reply together)."""
        n, (_, length) = len(self.servos), self._state_block
        return {
            "sync_write": self.packets.sync_packet_bytes + n * (1 + self._goal_reg.size),
            "read_request": self.packets.sync_packet_bytes + n,
            "read_replies": n * self.packets.status_reply_bytes(length),
        }

    def _extra_state_regs(self) -> list[Reg]:
        """Registers read with the state besides position and velocity (loads; Feetech: status)."""
        return list(dict.fromkeys(m.load_reg for m in self.models if m.load_reg is not None))

    def _span(self, regs: Sequence[Reg]) -> tuple[int, int]:
        """(start, length) of the smallest block covering ``regs`` on every model on this bus."""
        lo, hi = math.inf, -math.inf
        for m in self.models:
            for r in regs:
                if m.has(r):
                    reg = m.reg(r)
                    lo, hi = min(lo, reg.address), max(hi, reg.address + reg.size)
        return int(lo), int(hi - lo)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.port!r}, {len(self.servos)} servos, baud={self.baud})"

    @abc.abstractmethod
    def _hardware_errors(self, reply: Reply, model: ServoModel) -> tuple[str, ...]:
        """Hardware error words signalled by a reply's status byte (may read registers)."""

    @abc.abstractmethod
    def _discover(self) -> Discovery: ...

    @abc.abstractmethod
    def _reboot(self, ids: tuple[int, ...]) -> None: ...

    # ----------------------------------------------------------- sampling
    def _sample(self, budget: float) -> Sample:
        """Sync reads of the state block within ``budget``: the first asks every servo, each further pass
        (up to the retry policy's attempts) only those still missing; every servo whose reply came valid is
        fresh. Nothing is raised for a missing servo: the caller bounds how long it may go without."""
        start = self._state_block[0]
        outer = self._deadline
        end = time.monotonic() + max(budget, self._reply_floor_s())
        end = end if outer is None else min(outer, end)
        got: dict[int, Reply] = {}
        error: CommError | None = None
        passes = 0
        try:
            for _ in range(max(1, self.retry_policy.attempts)):  # a pass asks only the servos still missing
                ids = [i for i in self.ids if i not in got]
                now = time.monotonic()
                if not ids or (passes and now >= end):  # one pass even after a stall of this process
                    break
                # The first pass leaves part of the budget to ask again for what it lost: a lost last reply
                # would otherwise hold the whole budget up, and that servo would miss the tick.
                first = FIRST_PASS_SHARE * (end - now) if passes == 0 else end - now
                span, length = self._state_span()
                self._deadline = now + max(first, self._reply_floor_s((length - self._state_block[1]) * len(ids)))
                passes += 1
                self.stats.transactions += 1
                try:
                    with self._io("present position"):
                        self._sync_read_tx(span, length, ids)
                        replies, failed = self._collect_partial(
                            {i: length for i in ids},
                            "present position",
                            newer=lambda a, b, s=span: self._newer(a, b, s),
                        )
                except PortError:
                    raise
                except CommError as e:  # the request itself failed
                    replies, failed = {}, e
                replies, stale = self._fresh_replies(replies, span)
                replies = self._to_block(replies, span)
                self._note_pass_time(time.monotonic() - self._sent_at, len(replies), len(ids))
                got.update(replies)
                error = error or failed or stale
        finally:
            self._deadline = outer
        complete = len(got) == len(self.ids)
        self.stats.retries += max(0, passes - 1) + (0 if complete else 1)  # incomplete: the next tick reads again
        if complete:
            error = None
        else:
            self.stats.by_kind["sample present position"] = self.stats.by_kind.get("sample present position", 0) + 1
        state = self._decode_state(got, start)
        self._raise_faults(got, start, state=state)
        return Sample(state, np.array([s.id in got for s in self.servos]), error)

    # ----------------------------------------------------------- lifecycle
    def _connect(self) -> None:
        self.warnings = []
        self._unanswered.clear()
        self._readers.clear()  # they hold the previous port handler
        self._writers.clear()
        self._open_port()
        try:
            latency: float | None = latency_timer_ms(self.port, self.sysfs)
            self.latency_warning = latency_warning(self.port, self.sysfs)
            if self.latency_warning:
                self.warnings.append(self.latency_warning)
            if latency is None:  # no timer in sysfs (a pty, another adapter): what the replies show
                measured = self._measure_latency_ms()
                warning = latency_warning(self.port, self.sysfs, measured_ms=measured)
                if warning:
                    latency = measured
                    self.warnings.append(warning)  # among the driver's warnings: the CLI shows only sysfs's itself
            self._latency_s = 1e-3 * (latency or 0)
            self._linger_s = max(0.004, 0.002 + self._latency_s)
            self._handshake()
            self._configure()
        except BaseException:
            self._disconnect()
            raise

    def _measure_latency_ms(self) -> float | None:
        return measure_latency_ms(self)

    def _disconnect(self) -> None:
        wire, self._wire = self._wire, None
        if wire is not None:
            try:
                wire.port.closePort()
            except Exception:  # noqa: BLE001 - closing never raises
                pass

    def _handshake(self) -> None:
        handshake(self)

    def _configure(self) -> None:
        configure(self)

    def _configure_ram(self, ids: Sequence[int]) -> None:
        configure_ram(self, ids)

    # ----------------------------------------------------------- behaviour
    def _read_state(self) -> JointState:
        start, length = self._state_block
        replies = self._sync_read(start, length, "present position", state=True)
        state = self._decode_state(replies, start)
        self._raise_faults(replies, start, state=state)  # the state travels with the fault (``armctl where``)
        return state

    def _decode_state(self, replies: Mapping[int, Reply], start: int) -> JointState:
        """The state block of every servo in ``replies`` decoded to SI; NaN for servos without a reply."""
        n = len(self.servos)
        q, vel, load = np.full(n, np.nan), np.full(n, np.nan), np.full(n, np.nan)
        for i, (s, m) in enumerate(zip(self.servos, self.models)):
            rep = replies.get(s.id)
            if rep is None:
                continue
            data = rep.params
            q[i] = s.calibration.ticks_to_rad(field_of(m, Reg.PRESENT_POSITION, start, data))
            vel[i] = field_of(m, Reg.PRESENT_VELOCITY, start, data) * m.velocity_unit
            load[i] = field_of(m, m.load_reg, start, data) * m.load_unit if m.load_reg else np.nan
        return JointState(q, self._direction * vel, self._direction * load)

    def _faults_in_block(self, reply: Reply, model: ServoModel, start: int) -> tuple[str, ...]:
        """Error words found inside a block read (Feetech reads its status register with the state)."""
        return ()

    def _raise_faults(self, replies: Mapping[int, Reply], start: int | None, *, state: JointState | None = None) -> None:
        """ServoFault naming every servo whose reply signals a hardware error (block: read from ``start``)."""
        faults: dict[int, tuple[str, ...]] = {}
        for s, m in zip(self.servos, self.models):
            if s.id not in replies:
                continue
            rep = replies[s.id]
            words = self._hardware_errors(rep, m)
            if start is not None:
                words = _unique(words + self._faults_in_block(rep, m, start))
            if words:
                faults[s.id] = words
        faults = self._confirm_faults(faults)
        if faults:
            sid, words = next(iter(faults.items()))
            listed = "; ".join(f"servo {i} ({self._joint_of(i)}): {', '.join(w)}" for i, w in faults.items())
            raise ServoFault(
                f"hardware error on {listed}; check load, power and temperature, then {self.fault_remedy(tuple(faults))}",
                servo_id=sid,
                errors=words,
                state=state,
            )

    def _confirm_faults(self, faults: Mapping[int, tuple[str, ...]]) -> dict[int, tuple[str, ...]]:
        """The hardware errors that a second read of the servo's error register shows too.

        A reply can pass its checksum and still be garbage (Feetech's is one byte: a broken frame
        passes one time in 256), and its error bits then name a fault that is not there. Latched errors
        (overload, overheating, ...) stay until cleared (e-Manual "Hardware Error Status(70)"; Feetech's
        overload protection holds its bit while it cuts the torque), so a real one is read again; a servo
        that cannot be read again keeps the fault it reported."""
        confirmed: dict[int, tuple[str, ...]] = {}
        for sid, words in faults.items():
            m = self._model_of(sid)
            try:
                again = self.read_register(sid, Reg.HARDWARE_ERROR)
            except CommError:
                confirmed[sid] = words
                continue
            if m.decode_errors(again):
                confirmed[sid] = _unique(m.decode_errors(again) + words)
            else:
                self.stats.retries += 1
                self.stats.by_kind["unconfirmed error bits"] = self.stats.by_kind.get("unconfirmed error bits", 0) + 1
        return confirmed

    def _write_goals(self, q: np.ndarray) -> None:
        ticks = {s.id: s.calibration.rad_to_ticks(float(v)) for s, v in zip(self.servos, q)}
        self._sync_write(self._goal_reg, ticks, "goal position")

    def _set_torque(self, enabled: bool) -> None:
        if enabled:
            acks = {s.id: self.write_register(s.id, Reg.TORQUE_ENABLE, 1) for s in self.servos}
            self._raise_faults(acks, None)
            return
        # Off goes to every servo at once in one sync write (no replies to wait for), then each servo
        # confirms it. A silent servo must neither leave the others powered nor hold the exit policy
        # up by another retry budget: one that missed its last reply is not waited for again.
        failed: list[CommError] = []
        registers = {m.reg(Reg.TORQUE_ENABLE) for m in self.models}
        broadcast = len(registers) == 1
        confirmed: set[int] = set()
        silent = set(self._unanswered)  # before the confirming read, whose own misses say nothing of the past
        if broadcast:
            reg = registers.pop()
            self._sync_write(reg, {s.id: 0 for s in self.servos}, "torque enable")
            confirmed = self._confirm_torque_off(reg, [s.id for s in self.servos if s.id not in silent])
        for s in self.servos:
            if s.id in confirmed:
                continue
            if broadcast and s.id in silent:
                failed.append(
                    CommError(
                        f"servo {s.id} did not answer its last request: torque off was sent to it, unconfirmed",
                        servo_id=s.id,
                        register="torque enable",
                    )
                )
                continue
            try:
                self.write_register(s.id, Reg.TORQUE_ENABLE, 0)
            except PortError:
                raise
            except CommError as e:
                failed.append(e)
        if failed:
            first = failed[0]
            if len(failed) == 1:
                raise first
            others = ", ".join(str(e.servo_id) for e in failed[1:])
            raise CommError(
                f"{first}; torque off failed on servo{'s' if len(failed) > 2 else ''} {others} too",
                servo_id=first.servo_id,
                register=first.register,
                attempts=first.attempts,
            ) from first

    def _confirm_torque_off(self, reg: Register, ids: Sequence[int]) -> set[int]:
        """The servos of ``ids`` that read back Torque Enable 0, in one sync read (no retries): the ones
        left out are confirmed one by one, so an exit policy costs one round trip, not one per servo."""
        if not ids:
            return set()
        outer = self._deadline
        self._deadline = time.monotonic() + self._linger_s + self._reply_floor_s()
        try:
            with self._io("torque enable"):
                self._sync_read_tx(reg.address, reg.size, ids)
                got, _ = self._collect_partial({i: reg.size for i in ids}, "torque enable")
        except PortError:
            raise
        except CommError:
            return set()
        finally:
            self._deadline = outer
        return {i for i, rep in got.items() if not any(rep.params)}

    @functools.cached_property
    def _other_blocks(self) -> dict[str, tuple[int, int]]:
        """(start, length) of the blocks the bus reads besides the state: Torque Enable .. Hardware Error
        (status and its poll), Torque Enable .. Goal Position (held goals), voltage and temperature."""
        return {
            "status": self._span([Reg.TORQUE_ENABLE, Reg.HARDWARE_ERROR]),
            "held": self._span([Reg.TORQUE_ENABLE, Reg.GOAL_POSITION]),
            "supply": self._span([Reg.PRESENT_VOLTAGE, Reg.PRESENT_TEMPERATURE]),
        }

    def _held_goals(self) -> np.ndarray | None:
        start, length = self._other_blocks["held"]
        replies = self._sync_read(start, length, "torque enable")
        held = np.full(len(self.servos), np.nan)
        for i, (s, m) in enumerate(zip(self.servos, self.models)):
            data = replies[s.id].params
            if field_of(m, Reg.TORQUE_ENABLE, start, data):
                held[i] = s.calibration.ticks_to_rad(field_of(m, Reg.GOAL_POSITION, start, data))
        return held

    def _status(self) -> list[ServoStatus]:
        a_start, a_len = self._other_blocks["status"]
        b_start, b_len = self._other_blocks["supply"]
        a = self._sync_read(a_start, a_len, "hardware error status")
        b = self._sync_read(b_start, b_len, "present input voltage")
        reported = {s.id: _unique(m.decode_errors(field_of(m, Reg.HARDWARE_ERROR, a_start, a[s.id].params))
                                  + self._status_byte_errors(a[s.id].error, m)) for s, m in zip(self.servos, self.models)}
        confirmed = self._confirm_faults({sid: w for sid, w in reported.items() if w})
        out = []
        for s, m in zip(self.servos, self.models):
            words = confirmed.get(s.id, ())
            out.append(
                ServoStatus(
                    joint=s.joint,
                    id=s.id,
                    errors=words,
                    voltage=round(field_of(m, Reg.PRESENT_VOLTAGE, b_start, b[s.id].params) * m.voltage_unit, 3),
                    temperature=float(field_of(m, Reg.PRESENT_TEMPERATURE, b_start, b[s.id].params)),
                    torque_enabled=bool(field_of(m, Reg.TORQUE_ENABLE, a_start, a[s.id].params)),
                )
            )
        return out

    def _poll_status(self, budget: float) -> list[ServoStatus]:
        """One sync read of Torque Enable .. Hardware Error Status within ``budget``: the servos that answered
        valid, with their errors and torque (no voltage or temperature: the poll keeps to a tick's share)."""
        start, length = self._other_blocks["status"]
        outer = self._deadline
        deadline = time.monotonic() + max(budget, self._reply_floor_s())
        self._deadline = deadline if outer is None else min(outer, deadline)
        self.stats.transactions += 1
        try:
            with self._io("hardware error status"):
                self._sync_read_tx(start, length, self.ids)
                got, error = self._collect_partial({i: length for i in self.ids}, "hardware error status")
        except PortError:
            raise
        except CommError as e:
            got, error = {}, e
        finally:
            self._deadline = outer
        if error is not None:
            self.stats.retries += 1  # the servos left out are asked again next tick
            self.stats.by_kind["poll hardware error status"] = self.stats.by_kind.get("poll hardware error status", 0) + 1
        reported = {sid: _unique(self._model_of(sid).decode_errors(field_of(self._model_of(sid), Reg.HARDWARE_ERROR,
                                                                              start, rep.params))
                                 + self._status_byte_errors(rep.error, self._model_of(sid))) for sid, rep in got.items()}
        confirmed = self._confirm_faults({sid: w for sid, w in reported.items() if w})  # a forged bit is read again
        out = []
        for s, m in zip(self.servos, self.models):
            rep = got.get(s.id)
            if rep is None:
                continue
            words = confirmed.get(s.id, ())
            torque = bool(field_of(m, Reg.TORQUE_ENABLE, start, rep.params))
            out.append(ServoStatus(joint=s.joint, id=s.id, errors=words, torque_enabled=torque))
        return out

    def _status_byte_errors(self, error: int, model: ServoModel) -> tuple[str, ...]:
        """Error words carried by a status byte alone (no register reads)."""
        return ()

    def _go_rest(self) -> None:
        assert self.rest_pose is not None
        glide_to(self, self.rest_pose)


def _unique(words: tuple[str, ...]) -> tuple[str, ...]:
    return tuple(dict.fromkeys(words))
