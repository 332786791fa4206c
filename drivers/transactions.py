"""The transaction layer of the SDK-backed drivers: requests and their validated replies.

The SDKs frame packets (header, checksum/CRC, byte stuffing) and time replies;
everything they get wrong is checked here, in one place, before a value leaves
the driver:

- every reply is matched to the servo that was asked (replies from others are
  skipped, a second reply from the same id is an error) and its parameter
  length must be exactly what was asked for — a short reply that passes its
  checksum is refused instead of being decoded as garbage;
- bytes are encoded/decoded with :mod:`drivers.tables` (never the SDKs' byte
  helpers), so a Feetech bus never depends on the SDK's global byte order;
- exceptions inside the SDK (IndexError on short packets, OSError/termios
  errors from a vanished port) become CommError / PortError, and the SDK's
  ``is_using`` flag is always released;
- after a failed transaction the input is drained after a short settle time, so
  a late reply cannot be taken for the answer to the next request;
- a read waits for its replies as long as they have been seen to take
  (``_reply_floor_s``), and each retry loop keeps to its budget
  (``_bound_reply_timeout``).

The packets themselves are the vendor's :class:`drivers.packets.PacketLayer`
(``self._wire`` while open); the SI bus above is :mod:`drivers.serialbus`.
"""

from __future__ import annotations

import abc
import termios
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from typing import Any, ClassVar, Unpack

import serial

from armctl.drivers.base import BusOptions, ServoBus, ServoSpec
from armctl.models.errors import ArmError, CommError, ConfigError, PortError
from armctl.drivers.packets import INST_READ, INST_WRITE, PacketLayer, Reply, Vendor
from armctl.drivers.tables import Reg, Register, ServoModel, encode, field_of, servo_model

# Replies that keep coming after a read gave up on them (a slow adapter, a loaded host or emulator) raise the
# shortest wait of a read to the time replies are seen to take, up to this [s] (half the silence bound).
MAX_REPLY_WAIT_S = 0.05


class SerialTransactions(ServoBus):
    """Transactions with the servos of one port (see the module docstring); the SI bus builds on it."""

    vendor: ClassVar[Vendor]
    packets: ClassVar[type[PacketLayer]]  # the vendor's packet layer
    settle_s: ClassVar[float] = 0.004  # wait before draining input after a failed transaction [s]
    duplicate_window_s: ClassVar[float] = 0.004  # listen for a second reply during the handshake [s]
    suspect_s: ClassVar[float] = 0.5  # how long a servo that missed a reply may still send it late [s]

    def __init__(self, port: str, servos: Sequence[ServoSpec], *, baud: int, **options: Unpack[BusOptions]) -> None:
        super().__init__(servos, **options)
        self.port = port
        self.baud = int(baud)
        self.models: tuple[ServoModel, ...] = tuple(servo_model(s.model, self.vendor) for s in self.servos)
        self._lock = threading.RLock()
        self._sent_at = 0.0  # monotonic time [s] the last sync read request was sent
        self._suspects: dict[int, float] = {}  # servo id -> monotonic time until which a late reply may come
        self._unanswered: set[int] = set()  # servo ids whose last request went without their reply
        self._linger_s = 0.004  # extra listening for late replies [s]; set from the USB latency timer at open
        self._first_reply_s = 0.002  # running estimate of the time from a request to its first reply [s]
        self._pass_s = 0.0  # running estimate of the time from a sync read request to its last reply [s]
        self._gave_up: float | None = None  # how long the last sync read waited before it gave up on most replies
        self._latency_s = 0.0  # the USB adapter's latency timer [s] (0 where there is none), read at open
        self._wire: PacketLayer | None = None  # the packet layer on the open port
        # SDK group packets, built once per (start, length) and port: sync reads/writes reuse them
        self._readers: dict[tuple[int, int, tuple[int, ...]], Any] = {}
        self._writers: dict[tuple[int, int], Any] = {}

    @property
    def _port(self) -> Any:
        """The SDK's port handler while open, else None."""
        return None if self._wire is None else self._wire.port

    @abc.abstractmethod
    def _open_port(self) -> None:
        """Open the port (exclusive PortHandler) and set ``self._wire``, the packet layer on it."""

    @abc.abstractmethod
    def packet_sizes(self) -> dict[str, int]:
        """Bytes one control tick puts on the wire (see :meth:`drivers.serialbus.SerialServoBus.packet_sizes`)."""

    def _sync_read_tx(self, start: int, length: int, ids: Sequence[int]) -> None:
        """Send a sync read request (replies are collected and validated by the caller)."""
        key = (start, length, tuple(ids))
        self._drain_leftovers()
        self._sent_at = time.monotonic()  # a reply made before this answers an earlier request
        reader = self._readers.get(key)
        if reader is None:
            reader = self.packets.sdk.GroupSyncRead(self._port, self._wire.ph, start, length)
            for i in ids:
                reader.addParam(i)
            self._readers[key] = reader
        result = reader.txPacket()
        if result != self.packets.sdk.COMM_SUCCESS:
            raise CommError(f"sync read request failed: {self._wire.ph.getTxRxResult(result)}")

    def _drain_leftovers(self) -> None:
        """Discard what came in since the last reply was read: only replies to an earlier request (one it
        gave up on) can be there, and their coming at all, after a read that gave up on most of its
        replies, says the replies take longer than it waited: the shortest wait grows (``_reply_floor_s``)."""
        gave_up, self._gave_up = self._gave_up, None
        ser = getattr(self._port, "ser", None)
        if ser is None or not ser.in_waiting:  # an OS error here is the port's failure (``_io``)
            return
        self._discard_input(ser)
        if gave_up is not None:
            self._pass_s = min(MAX_REPLY_WAIT_S, max(1.5 * self._pass_s, 1.25 * gave_up))

    def _discard_input(self, ser: Any) -> None:
        """Throw away the bytes that came in (late replies to requests given up on)."""
        ser.reset_input_buffer()

    def _late_seen(self, servo_id: int, n_params: int) -> None:
        """A reply from ``servo_id`` with ``n_params`` data bytes came where it answers no request being
        read: a late answer to an earlier one (Feetech keeps count: ``FeetechBus._state_span``)."""

    def _sync_write_tx(self, start: int, length: int, data: Mapping[int, bytes]) -> None:
        writer = self._writers.get((start, length))
        if writer is None:
            writer = self.packets.sdk.GroupSyncWrite(self._port, self._wire.ph, start, length)
            self._writers[(start, length)] = writer
        writer.clearParam()
        for i, b in data.items():
            writer.addParam(i, list(b))
        result = writer.txPacket()
        if result != self.packets.sdk.COMM_SUCCESS:
            raise CommError(f"sync write failed: {self._wire.ph.getTxRxResult(result)}")

    # ----------------------------------------------------------- transactions
    @contextmanager
    def _io(self, register: str | None, servo_id: int | None = None) -> Iterator[None]:
        """Map SDK/OS failures to CommError/PortError; release the SDK's port flag; drain after failures."""
        with self._lock:
            try:
                yield
            except ArmError:  # CommError, ServoFault, and ConfigError/LimitError passing through unchanged
                self._drain()
                raise
            except (OSError, termios.error, serial.SerialException) as e:
                raise PortError(
                    f"serial port {self.port} failed ({_os_text(e)}); was the adapter unplugged? "
                    "reconnect it and open the bus again",
                    servo_id=servo_id,
                    register=register,
                ) from e
            except (IndexError, ValueError, KeyError) as e:
                self._drain()
                raise CommError(f"malformed reply ({e!r})", servo_id=servo_id, register=register) from e
            finally:
                if self._port is not None:
                    self._port.is_using = False

    def _drain(self) -> None:
        if self._port is None or self._port.ser is None:
            return
        try:
            time.sleep(max(self.settle_s, self._latency_s + 0.002))  # what an adapter still holds comes, then goes
            self._discard_input(self._port.ser)
        except (OSError, termios.error, serial.SerialException):
            pass

    def _collect(self, expect: Mapping[int, int], register: str | None) -> dict[int, Reply]:
        """Replies for ``expect`` (id -> parameter bytes), validated; CommError on anything else.

        A servo that missed a reply may still send it late, during a later
        request, where it would look like a valid answer. Such a servo stays
        suspect for ``suspect_s``; while it is, the line is watched a little
        longer after the replies are in, and a second reply from it fails the
        attempt (it is retried) instead of handing on data of unknown age.
        """
        got: dict[int, Reply] = {}
        self._bound_reply_timeout()
        try:
            while len(got) < len(expect):
                packet, ok = self._wire.rx_packet()
                if not ok:
                    missing = [i for i in expect if i not in got]
                    what = "a corrupt reply" if packet else "no reply"
                    raise CommError(f"{what} from servo {missing[0]}", servo_id=missing[0], register=register)
                self._accept(self._wire.parse(packet), expect, got, register)
            now = time.monotonic()
            if any(self._suspects.get(i, 0.0) > now for i in expect):
                self._watch_for_late_replies(expect, got, register)
        except CommError:
            self._note_answers(expect, got)
            raise
        self._note_answers(expect, got)
        return got

    def _note_answers(self, expect: Mapping[int, int], got: Mapping[int, Reply]) -> None:
        """Servos of ``expect`` left without a reply in ``got`` become suspects (a late reply may come for
        ``suspect_s``) and count as unanswered until they answer again."""
        until = time.monotonic() + self.suspect_s
        for i in expect:
            if i not in got:
                self._suspects[i] = until
                self._unanswered.add(i)
        self._unanswered.difference_update(got)

    def _collect_partial(
        self,
        expect: Mapping[int, int],
        register: str | None,
        *,
        linger: bool = True,
        newer: Callable[[Reply, Reply], Reply | None] | None = None,
    ) -> tuple[dict[int, Reply], CommError | None]:
        """Like ``_collect``, but keeps every valid reply: one lost, corrupt, short, twice-sent or late reply
        costs only its own servo (the first such problem is returned as the error). A servo that sent two
        replies has neither used: which is the fresh one is unknown.

        The servos answer a sync read in the order of its id list, each in turn: once a reply from a later
        servo is in, an earlier one still missing is lost (or late), and is not waited for. Only a missing
        last reply waits for the reply timer. A reply out of that order is a late one (or the later servo's
        was): the servo passed and the one that passed it are both left out, so an old position never
        stands in for a lost fresh one. A CRC-valid reply of another length than asked is an answer to
        another request (a state read's, late, in a status read): skipped, the servo's own may still come.
        ``linger``: watch for a second reply from the last servo asked (see ``_collect``; the order covers
        the others) for one reply's time, or the usual time to a first reply where it was asked alone,
        within the retry deadline. ``newer(a, b)``: of two replies from one servo, the
        newer (None: cannot tell, neither is used).
        """
        order = list(expect)
        got: dict[int, Reply] = {}
        bad: set[int] = set()  # sent something unusable, or two replies
        passed: dict[int, int] = {}  # servo -> the later servo whose reply came first: not waited for any more
        error: CommError | None = None

        def refuse(e: CommError, *ids: int) -> None:
            nonlocal error
            error = error or e
            for i in ids:
                got.pop(i, None)
                bad.add(i)
                for k in [k for k, by in passed.items() if by == i]:
                    del passed[k]  # passed by a reply that was not in turn: they may still answer

        self._bound_reply_timeout()
        sent = time.monotonic()
        first = True
        while any(i not in got and i not in bad and i not in passed for i in order):
            packet, ok = self._wire.rx_packet()
            if ok and first:
                first = False
                self._first_reply_s += 0.2 * (time.monotonic() - sent - self._first_reply_s)
            if not ok:
                missing = [i for i in order if i not in got and i not in bad]
                what = "a corrupt reply" if packet else "no reply"
                error = error or CommError(f"{what} from servo {missing[0]}", servo_id=missing[0], register=register)
                if not packet or self._port.isPacketTimeout():
                    break
                continue
            try:
                reply = self._wire.parse(packet)
            except CommError as e:
                refuse(e, *(() if e.servo_id is None else (e.servo_id,)))
                continue
            if reply.id not in expect:
                continue  # an answer to someone else's request: not ours to use
            if len(reply.params) != expect[reply.id]:
                self._late_seen(reply.id, len(reply.params))
                error = error or CommError(
                    f"servo {reply.id} sent {len(reply.params)} data bytes, expected {expect[reply.id]}",
                    servo_id=reply.id,
                    register=register,
                )
                continue
            if reply.id in passed:
                refuse(
                    CommError(f"servo {reply.id} answered out of turn (a late reply?)", servo_id=reply.id, register=register),
                    reply.id,
                    passed[reply.id],
                )
                continue
            if newer is not None and reply.id in got:
                keep = newer(got[reply.id], reply)
                if keep is not None:  # a late reply to an earlier request, told apart by its age
                    got[reply.id] = keep
                    continue
            try:
                self._accept(reply, expect, got, register)
            except CommError as e:
                refuse(e, reply.id)
                continue
            k = order.index(reply.id)
            lost = [i for i in order[:k] if i not in got and i not in bad and i not in passed]
            if lost:
                error = error or CommError(f"no reply from servo {lost[0]}", servo_id=lost[0], register=register)
                passed.update((i, reply.id) for i in lost)
        now = time.monotonic()
        if linger and order[-1] in got and self._suspects.get(order[-1], 0.0) > now:
            # The last servo's own reply follows an old one it sent in turn within one reply's time, or,
            # asked alone, within the time replies take to come (a running estimate)
            gap = self.packets.status_reply_bytes(expect[order[-1]]) * 10.0 / self.baud + self._latency_s + 0.001
            wait = max(gap, 1.5 * self._first_reply_s) if len(order) == 1 else gap
            try:
                self._watch_for_late_replies(expect, got, register, min(wait, self._linger_s), newer)
            except CommError as e:
                refuse(e, *(() if e.servo_id is None else (e.servo_id,)))
        self._note_answers(expect, got)
        return got, error

    def _fresh_replies(self, replies: Mapping[int, Reply], start: int) -> tuple[dict[int, Reply], CommError | None]:
        """The state replies that are not older than one already used (where the servo can tell), and why
        any was refused."""
        return dict(replies), None

    def _state_span(self) -> tuple[int, int]:
        """(start address, length) the next state read asks: the state block, or a span that holds it."""
        return self._state_block

    def _to_block(self, replies: Mapping[int, Reply], start: int) -> Mapping[int, Reply]:
        """State replies of a span read from ``start`` with the bytes before the state block cut off, so that
        they decode from the block's start like any other (read from the block's start: as they are)."""
        cut = self._state_block[0] - start
        if cut == 0:
            return replies
        return {i: Reply(r.id, r.error, r.params[cut:]) for i, r in replies.items()}

    def _newer(self, a: Reply, b: Reply, start: int) -> Reply | None:
        """Of two state replies from one servo, the newer, where the state block tells (else None)."""
        return None

    def _note_pass_time(self, elapsed: float, answered: int, asked: int) -> None:
        """Keep the running estimate of how long a sync read takes to its last reply: complete ones raise
        it faster than they lower it; one that got under half its replies is noted, and if the rest turn
        up before the next request (``_drain_leftovers``) the estimate is raised past its wait."""
        if answered == asked:
            rate = 0.1 if elapsed > self._pass_s else 0.02  # one stall of this process moves it little
            self._pass_s = min(MAX_REPLY_WAIT_S, self._pass_s + rate * (elapsed - self._pass_s))
        elif asked > 1 and 2 * answered < asked:  # a lost reply costs one servo, not most of them
            self._gave_up = elapsed

    def _reply_floor_s(self, extra_bytes: int = 0) -> float:
        """Shortest wait that can hold a state read's replies [s]: the bytes' time on the wire both ways
        (``extra_bytes`` more where the read asks for more than the state block) plus the adapter's
        latency timer twice (request and reply) and 2 ms, as the SDKs reckon it, or a quarter more than
        replies have been seen to take (``_pass_s``) and the extra bytes' time."""
        sizes = self.packet_sizes()
        extra = extra_bytes * 10.0 / self.baud
        wire = (sizes["read_request"] + sizes["read_replies"]) * 10.0 / self.baud + extra
        return max(wire + 2.0 * self._latency_s + 0.002, 1.25 * self._pass_s + extra)

    def retry_budget(self, seconds: float):  # type: ignore[override]
        return super().retry_budget(max(seconds, self._reply_floor_s()))

    def _bound_reply_timeout(self) -> None:
        """Cut the SDK's running reply timer to what is left of the retry budget (``self._deadline``).

        The SDK times every attempt out after its own ~34 ms, and the budget was
        only checked between attempts, so a silent servo could cost the budget
        plus one more SDK timeout (~0.15 s for a 0.12 s budget). With the
        cut, the budget bounds the whole retry loop.
        """
        port = self._port
        if self._deadline is None or port is None:
            return
        elapsed = port.getCurrentTime() - port.packet_start_time  # [ms], the SDK's own clock
        left = 1000.0 * (self._deadline - time.monotonic())
        port.packet_timeout = min(port.packet_timeout, elapsed + max(left, 1.0))

    def _accept(self, reply: Reply, expect: Mapping[int, int], got: dict[int, Reply], register: str | None) -> None:
        if reply.id not in expect:
            return  # an answer to someone else's request: not ours to use
        if reply.id in got:
            raise CommError(
                f"servo {reply.id} answered twice (a late reply to an earlier request?)",
                servo_id=reply.id,
                register=register,
            )
        if len(reply.params) != expect[reply.id]:
            self._late_seen(reply.id, len(reply.params))
            raise CommError(
                f"servo {reply.id} sent {len(reply.params)} data bytes, expected {expect[reply.id]}",
                servo_id=reply.id,
                register=register,
            )
        text = self.packets.instruction_error(reply.error)
        if text:
            raise CommError(f"servo {reply.id} refused the request: {text}", servo_id=reply.id, register=register)
        got[reply.id] = reply

    def _watch_for_late_replies(
        self,
        expect: Mapping[int, int],
        got: dict[int, Reply],
        register: str | None,
        linger: float | None = None,
        newer: Callable[[Reply, Reply], Reply | None] | None = None,
    ) -> None:
        """Listen ``linger`` [s] (default ``_linger_s``, never past the retry deadline) for a second reply;
        ``newer`` (see ``_collect_partial``) keeps the newer of two where the replies tell."""
        linger = self._linger_s if linger is None else linger
        deadline = time.monotonic() + linger
        if self._deadline is not None:
            deadline = min(deadline, self._deadline)  # a control tick's read keeps to its share of the period
        while time.monotonic() < deadline:
            if self._port.getBytesAvailable():
                self._port.setPacketTimeoutMillis(1000.0 * max(deadline - time.monotonic(), 0.0))
                packet, ok = self._wire.rx_packet()
                if ok:
                    reply = self._wire.parse(packet)
                    if reply.id in expect and len(reply.params) != expect[reply.id]:
                        self._late_seen(reply.id, len(reply.params))
                    if reply.id in got and newer is not None and len(reply.params) == expect[reply.id]:
                        keep = newer(got[reply.id], reply)
                        if keep is not None:
                            got[reply.id] = keep
                            continue
                    if reply.id in got and len(reply.params) == expect[reply.id]:
                        self._suspects[reply.id] = time.monotonic() + self.suspect_s
                        raise CommError(
                            f"servo {reply.id} answered twice (a late reply to an earlier request)",
                            servo_id=reply.id,
                            register=register,
                        )
            else:
                time.sleep(0.0002)

    def _transact(
        self, servo_id: int, instruction: int, params: Sequence[int], n_reply: int, register: str | None
    ) -> Reply:
        with self._io(register, servo_id):
            self._wire.send(servo_id, instruction, params, self.packets.status_reply_bytes(n_reply))
            return self._collect({servo_id: n_reply}, register)[servo_id]

    def _read_raw(self, servo_id: int, reg: Register, name: str) -> Reply:
        return self._transact(servo_id, INST_READ, self.packets.read_params(reg.address, reg.size), reg.size, name)

    def _write_raw(self, servo_id: int, reg: Register, data: bytes, name: str) -> Reply:
        return self._transact(servo_id, INST_WRITE, self.packets.write_params(reg.address, data), 0, name)

    def read_register(self, servo_id: int, reg: Reg) -> int:
        """Read one register of one servo (retried) -> signed value in raw units."""
        model = self._model_of(servo_id)
        r = model.reg(reg)
        rep = self._retry(f"read {reg.value}", lambda: self._read_raw(servo_id, r, reg.value), servo_id=servo_id)
        return field_of(model, reg, r.address, rep.params)

    def write_register(self, servo_id: int, reg: Reg, value: int) -> Reply:
        """Write one register of one servo and wait for its acknowledgement (retried)."""
        model = self._model_of(servo_id)
        r = model.reg(reg)
        data = encode(model, r, value)
        return self._retry(
            f"write {reg.value}", lambda: self._write_raw(servo_id, r, data, reg.value), servo_id=servo_id
        )

    def _write_eeprom(self, servo_id: int, reg: Reg, value: int) -> None:
        """Write an EEPROM register (torque must be off; Feetech adds its Lock around it)."""
        self.write_register(servo_id, reg, value)

    def _sync_read(self, start: int, length: int, name: str, *, state: bool = False) -> dict[int, Reply]:
        """Every servo's block; an attempt keeps the valid replies it got and the next asks only the rest."""
        got: dict[int, Reply] = {}

        def once() -> dict[int, Reply]:
            ids = [i for i in self.ids if i not in got]
            s, n = self._state_span() if state else (start, length)
            with self._io(name):
                self._sync_read_tx(s, n, ids)
                replies, error = self._collect_partial({i: n for i in ids}, name)
                if state:
                    replies, stale = self._fresh_replies(replies, s)
                    replies = self._to_block(replies, s)
                    self._note_pass_time(time.monotonic() - self._sent_at, len(replies), len(ids))
                    error = error or stale
                got.update(replies)
                if error is not None and len(got) < len(self.ids):  # a stray or late reply alone costs nothing
                    raise error
                return dict(got)

        return self._retry(f"sync read {name}", once, register=name)

    def _sync_write(self, reg: Register, values: Mapping[int, int], name: str) -> None:
        data = {i: encode(self._model_of(i), reg, v) for i, v in values.items()}

        def once() -> None:
            with self._io(name):
                self._sync_write_tx(reg.address, reg.size, data)

        self._retry(f"sync write {name}", once, register=name)

    def _model_of(self, servo_id: int) -> ServoModel:
        for s, m in zip(self.servos, self.models):
            if s.id == servo_id:
                return m
        raise ConfigError(f"servo id {servo_id} is not configured on this bus (ids: {self.ids})")

    def _joint_of(self, servo_id: int) -> str:
        return next(s.joint for s in self.servos if s.id == servo_id)


def _os_text(e: BaseException) -> str:
    """The reason of an OS/serial error without its tuple dressing: termios.error(5, 'Input/output error')
    -> 'Input/output error'."""
    if isinstance(e, OSError) and e.strerror:
        return e.strerror
    if len(e.args) == 2 and isinstance(e.args[1], str):
        return e.args[1]
    return str(e) or type(e).__name__

