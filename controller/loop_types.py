"""What the control loop hands back: the move's report and history, each cycle's record for
``on_cycle``, the tracking fault, and the protocol of an online source (``controller.loop``)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal, Protocol

import numpy as np

from armctl.models.errors import ArmError

Phase = Literal["move", "settle", "stop"]


@dataclass(frozen=True)
class History:
    """Each cycle's record: times (k,) [s] since the start; (k, n) [rad]: desired (the
    trajectory, step-limited), commanded (the goal sent: desired + offset + trim,
    step-limited too, inside the limits) and measured (the present position read)."""

    times: np.ndarray
    desired: np.ndarray
    commanded: np.ndarray
    measured: np.ndarray


@dataclass(frozen=True)
class MoveReport:
    """Outcome of one streamed move.

    reached: settled within tolerance of the goal; interrupted: stopped by Ctrl-C or
    stop_event; cycles / overruns / clipped_steps: counts; duration: elapsed [s];
    max_tracking_error: largest |measured - recent goals| over the move [rad];
    final_joint_error: max over joints of |measured - goal| at the end [rad];
    goal, final_positions, trim (the correction added to the goal while
    settling): shape (n,) [rad]; retries: bus retries during the move.
    at_limit: per joint, whether the last goal sent was clipped onto a joint
    limit (feed-forward and trim wanted it further); trim_saturated: whether
    the joint's trim ended at ``max_trim`` -- either leaves the joint short
    (``controller.arm.shortfall`` names them). tip_error: the tip's distance
    from the goal's at the end [m], by FK of the measured positions (NaN
    without ``tip_distance``).
    """

    reached: bool
    interrupted: bool
    cycles: int
    overruns: int
    clipped_steps: int
    duration: float
    max_tracking_error: float
    final_joint_error: float
    goal: np.ndarray
    final_positions: np.ndarray
    trim: np.ndarray
    retries: int
    history: History
    at_limit: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    trim_saturated: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    tip_error: float = math.nan


@dataclass(frozen=True)
class Cycle:
    """Handed to ``on_cycle`` every cycle: index, elapsed [s], phase, and (n,) arrays [rad].

    distance is max |measured - goal| [rad] (the CLI adds the tip distance by FK).
    """

    index: int
    elapsed: float
    phase: Phase
    commanded: np.ndarray
    measured: np.ndarray
    goal: np.ndarray
    distance: float


class OnlineSource(Protocol):
    """A trajectory made while the loop runs; all arrays bus order, shape (n,) [rad].

    ``start(q)`` once, with the position the loop commands first (the present one, inside the
    limits); then each cycle ``sample(t)``: the wanted position at plan time t [s] (the plan's
    clock, as ``run`` samples a trajectory: increasing, by at most ``STALL_STEPS`` periods a cycle);
    ``goal``: where the source heads now (the settle phase's goal); ``done(t)``: nothing more will
    come and the wanted position has reached ``goal``.
    """

    def start(self, q: np.ndarray) -> None: ...

    def sample(self, t: float) -> np.ndarray: ...

    @property
    def goal(self) -> np.ndarray: ...

    def done(self, t: float) -> bool: ...


class TrackingError(ArmError):
    """A joint stayed too far from its goal for too long (blocked, overloaded, or too weak)."""

    def __init__(self, message: str, *, joint: str, error: float, threshold: float, report: MoveReport) -> None:
        super().__init__(message)
        self.joint = joint
        self.error = error
        self.threshold = threshold
        self.report = report

