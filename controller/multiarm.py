"""Moves of several arms that start and end at the same time: ``together``.

::

    from armctl.controller import connect, together
    with connect("so101", port="/dev/ttyACM0") as left, connect("so101", port="/dev/ttyACM1") as right:
        with together(left, right) as both:       # the moves are collected, not run
            left.move_to([0.20, 0.05, 0.15])
            right.go("home")
        print([r.tip_error for r in both.results])  # run when the block ends: started and ended together

Inside the block each session's move call (``move_to``, ``move_relative``, ``move_joints``, ``go``)
is collected, one per arm. When the block ends, every move is planned from where its arm is, with
every check its command makes (a refusal raises before any arm moves), each arm's torque goes on, the
moves are planned again from where torque on holds the arms, and every trajectory is stretched to
the longest one's duration (slower is always within the limits) so they end together. They start
together: each arm's control loop runs in a thread of its own, released at once. A fault on one arm's
bus stops the others smoothly (they decelerate and hold); the first error is raised once all have
stopped. Ctrl-C stops them all smoothly, then raises KeyboardInterrupt.

Each arm is on its own bus (its own serial port, or its own in-process simulation): arms in one
block do not see each other (no collision check between them).
"""

from __future__ import annotations

import dataclasses
import sys
import threading
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from armctl.controller.session import MoveResult, Session


# While several control loops share the interpreter, its lock changes hands this often [s] (Python's
# default is 5 ms): a loop whose servo reply has arrived waits at most this long for another loop's
# computing, not a fraction of its 10 ms period.
SWITCH_INTERVAL_S = 0.0005


@dataclass
class _Move:
    session: "Session"
    plan: Any  # q_present -> Plan or JointTrajectory (raises on a refusal)
    goal_tip: np.ndarray | None
    label: str


class Together:
    """A ``together`` block; ``results``: one ``MoveResult`` per collected move, in the order collected."""

    def __init__(self, *sessions: "Session") -> None:
        if not sessions:
            raise ValueError("together needs at least one arm's session")
        if len({id(s) for s in sessions}) != len(sessions):
            raise ValueError("together: each session once")
        self.sessions = sessions
        self.moves: list[_Move] = []
        self.results: list["MoveResult"] = []

    def __enter__(self) -> "Together":
        for s in self.sessions:
            s._require_open()
            if s._together is not None:
                raise ValueError(f"the {s.arm.config.name} session is in another together block already")
        for s in self.sessions:
            s._together = self
        return self

    def __exit__(self, exc_type: object, exc: object, tb: object) -> None:
        for s in self.sessions:
            s._together = None
        if exc_type is None and self.moves:
            self.results = run(self.moves)

    def add(self, session: "Session", plan: Any, goal_tip: np.ndarray | None, label: str) -> None:
        if any(m.session is session for m in self.moves):
            raise ValueError(f"together: one move per arm; the {session.arm.config.name} has one already ({label})")
        self.moves.append(_Move(session, plan, goal_tip, label))


def together(*sessions: "Session") -> Together:
    """A block whose moves (one per session) start and end at the same time; see the module docstring."""
    return Together(*sessions)


def run(moves: list[_Move]) -> list["MoveResult"]:
    """Plan every move (refusals raise: nothing moved), torque on, re-plan, stretch to one duration, run at once."""
    for m in moves:
        m.plan(m.session.bus.read_positions())
    for m in moves:
        m.session.bus.torque(True)
    planned = [m.plan(m.session.bus.read_positions()) for m in moves]  # Plan or JointTrajectory
    trajectories = [getattr(p, "trajectory", p) for p in planned]
    duration = max(t.duration for t in trajectories)
    trajectories = [dataclasses.replace(t, duration=duration) for t in trajectories]
    stop = threading.Event()
    start = threading.Barrier(len(moves))
    reports: list[Any] = [None] * len(moves)
    errors: list[BaseException | None] = [None] * len(moves)

    def drive(k: int) -> None:
        m = moves[k]
        try:
            start.wait()
            reports[k] = m.session.arm.execute(m.session.bus, trajectories[k], rate_hz=m.session.rate_hz,
                                               stop_event=stop)
        except BaseException as e:  # noqa: BLE001 - raised in the caller's thread once all have stopped
            errors[k] = e
            stop.set()  # the other arms decelerate and hold

    threads = [threading.Thread(target=drive, args=(k,), name=f"armctl-together-{k}", daemon=True)
               for k in range(len(moves))]
    switch = sys.getswitchinterval()
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    try:
        for t in threads:
            t.start()
        interrupted = False
        for t in threads:
            while t.is_alive():
                try:
                    t.join(timeout=0.1)
                except KeyboardInterrupt:  # the loops run in threads: Ctrl-C arrives here
                    interrupted = True
                    stop.set()
    finally:
        sys.setswitchinterval(switch)
    first = next((e for e in errors if e is not None), None)
    if first is not None:
        raise first
    if interrupted:
        raise KeyboardInterrupt("the arms were stopped smoothly and hold where they are")
    return [m.session._result(reports[k], m.goal_tip, m.label) for k, m in enumerate(moves)]
