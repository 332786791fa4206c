"""Feetech STS/SMS (little-endian) and SCS (big-endian) driver over ``scservo_sdk`` 1.0.

::

    with FeetechBus("/dev/ttyACM0", servos, protocol="sts") as bus:
        q = bus.read_positions()          # sync read of Present Position .. Moving
        bus.torque(True)
        bus.write_goals(q)                # sync write of Goal Position

Signed registers are sign-magnitude (bit 15 for positions and speeds, bit 11
for the homing offset, bit 10 for the load); EEPROM writes are wrapped in
Lock = 0 ... Lock = 1.

SDK 1.0 quirks guarded here (see also drivers/transactions.py):

- the byte order is a module-global set by the last ``PacketHandler``
  created (STS and SCS buses in one process would corrupt each other): no SDK
  byte helper (``SCS_MAKEWORD``, ``SCS_LOBYTE``, ``GroupSyncRead.getData``,
  ``read2ByteTxRx`` ...) is used; values are encoded and decoded with
  ``drivers.tables`` in the model's own byte order;
- ``clearPort()`` only flushes output: the port handler here discards stale
  input before every request, and each reply's id and length must match the
  request (the SDK checks only the id), so a late reply is never taken as an
  answer;
- ``GroupSyncRead.getData`` returns data after a failed read: only replies
  collected and validated here are used, never the SDK's data dict;
- short replies make the SDK raise IndexError: caught and turned into
  CommError (retried, then reported with servo id and register).

Block reads (``_sync_read``): STS servos answer one sync read; SCS servos have
no Sync Read (LeRobot's feetech driver: "'Sync Read' is not available with
Feetech motors using Protocol 1. Use 'Read' sequentially instead."; the
SCS0009 answers no instruction 0x82), so they are read one by one.

Late replies: a Feetech reply carries no time stamp, only its id and its data
length; the serial layer's watch for late replies (drivers/transactions.py)
marks a servo that answered twice as suspect. A state read that a servo left
unanswered is owed for ``suspect_s``, and no state read asks that length again
while it is (``FeetechBus._state_span``): a late reply can only come with a
length no read is waiting for, and is skipped.

Duplicate ids: a broadcast ping lists every status packet; the same id twice,
or an id whose only replies are corrupt, is reported in the HandshakeError.

``reboot()``: the protocol has no reboot instruction; nothing is sent, and an
error a servo reports raises ServoFault asking for a power cycle.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from typing import Any, Literal, Unpack

import scservo_sdk as scs

from armctl.drivers.base import Sample, ServoBus, ServoSpec
from armctl.models.errors import CommError, ConfigError, ServoFault
from armctl.drivers.handshake import Discovery, ask_each, identify, ping_notes
from armctl.drivers.packets import INST_READ, FeetechPackets, Reply
from armctl.drivers.serialbus import SerialOptions, SerialServoBus
from armctl.drivers.serialport import open_port_handler
from armctl.drivers.tables import Reg, ServoModel, decode, field_of

# A Feetech reply carries no time stamp: its length is the one thing it says about the request it answers.
# So a state read never asks for a length that an unanswered earlier request to one of its servos had, for
# as long as that reply may still come (``suspect_s``), nor the length of another block the bus reads: it
# asks for a span holding the state block, longer at the end by up to STALE_TAIL bytes (Moving at 66,
# Present Current at 69), then earlier at the front (down to Torque Enable, 40; Feetech STS3215 memory
# table), at most STALE_EXTRA bytes longer in all (each byte more is 10 us per servo at 1 Mbit/s).
STALE_TAIL = 3
STALE_EXTRA = 8
# A suspect servo's reply whose position lies behind the last one used, against the velocity that one
# reported, by more than this [rad] (3 ticks: a reading's noise), within STALE_WINDOW_S of it, is old.
STALE_BEHIND_RAD = 3 * 2 * math.pi / 4096
STALE_WINDOW_S = 0.05
MOVING_RAD_S = 0.1  # [rad/s] slower than this a reply's age does not show (nor matter)


class FeetechBus(SerialServoBus):
    """Feetech servos (STS3215, STS3250, SCS0009) on one port.

    protocol: "sts" (STS/SMS, little-endian) or "scs" (SCS, big-endian); every
    servo must be of that series. Other arguments as for DynamixelBus:
    max_velocity [rad/s] and max_acceleration [rad/s^2] become Goal Speed and
    Acceleration; return_delay_zero writes Return Delay Time 0 (EEPROM).
    """

    vendor = "feetech"
    packets = FeetechPackets
    reboots = False
    full_status_level = 1

    def __init__(
        self,
        port: str,
        servos: Sequence[ServoSpec],
        *,
        baud: int = 1_000_000,
        protocol: Literal["sts", "scs"] = "sts",
        **options: Unpack[SerialOptions],
    ) -> None:
        if protocol not in ("sts", "scs"):
            raise ConfigError(f"protocol must be 'sts' or 'scs', got {protocol!r}")
        self.protocol = protocol
        # id -> {length of a state read it left unanswered: monotonic time [s] it was sent} (``_state_span``)
        self._pending: dict[int, dict[int, float]] = {}
        # id -> (position [rad], velocity [rad/s], monotonic time [s], refused since) of the last reply used
        self._last_used: dict[int, tuple[float, float, float, bool]] = {}
        super().__init__(port, servos, baud=baud, **options)
        wrong = [s.joint for s, m in zip(self.servos, self.models) if m.big_endian != (protocol == "scs")]
        if wrong:
            raise ConfigError(
                f"joints {', '.join(wrong)} use servos of the other series than protocol {protocol!r}; "
                "an STS bus and an SCS bus need separate FeetechBus objects"
            )

    def _extra_state_regs(self) -> list[Reg]:
        return [Reg.PRESENT_LOAD, Reg.HARDWARE_ERROR]

    def fault_remedy(self, ids: Sequence[int]) -> str:
        return (
            "remove the cause and power-cycle the arm to clear it (Feetech servos have no reboot instruction, "
            "so armctl cannot clear it)"
        )

    # ----------------------------------------------------------- block reads
    def _sync_read(self, start: int, length: int, name: str, *, state: bool = False) -> dict[int, Reply]:
        """Bytes [start, start + length) of every servo: one sync read (STS), one read per servo (SCS)."""
        if self.protocol != "scs":
            return super()._sync_read(start, length, name, state=state)
        got: dict[int, Reply] = {}
        for sid in self.ids:

            def once(sid: int = sid) -> dict[int, Reply]:
                with self._io(name):
                    params = self.packets.read_params(start, length)
                    self._wire.send(sid, INST_READ, params, self.packets.status_reply_bytes(length))
                    replies, error = self._collect_partial({sid: length}, name)
                    if state:
                        replies, stale = self._fresh_replies(replies, start)
                        error = error or stale
                    if error is not None:
                        raise error
                    return replies

            got.update(self._retry(f"read {name}", once, servo_id=sid, register=name))
        return got

    def _fresh_replies(self, replies: Mapping[int, Reply], start: int) -> tuple[dict[int, Reply], CommError | None]:
        """A Feetech reply has no time stamp, but a moving servo's position tells its age: a reply from a
        servo that may answer late (``_suspects``) whose position lies behind the last one used, against
        the velocity that one reported, was made before it, and is refused. One refusal in a row at most:
        a servo that really turned back is believed on its next reply."""
        now = time.monotonic()
        fresh: dict[int, Reply] = {}
        error: CommError | None = None
        for s, m in zip(self.servos, self.models):
            rep = replies.get(s.id)
            if rep is None:
                continue
            turn = 2 * math.pi / m.ticks_per_turn
            q = field_of(m, Reg.PRESENT_POSITION, start, rep.params) * turn
            v = field_of(m, Reg.PRESENT_VELOCITY, start, rep.params) * m.velocity_unit
            last = self._last_used.get(s.id)
            if (
                last is not None
                and not last[3]
                and self._suspects.get(s.id, 0.0) > now
                and now - last[2] < STALE_WINDOW_S
                and abs(last[1]) >= MOVING_RAD_S
                and ((q - last[0] + math.pi) % (2 * math.pi) - math.pi) * math.copysign(1.0, last[1]) < -STALE_BEHIND_RAD
            ):
                self._last_used[s.id] = (*last[:3], True)
                error = error or CommError(
                    f"servo {s.id} sent a position {abs(q - last[0]):.3f} rad behind the last one used, "
                    "against its velocity (a late reply to an earlier request)",
                    servo_id=s.id,
                )
                continue
            self._last_used[s.id] = (q, v, now, False)
            fresh[s.id] = rep
        return fresh, error

    def _state_span(self) -> tuple[int, int]:
        """(start, length) of the next state read: the state block itself, or the shortest span holding it
        whose length no reply still owed by a servo of the bus has, and no other block the bus reads has
        (see STALE_TAIL). Should every length be owed, the one owed the longest; the check on positions
        (``_fresh_replies``) stays as the backstop."""
        start, base = self._state_block
        if self.protocol == "scs":
            return start, base
        now = time.monotonic()
        owed: dict[int, float] = {}
        for lengths in self._pending.values():
            for n, sent in list(lengths.items()):
                if now - sent > self.suspect_s:
                    del lengths[n]
                else:
                    owed[n] = max(owed.get(n, 0.0), sent)
        if base not in owed:
            return start, base
        front = self.models[0].registers[Reg.TORQUE_ENABLE].address
        spans = [(start, base + k) for k in range(1, STALE_TAIL + 1)]
        spans += [(start - k, base + STALE_TAIL + k) for k in range(1, min(start - front, STALE_EXTRA - STALE_TAIL) + 1)]
        others = {length for _, length in self._other_blocks.values()}
        spans = [span for span in spans if span[1] not in others]
        for span in spans:
            if span[1] not in owed:
                return span
        return min(spans, key=lambda span: owed[span[1]], default=(start, base))

    def _note_answers(self, expect: Mapping[int, int], got: Mapping[int, Reply]) -> None:
        super()._note_answers(expect, got)
        now = time.monotonic()
        for i, n in expect.items():
            if i not in got:
                self._pending.setdefault(i, {})[n] = now

    def _late_seen(self, servo_id: int, n_params: int) -> None:
        self._pending.get(servo_id, {}).pop(n_params, None)

    def _discard_input(self, ser: Any) -> None:
        """The bytes that came in are read, not only flushed: every late reply in them is one less owed."""
        waiting = ser.in_waiting
        if waiting:
            for sid, n in self._wire.status_frames(ser.read(waiting)):
                self._late_seen(sid, n)
        ser.reset_input_buffer()

    def _sample(self, budget: float) -> Sample:
        # SCS: the per-servo reads of _read_state, all or nothing (the interface's default), not partial sync reads
        if self.protocol == "scs":
            return ServoBus._sample(self, budget)
        return super()._sample(budget)

    # ----------------------------------------------------------- packet layer
    def _open_port(self) -> None:
        self._last_used.clear()
        self._pending.clear()
        port = open_port_handler(scs.PortHandler, self.port, self.baud)
        self._wire = FeetechPackets(port, FeetechPackets.packet_handler(big_endian=self.protocol == "scs"))

    def _hardware_errors(self, reply: Reply, model: ServoModel) -> tuple[str, ...]:
        return model.decode_errors(reply.error)

    def _status_byte_errors(self, error: int, model: ServoModel) -> tuple[str, ...]:
        return model.decode_errors(error)

    def _faults_in_block(self, reply: Reply, model: ServoModel, start: int) -> tuple[str, ...]:
        return model.decode_errors(field_of(model, Reg.HARDWARE_ERROR, start, reply.params))

    def _write_eeprom(self, servo_id: int, reg: Reg, value: int) -> None:
        self.write_register(servo_id, Reg.LOCK, 0)
        try:
            self.write_register(servo_id, reg, value)
        finally:
            self.write_register(servo_id, Reg.LOCK, 1)

    # ----------------------------------------------------------- discovery
    def _read_model(self, servo_id: int) -> tuple[list[int], bool]:
        """Model Number of ``servo_id`` (and of a second servo answering on that id, if any)."""
        model = self._model_of(servo_id)
        reg = model.reg(Reg.MODEL_NUMBER)
        params = self.packets.read_params(reg.address, reg.size)
        return identify(self, servo_id, INST_READ, params, reg.size, lambda p: decode(model, reg, p))

    def _broadcast_ping(self) -> tuple[dict[int, int], int]:
        """Status packets answering a broadcast ping: id -> how many answered, and corrupt frames."""
        with self._io("ping"):
            window = (2 * 16.0 + 2.0 + 0.06 * len(self.ids) * 6 + 3.0 * len(self.ids)) / 1000.0
            frames, corrupt = self._wire.ping_frames(self._wire.broadcast_ping(window, 2 * self.duplicate_window_s))
        counts: dict[int, int] = {}
        for sid, _ in frames:
            counts[sid] = counts.get(sid, 0) + 1
        return counts, corrupt

    def _discover(self) -> Discovery:
        try:
            answered, corrupt = self._broadcast_ping()
        except CommError:
            answered, corrupt = {}, 0
        asked, bad = ask_each(self, self.ids, self._read_model)
        # two servos on one id answer a broadcast ping each, where a read may get only one answer through
        found = {sid: tuple(n * answered[sid] if answered.get(sid, 0) > len(n) else n) for sid, n in asked.items()}
        for sid, n in answered.items():
            if sid not in found and sid not in self.ids:
                found[sid] = (-1,) * n  # answers a ping, model unknown (not configured)
        return Discovery(found, frozenset(bad), ping_notes(corrupt))

    # ----------------------------------------------------------- reboot
    def _reboot(self, ids: tuple[int, ...]) -> None:
        """Feetech servos have no reboot instruction (SDK 1.0, STS/SCS protocol): nothing is sent to them.

        Each servo's error status is read; an error it still reports raises
        ServoFault saying that only a power cycle clears it. Torque is left as
        it is (switching it off would drop the arm and clear nothing).
        """
        still: dict[int, tuple[str, ...]] = {}
        for sid in ids:
            model = self._model_of(sid)
            reg = model.reg(Reg.HARDWARE_ERROR)
            rep = self._retry(
                "read hardware error status", lambda sid=sid, reg=reg: self._read_raw(sid, reg, "status"), servo_id=sid
            )
            words = model.decode_errors(rep.error | decode(model, reg, rep.params))
            if words:
                still[sid] = words
        if still:
            sid, words = next(iter(still.items()))
            listed = "; ".join(f"servo {i} ({self._joint_of(i)}): {', '.join(w)}" for i, w in still.items())
            raise ServoFault(f"{listed}; {self.fault_remedy(tuple(still))}", servo_id=sid, errors=words)
