"""The servo-bus interface the controller sees.

Everything above this boundary is SI: positions [rad], velocities [rad/s],
loads [N·m] or as a signed fraction of stall where the servo only reports that.
Ticks, raw registers and vendor result codes stay inside the implementations
(``drivers/dynamixel.py``, ``drivers/feetech.py``, ``drivers/sim.py``).

A bus is used as a context manager::

    with FeetechBus(port, servos) as bus:       # open() = handshake
        q = bus.read_positions()                # shape (n,) [rad]
        bus.torque(True)                        # goal = present first: no jump
        bus.write_goals(q + 0.1)                # refused if outside limits
    # close() applies the exit policy (hold / torque off / rest then off)
"""

from __future__ import annotations

import abc
import contextlib
import enum
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import ClassVar, TypedDict, TypeVar

import numpy as np
from numpy.typing import ArrayLike

from armctl.drivers.calibration import JointCalibration
from armctl.models.errors import (
    ArmError,
    CommError,
    LimitError,
    NotConnectedError,
    PortError,
)

T = TypeVar("T")


class ExitPolicy(enum.Enum):
    """What ``close()`` does with the arm."""

    HOLD = "hold"  # leave torque on at the present position
    TORQUE_OFF = "torque-off"  # disable torque (the arm may fall)
    REST = "rest"  # move to the rest pose, then disable torque


@dataclass(frozen=True)
class ServoSpec:
    """One joint's servo on the bus, as the controller configured it.

    ``model`` is a lower-case servo model key such as ``"sts3215"``,
    ``"xl430-w250"``; ``calibration`` maps ticks to radians and holds the limits.
    """

    joint: str
    id: int
    model: str
    calibration: JointCalibration


@dataclass(frozen=True)
class JointState:
    """Present state of every joint, in bus order.

    positions: shape (n,) [rad]; velocities: shape (n,) [rad/s] or None;
    loads: shape (n,) signed fraction of the servo's maximum torque, or None.
    """

    positions: np.ndarray
    velocities: np.ndarray | None = None
    loads: np.ndarray | None = None


@dataclass(frozen=True)
class ServoStatus:
    """Health of one servo: decoded hardware error words, voltage [V], temperature [°C]."""

    joint: str
    id: int
    errors: tuple[str, ...] = ()
    voltage: float | None = None
    temperature: float | None = None
    torque_enabled: bool | None = None

    @property
    def ok(self) -> bool:
        return not self.errors


@dataclass(frozen=True)
class Sample:
    """One control tick's read of the state (``ServoBus.sample``).

    state: as ``read_state()`` returns it, NaN for a servo that sent no valid
    state this time; fresh: shape (n,) bool, which servos did; error: why some
    did not (None when all did).
    """

    state: JointState
    fresh: np.ndarray
    error: CommError | None = None


@dataclass
class BusStats:
    """Counters a driver keeps while open (reported after a move)."""

    transactions: int = 0
    retries: int = 0
    failures: int = 0
    by_kind: dict[str, int] = field(default_factory=dict)


@dataclass(frozen=True)
class RetryPolicy:
    """Bounded retries: at most ``attempts`` tries and ``budget`` seconds (monotonic).

    The budget bounds the whole retry loop, waits for replies included: a
    driver cuts each attempt's reply timeout to the budget that is left (a
    silent servo costs ``budget`` plus a few milliseconds, not ``attempts``
    full SDK timeouts). ``silence`` [s] bounds something else: how long a
    servo may go without fresh data during a move (``controller.loop``), where
    each control tick reads once with a short budget of its own. The budget
    is for everything outside a move, where nothing moves while a transaction
    is retried (handshake, configuration, torque, status).
    """

    attempts: int = 6
    budget: float = 0.30  # [s] per transaction outside a move: several SDK reply timeouts (~34 ms each)
    silence: float = 0.10  # [s]: a servo silent in a move is named within ~0.1 s of its last answer


class BusOptions(TypedDict, total=False):
    """The keyword options of :class:`ServoBus` (``**options: Unpack[BusOptions]`` in implementations)."""

    exit_policy: ExitPolicy
    rest_pose: ArrayLike | None
    retry: RetryPolicy


class ServoBus(abc.ABC):
    """Abstract servo bus: one implementation per vendor, plus the simulation."""

    limit_margin: float = 0.05  # [rad or m] how far outside its limits a joint may rest for torque on
    reboots: ClassVar[bool] = True  # False: the servos have no reboot instruction (reboot() only checks errors)

    def __init__(
        self,
        servos: Sequence[ServoSpec],
        *,
        exit_policy: ExitPolicy = ExitPolicy.HOLD,
        rest_pose: ArrayLike | None = None,
        retry: RetryPolicy = RetryPolicy(),
    ) -> None:
        if not servos:
            raise ValueError("servos: at least one servo is needed")
        self.servos = tuple(servos)
        self.exit_policy = exit_policy
        self.rest_pose = None if rest_pose is None else np.asarray(rest_pose, dtype=float)
        self.retry_policy = retry
        self.stats = BusStats()
        self._deadline: float | None = None  # monotonic end of the running retry loop's budget [s]
        self._open = False
        self.lower = np.array([s.calibration.lower for s in self.servos])
        self.upper = np.array([s.calibration.upper for s in self.servos])

    # ----------------------------------------------------------------- names
    @property
    def joint_names(self) -> tuple[str, ...]:
        return tuple(s.joint for s in self.servos)

    @property
    def ids(self) -> tuple[int, ...]:
        return tuple(s.id for s in self.servos)

    @property
    def is_open(self) -> bool:
        return self._open

    # ------------------------------------------------------------- lifecycle
    def open(self) -> "ServoBus":
        """Open the port and handshake (ping every id, check models)."""
        self._connect()
        self._open = True
        return self

    def close(self) -> None:
        """Apply the exit policy (best effort) and release the port; idempotent."""
        if not self._open:
            return
        try:
            if self.exit_policy is ExitPolicy.TORQUE_OFF:
                self.torque(False)
            elif self.exit_policy is ExitPolicy.REST and self.rest_pose is not None:
                self._go_rest()
                self.torque(False)
        except ArmError:
            pass
        finally:
            self._open = False
            self._disconnect()

    def __enter__(self) -> "ServoBus":
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _require_open(self) -> None:
        if not self._open:
            raise NotConnectedError(f"{type(self).__name__} is not open: use it as a context manager or call open()")

    # ------------------------------------------------------------ commanding
    def read_positions(self) -> np.ndarray:
        """Present joint positions, shape (n,) [rad]."""
        return self.read_state().positions

    def read_state(self) -> JointState:
        """Present positions (and velocities/loads where reported)."""
        self._require_open()
        return self._read_state()

    def write_goals(self, q: ArrayLike) -> None:
        """Command goal positions, shape (n,) [rad]; refuses (LimitError) anything outside limits."""
        self._require_open()
        q = np.asarray(q, dtype=float)
        if q.shape != (len(self.servos),):
            raise ValueError(f"q: expected shape ({len(self.servos)},), got {q.shape}")
        if not np.all(np.isfinite(q)):
            raise ValueError("q: goal positions must be finite")
        bad = np.flatnonzero((q < self.lower - 1e-9) | (q > self.upper + 1e-9))
        if bad.size:
            i = int(bad[0])
            raise LimitError(
                f"goal {q[i]:.4f} rad for joint {self.servos[i].joint!r} (id {self.servos[i].id}) "
                f"is outside its limits [{self.lower[i]:.4f}, {self.upper[i]:.4f}] rad; nothing was sent"
            )
        self._write_goals(q)

    def torque(self, enabled: bool) -> None:
        """Torque on/off for every servo. On sets goal = present first, so no joint jumps.

        A servo whose torque is on already keeps its goal: a servo under load holds
        short of its goal (P-only position loops sag), and re-targeting it to where
        it sags would drop the joint by its sag once more. A released joint resting
        more than ``limit_margin`` outside its limits is refused (LimitError, nothing
        sent) instead of being snapped onto the nearest limit.
        """
        self._require_open()
        if enabled:
            present = self.read_positions()
            held = self._held_goals()
            released = np.ones(len(self.servos), dtype=bool) if held is None else ~np.isfinite(held)
            self._refuse_outside_limits(present, released)
            goals = np.clip(present, self.lower, self.upper)
            if held is not None:
                goals = np.where(released, goals, np.clip(held, self.lower, self.upper))
            self._write_goals(goals)
        self._set_torque(enabled)

    def _refuse_outside_limits(self, present: np.ndarray, released: np.ndarray) -> None:
        """LimitError (nothing sent) if a released joint rests more than ``limit_margin`` outside its limits.

        Its goal would be the nearest limit, and the servo would snap there at
        full speed the moment torque comes on.
        """
        past = np.maximum(self.lower - present, present - self.upper)
        bad = np.flatnonzero(released & (past > self.limit_margin))
        if bad.size:
            i = int(bad[np.argmax(past[bad])])
            s = self.servos[i]
            raise LimitError(
                f"joint {s.joint!r} (id {s.id}) rests at {present[i]:.3f}, {past[i]:.3f} outside its limits "
                f"[{self.lower[i]:.3f}, {self.upper[i]:.3f}]: torque on would snap it there at full speed, so "
                "torque stays off; move it inside its range by hand, or widen the calibrated limits"
            )

    def sample(self, budget: float) -> Sample:
        """One bounded read of the state for a control tick: what arrives valid within ``budget`` [s].

        A servo whose reply is lost, corrupt, short or late this time is a
        missed sample (NaN, ``fresh`` False), not an exception: the caller
        decides how long it may go without fresh data. ServoFault and PortError
        are raised as from ``read_state()``.
        """
        self._require_open()
        return self._sample(budget)

    @contextlib.contextmanager
    def retry_budget(self, seconds: float) -> Iterator[None]:
        """Inside the block every retry loop ends after at most ``seconds`` [s] (a control tick's share)."""
        policy = self.retry_policy
        self.retry_policy = RetryPolicy(policy.attempts, min(policy.budget, seconds))
        try:
            yield
        finally:
            self.retry_policy = policy

    def end_stream(self) -> None:
        """The stream of goals has ended on purpose and the servos are to hold the last one (a move that
        settled or was stopped): drivers that guard a stream (the Dynamixel Bus Watchdog) stand down."""
        self._require_open()
        self._end_stream()

    def _end_stream(self) -> None:
        """Nothing to do for a bus that does not guard its streams."""

    def set_current_limit(self, i: int, fraction: float) -> bool:
        """Bound servo i's output torque to ``fraction`` of its stall torque with the servo's own current loop.

        Dynamixel X servos with a current sensor do it in current-based position mode (Operating Mode 5,
        Goal Current bounding the position loop's demand; e-Manual "Operating Mode(11)"). Returns False,
        sending nothing, where the servo has no current loop (Feetech STS, XL430): the caller bounds the
        torque by how far its goal leads the joint.
        """
        self._require_open()
        if not 0.0 < fraction <= 1.0:
            raise ValueError(f"fraction must be in (0, 1], got {fraction!r}")
        return self._set_current_limit(i, fraction)

    def _set_current_limit(self, i: int, fraction: float) -> bool:
        return False

    def held_goals(self) -> np.ndarray | None:
        """Goals [rad] the servos hold now, NaN where torque is off, shape (n,); None if the bus cannot tell."""
        self._require_open()
        return self._held_goals()

    def status(self) -> list[ServoStatus]:
        """Health of every servo (hardware error words, voltage, temperature)."""
        self._require_open()
        return self._status()

    def poll_status(self, budget: float) -> list[ServoStatus]:
        """Health of the servos that answer within ``budget`` [s]: one bounded read for a control tick.

        A servo whose reply is lost, corrupt, short or late this time is left out
        (no CommError): the caller asks again, and bounds how long a servo may go
        without fresh data by its state reads. The errors and torque are read;
        voltage and temperature may be None. PortError is raised.
        """
        self._require_open()
        return self._poll_status(budget)

    def reboot(self, ids: Sequence[int] | None = None) -> None:
        """Reboot servos (clears latched hardware errors) and bring them back as they were.

        Each rebooted servo gets goal = present and its torque back where it was
        on, so a holding arm does not drop (a servo stopped by a shutdown error
        had its torque off already, and keeps it off). Where ``reboots`` is
        False there is no reboot instruction: a latched error raises ServoFault
        naming the remedy (a power cycle), and nothing is sent.
        """
        self._require_open()
        self._reboot(self.ids if ids is None else tuple(ids))

    def fault_remedy(self, ids: Sequence[int]) -> str:
        """What clears a latched hardware error on servos ``ids``: the command to run, as a user types it."""
        return f"clear it with a reboot (armctl reboot {' '.join(map(str, ids))})"

    # --------------------------------------------------------------- retries
    def _retry(self, what: str, fn: Callable[[], T], *, servo_id: int | None = None, register: str | None = None) -> T:
        """Run ``fn`` with bounded retries (:func:`retrying`, the retry policy's count and budget), counted
        in ``stats``; the drivers cut each attempt's reply timeout to ``self._deadline`` meanwhile."""
        policy = self.retry_policy
        deadline = time.monotonic() + policy.budget
        outer = self._deadline
        self._deadline = deadline if outer is None else min(outer, deadline)  # drivers cut reply timeouts to it
        try:
            return retrying(policy, what, lambda _attempt: fn(), stats=self.stats, servo_id=servo_id,
                            register=register, deadline=deadline)
        finally:
            self._deadline = outer

    def _go_rest(self) -> None:
        """Move to the rest pose (implementations may override with a smooth path)."""
        assert self.rest_pose is not None
        self.write_goals(np.clip(self.rest_pose, self.lower, self.upper))

    # ------------------------------------------------ implementation hooks
    @abc.abstractmethod
    def _connect(self) -> None:
        """Open the port, handshake; raise PortError / HandshakeError."""

    @abc.abstractmethod
    def _disconnect(self) -> None:
        """Release the port (never raises)."""

    @abc.abstractmethod
    def _read_state(self) -> JointState: ...

    @abc.abstractmethod
    def _write_goals(self, q: np.ndarray) -> None:
        """q is already validated against the limits [rad]."""

    @abc.abstractmethod
    def _set_torque(self, enabled: bool) -> None: ...

    def _sample(self, budget: float) -> Sample:
        """All or nothing: ``_read_state()`` with its retries cut to ``budget`` (serial drivers keep what came)."""
        n = len(self.servos)
        try:
            with self.retry_budget(budget):
                state = self._read_state()
        except PortError:
            raise
        except CommError as e:
            self.stats.retries += 1  # the next tick reads again
            return Sample(JointState(np.full(n, np.nan), np.full(n, np.nan), np.full(n, np.nan)), np.zeros(n, bool), e)
        return Sample(state, np.ones(n, dtype=bool))

    def _poll_status(self, budget: float) -> list[ServoStatus]:
        """All or nothing: ``_status()`` with its retries cut to ``budget`` (serial drivers keep who answered)."""
        try:
            with self.retry_budget(budget):
                return self._status()
        except PortError:
            raise
        except CommError:
            self.stats.retries += 1  # the next tick asks again
            return []

    def _held_goals(self) -> np.ndarray | None:
        """Goals [rad] of the servos whose torque is on, NaN where it is off, shape (n,); None: unknown."""
        return None

    @abc.abstractmethod
    def _status(self) -> list[ServoStatus]: ...

    @abc.abstractmethod
    def _reboot(self, ids: tuple[int, ...]) -> None: ...


def retrying(
    policy: RetryPolicy,
    what: str,
    fn: Callable[[int], T],
    *,
    stats: BusStats | None = None,
    servo_id: int | None = None,
    register: str | None = None,
    deadline: float | None = None,
) -> T:
    """Run ``fn(attempt)`` (attempt 1, 2, ...) until it returns, at most ``policy.attempts`` times and until
    ``deadline`` (default: ``policy.budget`` from now) [monotonic s]; the one retry loop of the drivers.

    ``fn`` raises ``CommError`` on a failed transaction; after the last attempt the error is re-raised
    naming servo, register and attempts. A PortError (the port is gone) is never retried.
    """
    stats = BusStats() if stats is None else stats
    deadline = time.monotonic() + policy.budget if deadline is None else deadline
    attempt = 0
    while True:
        attempt += 1
        stats.transactions += 1
        try:
            return fn(attempt)
        except PortError:
            stats.failures += 1  # the port is gone (adapter unplugged, bus closed): no retry helps
            raise
        except CommError as e:
            stats.by_kind[what] = stats.by_kind.get(what, 0) + 1
            if attempt >= policy.attempts or time.monotonic() >= deadline:
                stats.failures += 1
                sid = e.servo_id if e.servo_id is not None else servo_id
                reg = e.register or register
                who = f"servo {sid}" if sid is not None else "the bus"
                raise CommError(
                    f"{what} failed on {who}"
                    + (f" (register {reg})" if reg else "")
                    + f" after {attempt} attempt{'s' if attempt > 1 else ''}: {e}",
                    servo_id=sid,
                    register=reg,
                    attempts=attempt,
                ) from e
            stats.retries += 1
