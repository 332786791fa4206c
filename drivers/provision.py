"""Provisioning at the SDK level: find servos on a port, give a new servo its id and baud rate.

Nothing here needs an arm configuration: these are the tools for a bus whose
servos are not (yet) what arm.toml says.

- :func:`scan` lists every servo answering on a port over the vendors' baud
  rates and a range of ids. Dynamixel Protocol 2.0 has a broadcast ping that
  every servo answers (in id order, one ~3 ms slot per id), so one request per
  baud rate finds them all; Feetech servos all answer a broadcast ping at
  once (their replies collide), so they are pinged one id at a time with a
  short timeout. At a baud rate where anything answered, the ids that stayed
  silent are asked once more with a longer timeout (servos on one bus share a
  rate; a reply that came late under load is not taken for an absent servo).
- :func:`setup_servo` finds the one servo connected (refusing if none or
  several answer, naming them), writes its ID and Baud Rate to EEPROM
  (torque off; Feetech: Lock = 0 around the writes, then Lock = 1) and
  verifies by pinging the new id at the new rate.
- :func:`read_raw_positions` reads every servo's Present Position in raw
  ticks, bypassing the bus's calibration (for ``armctl calibrate``).

Times: a scan of ids 0-20 on every rate of one vendor takes about 1 s with a
1 ms USB latency timer (an FTDI adapter at its default 16 ms: about 5 s for
Feetech, which needs one round trip per id).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from armctl.drivers.base import ServoBus
from armctl.models.errors import ArmError, CommError, ConfigError
from armctl.drivers.link import Link
from armctl.drivers.packets import INST_PING, DynamixelPackets, Vendor
from armctl.drivers.tables import (
    DYNAMIXEL_BAUD,
    DYNAMIXEL_MODELS,
    FEETECH_BAUD,
    FEETECH_MODELS,
    Reg,
    Register,
    model_key_by_number,
)

VENDORS: tuple[Vendor, ...] = ("dynamixel", "feetech")

# Baud rates to try, most likely first (the factory rate: STS/SCS ship at 1 Mbit/s, X-series at 57600;
# then the fast ones).
DEFAULT_BAUDS: dict[Vendor, tuple[int, ...]] = {
    "dynamixel": (57_600, 1_000_000, 115_200, 2_000_000, 3_000_000, 4_000_000, 9_600),
    "feetech": (1_000_000, 500_000, 250_000, 128_000, 115_200, 76_800, 57_600, 38_400),
}
BAUD_VALUES: dict[Vendor, dict[int, int]] = {"dynamixel": dict(DYNAMIXEL_BAUD), "feetech": dict(FEETECH_BAUD)}

_FEETECH_FIRMWARE_BYTES = 2  # Firmware major at its address, minor after it (STS/SCS memory tables)


class ProvisionError(ArmError):
    """A scan or setup that cannot go ahead as asked (no servo, several servos, wrong model)."""


@dataclass(frozen=True)
class FoundServo:
    """A servo that answered: vendor, id, baud [bit/s], model number and key (None if unknown),
    firmware version as text, protocol ("2.0", "sts" little-endian or "scs" big-endian)."""

    vendor: Vendor
    id: int
    baud: int
    model_number: int
    model: str | None
    firmware: str | None
    protocol: str

    @property
    def model_name(self) -> str:
        """The model as a user reads it: "<model key> (<model number>)", or "model <number>" when the tables do not know it."""
        return f"{self.model} ({self.model_number})" if self.model else f"model {self.model_number}"

    def as_dict(self) -> dict[str, Any]:
        return {
            "vendor": self.vendor, "id": self.id, "baud": self.baud, "model": self.model,
            "model_number": self.model_number, "firmware": self.firmware, "protocol": self.protocol,
        }


@dataclass
class ScanReport:
    """What a scan found, in (vendor, baud, id) order; elapsed [s]; notes for the user."""

    servos: list[FoundServo] = field(default_factory=list)
    elapsed: float = 0.0
    notes: list[str] = field(default_factory=list)
    bauds: dict[Vendor, tuple[int, ...]] = field(default_factory=dict)


# (vendor, baud, fraction done of this vendor's scan, servos found so far)
Progress = Callable[[str, int, float, int], None]


# ----------------------------------------------------------------- identify
def _ping(link: Link, servo_id: int, *, slow: bool = False) -> FoundServo | None:
    """Unicast ping; on an answer, identify the servo (model number, firmware)."""
    if link.vendor == "dynamixel":
        reply = link.transact(servo_id, INST_PING, [], 3, slow=slow)
        return None if reply is None else _dxl_found(link, servo_id, reply.params)
    reply = link.transact(servo_id, INST_PING, [], 0, slow=slow)
    return None if reply is None else _feetech_identify(link, servo_id)


def _dxl_found(link: Link, servo_id: int, params: bytes) -> FoundServo | None:
    """The servo a Dynamixel ping reply's parameters name (model number, firmware), None if malformed."""
    assert link.baud is not None
    model = DynamixelPackets.ping_model(params)
    if model is None:
        return None
    number, firmware = model
    return FoundServo("dynamixel", servo_id, link.baud, number, model_key_by_number("dynamixel", number),
                      str(firmware), "2.0")


def _feetech_identify(link: Link, servo_id: int) -> FoundServo:
    """Model number (little-endian on STS, big-endian on SCS: whichever is a known model) and firmware."""
    assert link.baud is not None
    number_reg = _register("feetech", Reg.MODEL_NUMBER)
    raw = link.read(servo_id, number_reg.address, number_reg.size)
    le, be = raw[0] | (raw[1] << 8), (raw[0] << 8) | raw[1]
    sts = {m.model_number: k for k, m in FEETECH_MODELS.items() if not m.big_endian}
    scs = {m.model_number: k for k, m in FEETECH_MODELS.items() if m.big_endian}
    if le in sts:
        number, key, protocol = le, sts[le], "sts"
    elif be in scs:
        number, key, protocol = be, scs[be], "scs"
    else:
        number, key, protocol = le, None, "sts"
    try:
        fw = link.read(servo_id, _register("feetech", Reg.FIRMWARE).address, _FEETECH_FIRMWARE_BYTES)
        firmware: str | None = f"{fw[0]}.{fw[1]}"
    except CommError:
        firmware = None
    return FoundServo("feetech", servo_id, link.baud, number, key, firmware, protocol)


def _register(vendor: Vendor, reg: Reg, protocol: str | None = None) -> Register:
    """``reg`` as every model of ``vendor`` has it (Feetech: of the ``protocol`` series, "sts" or "scs",
    if given): what can be used before the servo's model is known."""
    table = DYNAMIXEL_MODELS if vendor == "dynamixel" else FEETECH_MODELS
    regs = {m.reg(reg) for m in table.values() if protocol is None or m.big_endian == (protocol == "scs")}
    if len(regs) != 1:
        raise ConfigError(f"{vendor} servo models disagree on {reg.value}: {sorted(r.address for r in regs)}")
    return regs.pop()


def _open(port: str, vendor: Vendor) -> Link:
    return Link(port, vendor)


def _check_vendor(vendor: str) -> Vendor:
    if vendor not in VENDORS:
        raise ConfigError(f"vendor must be one of {', '.join(VENDORS)}, got {vendor!r}")
    return vendor  # type: ignore[return-value]


def check_bauds(vendor: Vendor, bauds: Iterable[int] | None) -> tuple[int, ...]:
    """The rates to try for ``vendor`` (default: all it supports, most likely first); ConfigError on a bad one."""
    if bauds is None:
        return DEFAULT_BAUDS[vendor]
    out = tuple(int(b) for b in bauds)
    bad = [b for b in out if b not in BAUD_VALUES[vendor]]
    if bad:
        raise ConfigError(
            f"{bad[0]} is not a {vendor} baud rate; one of {', '.join(map(str, sorted(BAUD_VALUES[vendor])))}"
        )
    return out


def check_ids(ids: Iterable[int]) -> tuple[int, ...]:
    out = tuple(sorted(set(int(i) for i in ids)))
    if not out or out[0] < 0 or out[-1] > 252:
        raise ConfigError(f"servo ids must be within 0..252, got {', '.join(map(str, out)) or 'none'}")
    return out


# ----------------------------------------------------------------- scan
def scan(
    port: str,
    vendors: Sequence[str] = VENDORS,
    ids: Iterable[int] = range(0, 21),
    bauds: Iterable[int] | None = None,
    *,
    progress: Progress | None = None,
) -> ScanReport:
    """Every servo answering on ``port``: for each vendor, each baud rate and each id in ``ids``.

    ``bauds`` applies to every vendor asked (default: each vendor's own list).
    Raises PortError if the port cannot be opened; a silent bus is an empty report.
    """
    t0 = time.monotonic()
    wanted = check_ids(ids)
    report = ScanReport()
    for v in vendors:
        vendor = _check_vendor(v)
        rates = check_bauds(vendor, bauds) if bauds is not None else DEFAULT_BAUDS[vendor]
        report.bauds[vendor] = rates
        with _open(port, vendor) as link:
            for k, baud in enumerate(rates):
                found = _scan_baud(link, baud, wanted, lambda f, k=k, baud=baud: progress(
                    vendor, baud, (k + f) / len(rates), len(report.servos)) if progress else None)
                report.servos.extend(found)
                if progress:
                    progress(vendor, baud, (k + 1) / len(rates), len(report.servos))
    seen: dict[tuple[str, int], list[int]] = {}
    for s in report.servos:
        seen.setdefault((s.vendor, s.id), []).append(s.baud)
    for (vendor, sid), rates in seen.items():
        if len(rates) > 1:
            report.notes.append(f"{vendor} id {sid} answers at {', '.join(map(str, rates))} baud: "
                                "several servos share the id (each at its own rate)")
    report.elapsed = time.monotonic() - t0
    return report


def _scan_baud(link: Link, baud: int, ids: tuple[int, ...], step: Callable[[float], None]) -> list[FoundServo]:
    link.set_baud(baud)
    found: dict[int, FoundServo] = {}
    if link.vendor == "dynamixel":
        frames, _ = link.broadcast_ping(max(ids))
        for sid, params in frames:
            s = None if sid in found else _dxl_found(link, sid, params)
            if s is not None:
                found[sid] = s
        step(0.5)
        if found:  # the broadcast may have lost one under load: ask the silent ids in range once
            for sid in ids:
                if sid not in found:
                    s = _ping(link, sid, slow=True)
                    if s is not None:
                        found[sid] = s
    else:
        silent = []
        for n, sid in enumerate(ids):
            s = _ping(link, sid)
            if s is None:
                silent.append(sid)
            else:
                found[sid] = s
            step((n + 1) / len(ids) * (0.8 if found else 1.0))
        if found:
            for sid in silent:
                s = _ping(link, sid, slow=True)
                if s is not None:
                    found[sid] = s
    return [found[i] for i in sorted(found)]


# ----------------------------------------------------------------- setup
@dataclass(frozen=True)
class SetupResult:
    """The servo as found and as it answers now; changed: whether anything was written."""

    before: FoundServo
    after: FoundServo
    changed: bool
    elapsed: float


def find_single(
    port: str,
    vendor: str,
    *,
    ids: Iterable[int] = range(0, 21),
    bauds: Iterable[int] | None = None,
    progress: Progress | None = None,
) -> FoundServo:
    """The one servo connected to ``port``; ProvisionError naming what answered if there are none or several.

    Each rate gets a broadcast ping (a single servo answers it on either
    brand; several garble each other or answer one after the other), then
    the ids in ``ids`` one by one wherever anything answered, to name them.
    """
    v = _check_vendor(vendor)
    wanted = check_ids(ids)
    rates = check_bauds(v, bauds)
    answers: list[FoundServo] = []
    problems: list[str] = []
    with _open(port, v) as link:
        for k, baud in enumerate(rates):
            link.set_baud(baud)
            frames, corrupt = link.broadcast_ping(max(wanted))
            if progress:
                progress(v, baud, (k + 1) / len(rates), len(answers))
            if not frames and not corrupt:
                continue
            named = {s.id: s for s in _scan_baud(link, baud, wanted, lambda f: None)}
            for sid, params in frames:
                if sid not in named:
                    s = _ping(link, sid, slow=True)
                    if s is not None:
                        named[sid] = s
            answers.extend(named.values())
            ids_seen = [sid for sid, _ in frames]
            for sid in sorted({i for i in ids_seen if ids_seen.count(i) > 1}):
                problems.append(f"id {sid} answers {ids_seen.count(sid)} times at {baud} baud (servos sharing the id)")
            if corrupt:
                problems.append(f"garbled replies at {baud} baud (servos answering at once)")
    where = f"{port} ({vendor}, ids {wanted[0]}-{wanted[-1]}, {len(rates)} baud rates)"
    if not answers and not problems:
        raise ProvisionError(
            f"no servo answers on {where}: check its power and cable (servo on its own on the bus), "
            "or widen the search with --ids 0-252"
        )
    if len(answers) > 1 or problems:
        listed = [f"id {s.id} ({s.model_name}) at {s.baud}" for s in answers]
        raise ProvisionError(
            f"more than one servo answers on {port}: {'; '.join(listed + problems)}; connect only the servo to set up"
        )
    return answers[0]


def setup_servo(
    port: str,
    vendor: str,
    new_id: int,
    new_baud: int | None = None,
    *,
    expect_model: str | None = None,
    ids: Iterable[int] = range(0, 21),
    bauds: Iterable[int] | None = None,
    progress: Progress | None = None,
) -> SetupResult:
    """Give the one servo on ``port`` the id ``new_id`` and baud rate ``new_baud`` [bit/s] (None: keep its rate).

    Refuses (ProvisionError) if no servo or several answer, or if it is not an
    ``expect_model`` (model key, e.g. "sts3215"). EEPROM is written with torque
    off; Feetech servos get Lock = 0 before and Lock = 1 after, so the values
    survive a power cycle. The result is verified by pinging the new id at the
    new rate; CommError if it does not answer there.
    """
    t0 = time.monotonic()
    v = _check_vendor(vendor)
    if not 0 <= int(new_id) <= 252:
        raise ConfigError(f"--id must be within 0..252, got {new_id}")
    if new_baud is not None:
        check_bauds(v, [new_baud])
    before = find_single(port, v, ids=ids, bauds=bauds, progress=progress)
    if expect_model is not None and before.model != expect_model:
        raise ProvisionError(
            f"the servo on {port} (id {before.id} at {before.baud}) is a {before.model_name}, "
            f"not a {expect_model}: connect the right servo or check --arm/--joint"
        )
    baud = before.baud if new_baud is None else int(new_baud)
    if before.id == new_id and before.baud == baud:
        return SetupResult(before, before, False, time.monotonic() - t0)
    def addr(reg: Reg) -> int:
        return _register(v, reg, before.protocol).address

    with _open(port, v) as link:
        link.set_baud(before.baud)
        link.write(before.id, addr(Reg.TORQUE_ENABLE), [0], what="torque enable")
        if v == "feetech":
            link.write(before.id, addr(Reg.LOCK), [0], what="lock")
        sid = before.id
        if new_id != sid:
            link.write(sid, addr(Reg.ID), [int(new_id)], what="id")
            sid = int(new_id)
        if baud != before.baud:
            try:
                link.write(sid, addr(Reg.BAUD_RATE), [BAUD_VALUES[v][baud]], what="baud rate", retry=False)
            except CommError:
                pass  # the acknowledgement may already come at the new rate: the ping below tells
            link.set_baud(baud)
        if v == "feetech":
            link.write(sid, addr(Reg.LOCK), [1], what="lock")
        after = None
        for k in range(5):
            after = _ping(link, sid, slow=k > 0)
            if after is not None:
                break
            time.sleep(0.02)
    if after is None:
        raise CommError(
            f"after the setup, no servo answers as id {new_id} at {baud} baud on {port}; "
            f"run armctl scan --port {port} to see where it is",
            servo_id=int(new_id), register="id", attempts=5,
        )
    return SetupResult(before, after, True, time.monotonic() - t0)


# ----------------------------------------------------------------- raw reads
def read_raw_positions(bus: ServoBus, samples: int = 1) -> np.ndarray:
    """Present Position of every servo of an open serial bus in raw ticks (no calibration), bus order.

    With ``samples`` > 1 the median of that many reads per servo is taken.
    Raises ConfigError for a bus without registers (the simulation).
    """
    reader = getattr(bus, "read_register", None)
    if reader is None:
        raise ConfigError(f"{type(bus).__name__} has no raw registers: raw positions need a serial bus (--port)")
    ids = bus.ids
    reads = np.array([[int(reader(i, Reg.PRESENT_POSITION)) for i in ids] for _ in range(max(1, samples))])
    return np.rint(np.median(reads, axis=0)).astype(np.int64)

