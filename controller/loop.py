"""The control loop: stream a joint trajectory to a servo bus at a fixed rate.

Each cycle (``1 / rate_hz`` apart, deadline-based on a monotonic clock) reads the
present positions, checks tracking, writes the next goal and records it all::

    report = run(bus, trajectory, rate_hz=100.0)
    if not report.reached: ...

Timing: deadlines sit on a fixed grid ``t0 + k * period``; a cycle that starts
more than one period late counts as an overrun and the missed grid points are
skipped (no burst to catch up, no drift). The trajectory is sampled at the
plan's clock, which follows the cycles' actual time but advances at most
``STALL_STEPS`` periods in one cycle: a late cycle commands where the arm should
be now, while a stall of this process (a loaded host, a swapped-out page)
delays the rest of the move instead of sending the servos a goal far ahead,
which they would rush to at their own top speed.

Safety, in the order a cycle applies it:
- tracking: each joint's measured position is compared with where the
  trajectory wanted it over the last ``tracking_window`` seconds (a servo lags
  its goal); beyond
  ``max_tracking_error`` for ``tracking_timeout`` seconds the loop holds the
  present positions and raises ``TrackingError`` naming the joint;
- servo status every ``status_every`` seconds (and before the first goal): a
  hardware error holds the arm and raises ``ServoFault`` naming servo and error
  (a ServoFault the bus raises from a read holds the arm the same way);
- communication: each cycle reads the state once, within ``READ_SHARE`` of a
  period (``ServoBus.sample``). A servo whose reply is lost, corrupt, short or
  late is a missed sample for that cycle: nothing is computed from its old
  value (no tracking verdict, no trim, no settled), and the goals streamed
  meanwhile are the plan's, which no read enters. A servo without fresh data
  for longer than ``RetryPolicy.silence`` (and ``MISSED_READS`` reads in a row,
  or ``SILENCE_CAP`` times that long) holds the arm (where a joint's data
  is fresh, at its present position; elsewhere at the plan's) and raises
  ``CommError`` naming it. A status poll reads once within ``STATUS_SHARE``
  of a period (``ServoBus.poll_status``); a servo it missed is asked again
  next cycle (its hardware error also travels with each state reply);
- step limit: the wanted position moves at most ``max_step`` [rad] per cycle, and
  so does the goal sent (the wanted position plus feed-forward and trim): a
  feed-forward that changes fast, or sets in at the first cycle, is ramped in.
  Only a hold after a fault moves the goal further in one write, onto where
  the joint is.

Ctrl-C (KeyboardInterrupt) or ``stop_event`` decelerates the commanded motion to
a halt over ``stop_time`` seconds, holds there and returns a report with
``interrupted=True``. After the trajectory ends the final goal is streamed until
the joints settle or ``settle_timeout`` passes.

Settling with trim: hobby servos run a P-only position loop, so a joint under
load holds short of its goal (the SO-101 elbow's gravity costs an STS3215 at
factory gains about 1.5 degrees). While settling, the loop adds a slowly
integrated correction ("trim", time constant ``trim_time``, at most
``max_trim``) to the goal it sends, so the joint itself ends on the goal; the
bus keeps the trimmed goal after ``run`` returns. ``trim_time=None`` streams
the plain goal.

Settled means: the step limit has caught up with the goal, every joint is still
(``settle_velocity``) and within ``settle_tolerance`` of its goal, and, with
``tip_distance`` (the tip's distance from where the goal puts it, by FK of the
measured positions), the tip is within ``tip_tolerance`` -- or the trim has
nothing left to correct (each joint within its dead band, under a tick, or its
trim at ``max_trim``, or its goal sent on a limit). A joint tolerance alone
lets a long arm end millimetres off (5 mrad at 0.25 m is 1.25 mm).

Feed-forward: ``goal_offset(q)`` [rad], shape (n,), is added to every goal
sent for the wanted position q. With the servos' sag under gravity
(``controller.checks.sag_offset``: holding torque / servo stiffness) a loaded
joint follows the path from the first cycle instead of dropping by its sag when
the loop takes over (the trim then only removes what the model misses).

Errors raised out of ``run`` once streaming has begun carry the partial
``MoveReport`` as their ``report`` attribute.

Online: ``run_online(bus, source)`` streams an ``OnlineSource`` instead, a trajectory made while
the loop runs (``controller.follow``: targets arriving on a stream), through the same cycles and
the same safety; its goal is whatever the source heads for now, and the settle phase begins
once the source says it is done.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from typing import TypedDict, Unpack

import numpy as np
from numpy.typing import ArrayLike

from armctl.controller.loop_cycle import Interrupted, Loop
from armctl.controller.loop_types import Cycle, MoveReport, OnlineSource
from armctl.controller.trajectory import Trajectory
from armctl.drivers.base import ServoBus
from armctl.models.errors import ArmError


class LoopOptions(TypedDict, total=False):
    """The tuning ``loop.run`` and ``loop.run_online`` take (units and meaning: ``loop.run``;
    defaults: ``loop_cycle.Loop``'s signature)."""

    rate_hz: float
    max_tracking_error: float | ArrayLike
    tracking_timeout: float
    tracking_window: float
    max_step: float | ArrayLike
    settle_tolerance: float
    settle_velocity: float
    settle_timeout: float
    trim_time: float | None
    max_trim: float
    goal_offset: Callable[[np.ndarray], np.ndarray] | None
    tip_distance: Callable[[np.ndarray], float] | None
    tip_tolerance: float
    stop_time: float
    status_every: float | None
    on_cycle: Callable[[Cycle], None] | None
    stop_event: threading.Event | None
    keep_held: ArrayLike | None
    clock: Callable[[], float]
    sleep: Callable[[float], None]


def run(bus: ServoBus, trajectory: Trajectory, *, start_tolerance: float = 0.1,
        **options: Unpack[LoopOptions]) -> MoveReport:
    """Stream ``trajectory`` to ``bus`` (open, torque on) and return what happened.

    Options (``LoopOptions``; defaults in ``loop_cycle.Loop``): rate_hz [Hz]; max_tracking_error [rad] (scalar or (n,)) sustained for max_tracking_error [rad] (scalar or (n,)) sustained for
    tracking_timeout [s], measured against the goals of the last tracking_window [s];
    max_step [rad per cycle] (scalar or (n,)); start_tolerance [rad]: the trajectory
    must start this close to the present position (else nothing moves);
    settle_tolerance [rad] / settle_velocity [rad/s] / settle_timeout [s]: when the
    move counts as reached; trim_time [s] / max_trim [rad]: the settling correction
    (see the module docstring; None: off); goal_offset: feed-forward added to each
    goal sent, f(q (n,) [rad]) -> (n,) [rad]; tip_distance: f(measured q (n,) [rad])
    -> the tip's distance [m] from where the goal puts it, and tip_tolerance [m]: the
    tip a settled move ends within (unless the trim can do no more); stop_time [s]: deceleration on interrupt; status_every
    [s]: servo status poll period (None: only before the move); keep_held: (n,) bools, the joints that,
    where the trajectory leaves them still, keep the goal their servo held before the move instead of
    their present position (a gripper pressing on what it holds keeps pressing). ``clock`` and
    ``sleep`` default to time.monotonic / time.sleep (tests pass simulated ones).
    """
    return _drive(bus, Loop(bus, trajectory, **options), start_tolerance)


def run_online(bus: ServoBus, source: OnlineSource, **options: Unpack[LoopOptions]) -> MoveReport:
    """Stream an ``OnlineSource`` to ``bus`` (open, torque on) as ``run`` streams a trajectory, with
    the same options and safety; the source starts from the present position (no start
    tolerance). ``tip_distance`` judges the tip against the source's goal of the moment."""
    return _drive(bus, Loop(bus, None, online=source, **options), math.inf)


def _drive(bus: ServoBus, loop: Loop, start_tolerance: float) -> MoveReport:
    """Check the start (``Loop.prepare``), then stream: the report, or the error with the report attached."""
    loop.prepare(start_tolerance)
    try:
        try:
            reached = loop.stream()
            bus.end_stream()  # the servos hold the last goal sent
            return loop.report(reached=reached, interrupted=False)
        except (KeyboardInterrupt, Interrupted):
            loop.decelerate()
            bus.end_stream()
            return loop.report(reached=False, interrupted=True)
    except ArmError as e:
        if not hasattr(e, "report"):
            e.report = loop.report(reached=False, interrupted=False)  # type: ignore[attr-defined]
        # The loop held the arm on purpose (a fault it named): the stream's guard stands down too, or a
        # Dynamixel watchdog would trip 100 ms later and drop each loaded joint by its sag. A killed
        # armctl never gets here, and its servos stop.
        try:
            bus.end_stream()
        except ArmError:
            pass  # the bus itself is what failed
        raise

