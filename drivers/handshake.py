"""Connecting an SDK-backed bus: the handshake and the configuration it leaves the servos in.

- :func:`handshake`: every configured id answers with its model number; one
  HandshakeError lists every missing, duplicate or wrong servo (an id that
  answered twice is looked at again after a quiet time, so one late reply is not
  taken for two servos);
- :func:`configure`: position mode (torque off only), Return Delay Time 0 when
  asked, Drive Mode checks, and the RAM settings a reboot loses
  (:func:`configure_ram`: motion profiles from the per-joint limits);
- :func:`measure_latency_ms`: where sysfs has no USB latency timer, what the
  replies show.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

from armctl.models.errors import CommError, HandshakeError
from armctl.drivers.serialport import LATENCY_PROBES, measured_latency_ms
from armctl.drivers.tables import Reg, Register, model_key_by_number

if TYPE_CHECKING:
    from armctl.drivers.serialbus import SerialServoBus

# A reply later than this after its request is taken for lost [s]: longer than a USB adapter's 16 ms latency
# timer (the factory default) several times over, and than the virtual bus's ``late`` fault (100 ms).
LATE_REPLY_S = 0.15
DRIVE_REVERSE = 0x01  # Dynamixel Drive Mode bit 0: reverse mode
DRIVE_TIME_PROFILE = 0x04  # Dynamixel Drive Mode bit 2: Profile Velocity/Acceleration are times [ms]


@dataclass(frozen=True)
class Discovery:
    """What answered on the bus: id -> model numbers seen (two = duplicate id), ids whose replies were corrupt."""

    models: Mapping[int, tuple[int, ...]]
    corrupt: frozenset[int] = frozenset()
    notes: tuple[str, ...] = ()


def identify(
    bus: SerialServoBus, servo_id: int, instruction: int, params: Sequence[int], n_reply: int,
    model_number: Callable[[bytes], int],
) -> tuple[list[int], bool]:
    """The model number ``servo_id`` answers a request with (a ping, or a read of Model Number; the reply's
    ``n_reply`` parameter bytes decoded by ``model_number``) and, listening ``duplicate_window_s`` longer,
    a second servo's on that id (two numbers: a duplicate id); and whether extra bytes came garbled."""
    with bus._io("model number", servo_id):
        bus._wire.send(servo_id, instruction, params, bus.packets.status_reply_bytes(n_reply))
        reply = bus._collect({servo_id: n_reply}, "model number")[servo_id]
        numbers = [model_number(reply.params)]
        garbled = False
        time.sleep(bus.duplicate_window_s)
        if bus._port.getBytesAvailable():
            bus._port.setPacketTimeoutMillis(1000.0 * bus.duplicate_window_s)
            packet, ok = bus._wire.rx_packet()
            second = bus._wire.parse(packet) if ok else None
            if second is not None and second.id == servo_id and len(second.params) == n_reply:
                numbers.append(model_number(second.params))
            elif not ok:
                garbled = True
        return numbers, garbled


def ask_each(
    bus: SerialServoBus, ids: Iterable[int], ask: Callable[[int], tuple[list[int], bool]]
) -> tuple[dict[int, list[int]], set[int]]:
    """Each of ``ids`` asked by ``ask`` (:func:`identify`), up to the retry policy's attempts: the model
    numbers that answered, and the ids whose replies came corrupt (a duplicate id, or a noisy line)."""
    found: dict[int, list[int]] = {}
    bad: set[int] = set()
    for sid in ids:
        for _ in range(max(1, bus.retry_policy.attempts)):
            try:
                numbers, garbled = ask(sid)
            except CommError as e:
                if "corrupt" in str(e):
                    bad.add(sid)
                continue
            found[sid] = numbers
            if garbled:
                bad.add(sid)
            break
    return found, bad


def ping_notes(corrupt: int) -> tuple[str, ...]:
    """The warning for ``corrupt`` frames in the replies to a broadcast ping (none for none)."""
    return (f"{corrupt} corrupt repl{'ies' if corrupt > 1 else 'y'} to the broadcast ping",) if corrupt else ()


def measure_latency_ms(bus: SerialServoBus) -> float | None:
    """The adapter latency [ms] shown by LATENCY_PROBES back-to-back reads of one servo's Model Number
    (the first of the first two configured servos that answers); None if neither answers."""
    for s, m in list(zip(bus.servos, bus.models))[:2]:
        reg = m.reg(Reg.MODEL_NUMBER)
        params = len(bus.packets.read_params(reg.address, reg.size))  # a request is about as long as a status packet
        wire = (bus.packets.status_reply_bytes(params) + bus.packets.status_reply_bytes(reg.size)) * 10.0 / bus.baud
        trips: list[float] = []
        for _ in range(LATENCY_PROBES):
            t0 = time.monotonic()
            try:
                bus._read_raw(s.id, reg, "model number")
            except CommError:
                break
            trips.append(time.monotonic() - t0)
        if trips:
            return measured_latency_ms(trips, wire)
    return None


def handshake(bus: SerialServoBus) -> None:
    """Ping every configured id, check model numbers; one HandshakeError listing every problem.

    An id that answered twice is looked at again after the line has been quiet for
    ``LATE_REPLY_S``: two servos on one id answer twice every time, while a reply that came late
    (in the window of a later ping) was one servo answering once."""
    found = bus._discover()
    twice = {i for i, seen in found.models.items() if len(seen) > 1}
    if twice:
        time.sleep(LATE_REPLY_S)
        bus._drain()
        again = bus._discover()
        models = dict(found.models)
        for i in twice:
            if len(again.models.get(i, ())) <= 1:
                models[i] = again.models.get(i, found.models[i][:1])
        found = Discovery(models, found.corrupt, found.notes)
    bus.warnings.extend(found.notes)
    problems: list[str] = []
    configured = set(bus.ids)
    for s, m in zip(bus.servos, bus.models):
        who = f"id {s.id} ({s.joint}, {m.key})"
        seen = found.models.get(s.id, ())
        if len(seen) > 1:
            problems.append(f"{who}: {len(seen)} servos answer to this id; give each servo its own id")
        elif s.id in found.corrupt and not seen:
            problems.append(
                f"{who}: only corrupt replies; two servos answering at once on one id garble each other "
                "(duplicate id?), or the wiring is noisy"
            )
        elif not seen:
            problems.append(f"{who}: no reply; check its cable, power, id and baud rate ({bus.baud})")
        elif seen[0] != m.model_number:
            other = model_key_by_number(bus.vendor, seen[0])
            problems.append(
                f"{who}: model number {seen[0]}{f' ({other})' if other else ''}, expected {m.model_number}; "
                "fix arm.toml or swap the servo"
            )
    extra = sorted(set(found.models) - configured)
    if extra:
        listed = ", ".join(f"{i} ({_model_name(bus, found.models[i][0])})" for i in extra)
        note = f"servos not in the configuration answer on ids {listed}"
        (problems if problems else bus.warnings).append(
            note + ("; is one of them a configured servo with the wrong id?" if problems else "")
        )
    if problems:
        raise HandshakeError(
            f"handshake on {bus.port} at {bus.baud} baud failed ({len(problems)} problem"
            f"{'s' if len(problems) > 1 else ''}):\n  " + "\n  ".join(problems),
            problems,
        )


def _model_name(bus: SerialServoBus, number: int) -> str:
    if number < 0:
        return "model unknown"
    return model_key_by_number(bus.vendor, number) or f"model number {number}"


def configure(bus: SerialServoBus) -> None:
    """Position mode (torque off only), optional return delay 0 and motion profiles."""
    problems: list[str] = []
    for s, m in zip(bus.servos, bus.models):
        level = bus.read_register(s.id, Reg.STATUS_RETURN_LEVEL)
        if level < bus.full_status_level:
            problems.append(
                f"id {s.id} ({s.joint}): Status Return Level {level} leaves writes unanswered; "
                f"set it to {bus.full_status_level}"
            )
            continue
        torque_on = bool(bus.read_register(s.id, Reg.TORQUE_ENABLE))
        if m.has(Reg.OPERATING_MODE):
            mode = bus.read_register(s.id, Reg.OPERATING_MODE)
            if mode != m.position_mode and not (torque_on and mode in bus.holding_modes):
                if torque_on:
                    problems.append(
                        f"id {s.id} ({s.joint}): operating mode {mode} with torque on; turn its torque off "
                        f"so armctl can set position mode ({m.position_mode})"
                    )
                else:
                    bus._write_eeprom(s.id, Reg.OPERATING_MODE, m.position_mode)
        if bus.return_delay_zero and not torque_on and bus.read_register(s.id, Reg.RETURN_DELAY) != 0:
            bus._write_eeprom(s.id, Reg.RETURN_DELAY, 0)
        if m.has(Reg.DRIVE_MODE):
            drive = bus.read_register(s.id, Reg.DRIVE_MODE)
            if drive & DRIVE_REVERSE:
                bus.warnings.append(
                    f"id {s.id} ({s.joint}): Drive Mode reverse bit is set, so the servo mirrors its "
                    "positions; the calibration must have been made that way"
                )
            if drive & DRIVE_TIME_PROFILE and (bus.max_velocity is not None or bus.max_acceleration is not None):
                if torque_on:
                    problems.append(
                        f"id {s.id} ({s.joint}): time-based profile (Drive Mode bit 2) with torque on; "
                        "turn its torque off so armctl can use a velocity-based profile"
                    )
                else:
                    bus._write_eeprom(s.id, Reg.DRIVE_MODE, drive & ~DRIVE_TIME_PROFILE)
    if problems:
        raise HandshakeError(
            f"servos on {bus.port} cannot be configured:\n  " + "\n  ".join(problems), problems
        )
    bus._configure_ram(bus.ids)


def configure_ram(bus: SerialServoBus, ids: Sequence[int]) -> None:
    """RAM settings lost on reboot: motion profile from the per-joint limits."""
    for i, (s, m) in enumerate(zip(bus.servos, bus.models)):
        if s.id not in ids:
            continue
        if bus.max_velocity is not None:
            reg = Reg.PROFILE_VELOCITY if m.has(Reg.PROFILE_VELOCITY) else Reg.GOAL_SPEED
            bus.write_register(s.id, reg, raw_limit(m.reg(reg), bus.max_velocity[i] / m.profile_velocity_unit))
        if bus.max_acceleration is not None and (m.has(Reg.PROFILE_ACCELERATION) or m.has(Reg.ACCELERATION)):
            # (an SCS servo has no acceleration register: it starts at its Goal Speed)
            reg = Reg.PROFILE_ACCELERATION if m.has(Reg.PROFILE_ACCELERATION) else Reg.ACCELERATION
            raw = bus.max_acceleration[i] / m.profile_acceleration_unit
            bus.write_register(s.id, reg, raw_limit(m.reg(reg), raw))


def raw_limit(reg: Register, raw: float) -> int:
    """Round a positive raw profile value into the register's range (0 would mean 'unlimited')."""
    top = (1 << reg.sign_bit) - 1 if reg.sign_bit is not None else (1 << (8 * reg.size)) - 1
    if reg.size == 1:
        top = min(top, 254)
    return int(min(max(round(raw), 1), top))
