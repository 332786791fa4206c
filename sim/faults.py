"""Fault injection for the virtual servo bus.

A fault is written as ``KIND[:key=value]...`` (command line ``--fault``, or
the control channel), e.g. ``silent:id=3:after=1.5`` or
``drop:id=2:packet=read:p=0.2:seed=7``.

Kinds that act on a servo's replies (the instruction itself is carried out):

- ``drop``      the reply never comes (client times out)
- ``corrupt``   the reply's last byte (CRC / checksum) is flipped
- ``truncate``  the reply loses its last ``bytes`` bytes (default: half)
- ``delay``     the reply comes ``ms`` later (default 10 ms: inside the client's timeout)
- ``late``      the reply comes ``ms`` later (default 100 ms: after the client gave up)
- ``stray``     ``bytes`` random bytes (default 3) go on the wire before the reply
- ``errbit``    the reply's status byte says ``error`` (default ``overload``) though the servo has none,
                its checksum made valid: a frame garbled the one way in 256 that Feetech's one-byte
                checksum passes (the servo's error register, read again, shows nothing)

Kinds that act on the servo:

- ``lost``      the instruction does not reach the servo (not carried out, no reply)
- ``silent``    the servo answers nothing and does nothing while the fault is active
- ``hwerror``   once, at ``after``: latch ``error`` (default ``overload``) in the servo
- ``vanish``    once, at ``after``: the whole bus disappears (the pty is closed)

Keys: ``id`` (servo id 0..253; default any), ``packet`` (packet kind such as
``ping``, ``read``, ``write``, ``sync_read``, ``sync_write``,
``fast_sync_read``, ``bulk_read``; default any), ``p`` (probability per
matching packet, 0..1, default 1), ``seed`` (for ``p`` and stray bytes,
default 0), ``after`` / ``until`` [s] (window, measured from when the fault
is installed; default from 0 on, for ever), ``count`` (at most this many
times, >= 1), ``ms`` (>= 0), ``bytes`` (>= 1), ``error`` (one of the
firmware's error words, :data:`sim.firmware.ERRORS`).

Each kind takes only the keys that mean something for it (:data:`KEYS`);
:meth:`FaultSpec.parse` refuses any other key, a key given twice and any
value out of range with one line naming what is wrong and what is valid, so
a bad spec is refused when the bus starts (or when it is injected), never
later in the wire thread.
"""

from __future__ import annotations

import enum
import math
import random
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

from armctl.sim.firmware import ERRORS


class FaultKind(enum.Enum):
    DROP = "drop"
    CORRUPT = "corrupt"
    TRUNCATE = "truncate"
    DELAY = "delay"
    LATE = "late"
    STRAY = "stray"
    ERRBIT = "errbit"
    LOST = "lost"
    SILENT = "silent"
    HWERROR = "hwerror"
    VANISH = "vanish"


REPLY_KINDS = frozenset({FaultKind.DROP, FaultKind.CORRUPT, FaultKind.TRUNCATE, FaultKind.DELAY,
                         FaultKind.LATE, FaultKind.STRAY, FaultKind.ERRBIT})
SCHEDULED_KINDS = frozenset({FaultKind.HWERROR, FaultKind.VANISH})
PACKET_KINDS = frozenset({"ping", "read", "write", "reg_write", "action", "factory_reset", "reboot", "clear",
                          "sync_read", "sync_write", "fast_sync_read", "bulk_read", "bulk_write",
                          "fast_bulk_read", "unknown"})
_DEFAULT_MS = {FaultKind.DELAY: 10.0, FaultKind.LATE: 100.0}
MAX_SERVO_ID = 253  # Feetech ids go to 253, Dynamixel to 252; 254 is broadcast on both

_MATCH = ("id", "packet", "p", "seed", "after", "until", "count")
KEYS: dict[FaultKind, tuple[str, ...]] = {
    FaultKind.DROP: _MATCH,
    FaultKind.CORRUPT: _MATCH,
    FaultKind.TRUNCATE: _MATCH + ("bytes",),
    FaultKind.DELAY: _MATCH + ("ms",),
    FaultKind.LATE: _MATCH + ("ms",),
    FaultKind.STRAY: _MATCH + ("bytes",),
    FaultKind.ERRBIT: _MATCH + ("error",),
    FaultKind.LOST: _MATCH,
    FaultKind.SILENT: ("id", "after", "until"),
    FaultKind.HWERROR: ("id", "after", "error"),
    FaultKind.VANISH: ("after",),
}
"""The keys each fault kind takes (``KIND:key=value``)."""


@dataclass(frozen=True)
class FaultSpec:
    """One fault: what, on which servo / packet kind, how often, when.

    after / until [s] from installation; ms [ms] for delay / late; nbytes for
    stray / truncate (0: the kind's default); error: a firmware error word.
    """

    kind: FaultKind
    servo_id: int | None = None
    packet: str | None = None
    p: float = 1.0
    seed: int = 0
    after: float = 0.0
    until: float = math.inf
    count: int | None = None
    ms: float | None = None
    nbytes: int = 0
    error: str = "overload"

    def __post_init__(self) -> None:
        if self.servo_id is not None and not 0 <= self.servo_id <= MAX_SERVO_ID:
            raise ValueError(f"fault id must be a servo id 0..{MAX_SERVO_ID}, got {self.servo_id}")
        if not 0.0 <= self.p <= 1.0:  # also refuses nan
            raise ValueError(f"fault probability p must be in [0, 1], got {self.p}")
        if self.packet is not None and self.packet not in PACKET_KINDS:
            raise ValueError(f"unknown packet kind {self.packet!r}; known: {', '.join(sorted(PACKET_KINDS))}")
        if not (math.isfinite(self.after) and 0.0 <= self.after < self.until) or math.isnan(self.until):
            raise ValueError(f"fault window must have 0 <= after < until [s] (after finite), "
                             f"got after={self.after}, until={self.until}")
        if self.count is not None and self.count < 1:
            raise ValueError(f"fault count must be >= 1, got {self.count}")
        if self.ms is not None and not (math.isfinite(self.ms) and self.ms >= 0.0):
            raise ValueError(f"fault ms must be a finite delay >= 0 [ms], got {self.ms}")
        if self.nbytes < 0 or self.nbytes > 65536:
            raise ValueError(f"fault bytes must be in 1..65536, got {self.nbytes}")
        if self.error not in ERRORS:
            raise ValueError(f"unknown servo error {self.error!r}; known errors: {', '.join(ERRORS)}")

    @property
    def delay_ms(self) -> float:
        return self.ms if self.ms is not None else _DEFAULT_MS.get(self.kind, 0.0)

    @classmethod
    def parse(cls, text: str) -> "FaultSpec":
        """Parse ``KIND[:key=value]...``; ``ValueError`` saying what is wrong."""
        parts = [p for p in text.strip().split(":") if p]
        if not parts:
            raise ValueError("empty fault spec; expected KIND[:key=value]..., e.g. silent:id=3:after=1.5")
        try:
            kind = FaultKind(parts[0].lower())
        except ValueError:
            raise ValueError(f"unknown fault kind {parts[0]!r} in {text!r}; "
                             f"known: {', '.join(k.value for k in FaultKind)}") from None
        kw: dict[str, Any] = {}
        conv: dict[str, tuple[str, Callable[[str], Any]]] = {
            "id": ("servo_id", int), "packet": ("packet", str), "p": ("p", float), "seed": ("seed", int),
            "after": ("after", float), "until": ("until", float), "count": ("count", int),
            "ms": ("ms", float), "bytes": ("nbytes", int), "error": ("error", str),
        }
        allowed = KEYS[kind]
        seen: set[str] = set()
        for part in parts[1:]:
            key, sep, value = part.partition("=")
            if not sep or key not in allowed:
                raise ValueError(f"bad fault option {part!r} in {text!r}: {kind.value} takes "
                                 f"{', '.join(allowed)} as key=value")
            if key in seen:
                raise ValueError(f"fault option {key} given twice in {text!r}")
            seen.add(key)
            name, fn = conv[key]
            try:
                kw[name] = fn(value)
            except ValueError:
                what = {int: "an integer", float: "a number"}.get(fn, "a word")  # type: ignore[call-overload]
                raise ValueError(f"bad value for {key} in {text!r}: {value!r} (expected {what})") from None
        if kind in (FaultKind.TRUNCATE, FaultKind.STRAY) and "nbytes" in kw and kw["nbytes"] < 1:
            raise ValueError(f"fault bytes must be >= 1 in {text!r}, got {kw['nbytes']}")
        try:
            return cls(kind=kind, **kw)
        except ValueError as e:
            raise ValueError(f"bad fault {text!r}: {e}") from None

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "FaultSpec":
        """From a JSON object with the same keys as the text form (``kind`` required)."""
        if "spec" in d:
            return cls.parse(str(d["spec"]))
        if "kind" not in d:
            raise ValueError("a fault needs a 'spec' (KIND[:key=value]...) or a 'kind' with its keys")
        text = str(d["kind"]) + "".join(f":{k}={v}" for k, v in d.items() if k != "kind")
        return cls.parse(text)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["kind"] = self.kind.value
        if math.isinf(self.until):
            d["until"] = None
        return d


@dataclass
class _Active:
    spec: FaultSpec
    installed: float
    rng: random.Random
    applied: int = 0
    fired: bool = False


@dataclass(frozen=True)
class WireItem:
    """Bytes to put on the wire ``delay`` [s] after the reply would have gone."""

    delay: float
    data: bytes


@dataclass
class FaultEngine:
    """The active faults of a bus; thread-safe."""

    clock: Callable[[], float] = time.monotonic
    _faults: dict[int, _Active] = field(default_factory=dict)
    _next: int = 1
    _lock: threading.Lock = field(default_factory=threading.Lock)
    applied: dict[str, int] = field(default_factory=dict)

    def install(self, spec: FaultSpec) -> int:
        with self._lock:
            fid = self._next
            self._next += 1
            self._faults[fid] = _Active(spec, self.clock(), random.Random(spec.seed))
            return fid

    def clear(self, fault_id: int | None = None) -> int:
        """Remove one fault (or all); returns how many were removed."""
        with self._lock:
            if fault_id is None:
                n = len(self._faults)
                self._faults.clear()
                return n
            return 1 if self._faults.pop(int(fault_id), None) is not None else 0

    def listing(self) -> list[dict[str, Any]]:
        with self._lock:
            return [dict(id=fid, applied=a.applied, **a.spec.to_dict()) for fid, a in self._faults.items()]

    def _window(self, a: _Active, now: float) -> bool:
        dt = now - a.installed
        if not a.spec.after <= dt < a.spec.until:
            return False
        return a.spec.count is None or a.applied < a.spec.count

    def _matches(self, a: _Active, ids: tuple[int, ...], packet: str, now: float) -> bool:
        s = a.spec
        if s.servo_id is not None and s.servo_id not in ids:
            return False
        if s.packet is not None and s.packet != packet:
            return False
        if not self._window(a, now):
            return False
        return s.p >= 1.0 or a.rng.random() < s.p

    def _count(self, a: _Active) -> None:
        a.applied += 1
        self.applied[a.spec.kind.value] = self.applied.get(a.spec.kind.value, 0) + 1

    def silent(self, servo_id: int) -> bool:
        """True while a ``silent`` fault holds this servo."""
        now = self.clock()
        with self._lock:
            for a in self._faults.values():
                if a.spec.kind is FaultKind.SILENT and a.spec.servo_id in (None, servo_id) and self._window(a, now):
                    return True
        return False

    def lost(self, servo_id: int, packet: str) -> bool:
        """True if this instruction is lost on its way to this servo."""
        now = self.clock()
        with self._lock:
            for a in self._faults.values():
                if a.spec.kind is FaultKind.LOST and self._matches(a, (servo_id,), packet, now):
                    self._count(a)
                    return True
        return False

    def transform(self, ids: tuple[int, ...], packet: str, data: bytes) -> list[WireItem]:
        """What goes on the wire for a reply of servo(s) ``ids``: [] if dropped."""
        now = self.clock()
        items = [WireItem(0.0, data)]
        with self._lock:
            for a in self._faults.values():
                k = a.spec.kind
                if k not in REPLY_KINDS or not self._matches(a, ids, packet, now):
                    continue
                self._count(a)
                if k is FaultKind.DROP:
                    return []
                new: list[WireItem] = []
                for it in items:
                    d = it.data
                    if k is FaultKind.CORRUPT and d:
                        new.append(WireItem(it.delay, d[:-1] + bytes([d[-1] ^ 0xFF])))
                    elif k is FaultKind.TRUNCATE:
                        cut = a.spec.nbytes or max(1, len(d) // 2)
                        new.append(WireItem(it.delay, d[: max(0, len(d) - cut)]))
                    elif k in (FaultKind.DELAY, FaultKind.LATE):
                        new.append(WireItem(it.delay + a.spec.delay_ms / 1000.0, d))
                    elif k is FaultKind.ERRBIT:
                        new.append(WireItem(it.delay, with_error_bit(d, a.spec.error)))
                    elif k is FaultKind.STRAY:
                        junk = bytes(a.rng.randrange(256) for _ in range(a.spec.nbytes or 3))
                        new.append(WireItem(it.delay, junk + d))
                    else:
                        new.append(it)
                items = new
        return items

    def due(self) -> list[FaultSpec]:
        """Scheduled faults (hwerror, vanish) whose time has come; each fires once."""
        now = self.clock()
        out = []
        with self._lock:
            for a in self._faults.values():
                if a.spec.kind in SCHEDULED_KINDS and not a.fired and now - a.installed >= a.spec.after:
                    a.fired = True
                    self._count(a)
                    out.append(a.spec)
        return out


def with_error_bit(data: bytes, error: str) -> bytes:
    """``data`` (a status packet, maybe more bytes after it) with ``error`` signalled in its status byte and
    its CRC/checksum recomputed to pass. Dynamixel Protocol 2.0: the Status Packet's Error field has bit 7
    "Alert" for any hardware error, the error itself is in Hardware Error Status(70) (ROBOTIS e-Manual,
    "Protocol 2.0", Status Packet); Feetech: the status byte holds the error bits (scservo_sdk
    ``getRxPacketError``, :data:`sim.tables.FEETECH_ERROR_BITS`), the checksum is
    ``~(ID + LEN + ERR + PARAMS) & 0xFF`` (one byte). Anything else passes unchanged."""
    from armctl.sim import protocol_dxl, protocol_feetech  # the frame layouts; imported late: they pull in sim.servos
    from armctl.sim.tables import FEETECH_ERROR_BITS

    if data.startswith(protocol_dxl.HEADER) and len(data) >= 11:
        end = 7 + (data[5] | (data[6] << 8))
        out = bytearray(data[:end])
        out[8] |= protocol_dxl.ALERT
        crc = protocol_dxl.crc16(out[:-2])
        out[-2:] = bytes([crc & 0xFF, crc >> 8])
        return bytes(out) + data[end:]
    if data.startswith(protocol_feetech.HEADER) and len(data) >= 6:
        end = 4 + data[3]
        out = bytearray(data[:end])
        out[4] |= 1 << FEETECH_ERROR_BITS[error]
        out[-1] = protocol_feetech.checksum(out[2:-1])
        return bytes(out) + data[end:]
    return data
