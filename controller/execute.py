"""How a planned move runs, the one way for every face: plan from the measured pose (a refusal
raises there, before anything is sent), torque on, plan again from where torque on holds the arm
if it moved meanwhile, then stream (``Arm.execute``).

``armctl move`` / ``move --joints`` / ``go`` / ``home`` / ``rest``, ``Session``'s moves (and so
``armctl run``) and the page's Move and Home all call ``plan_and_execute``. Also here: the checks
of the two numbers they all take, the speed fraction and the control rate.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Generic, TypeVar

import numpy as np

from armctl.controller.userconfig import RATE_HZ_DEFAULT, RATE_RANGE_HZ
from armctl.controller.loop_types import Cycle, MoveReport

if TYPE_CHECKING:
    from armctl.controller.arm import Arm, Plan
    from armctl.controller.trajectory import JointTrajectory
    from armctl.drivers.base import ServoBus

# The arm moved more than this [rad] (a joint sagged as torque went on) between the first plan and
# torque on: plan again from where it is; closer, the loop's step limit absorbs the difference.
REPLAN_RAD = 0.02

P = TypeVar("P", "Plan", "JointTrajectory")


@dataclass(frozen=True)
class Executed(Generic[P]):
    """A move that ran: the plan that was streamed, where the first plan started (bus order, shape
    (n,) [rad]) and the control loop's report."""

    plan: P
    start: np.ndarray
    report: MoveReport


def plan_and_execute(
    arm: "Arm",
    bus: "ServoBus",
    plan: Callable[[np.ndarray], P],
    *,
    rate_hz: float,
    start: np.ndarray | None = None,
    read: Callable[[], np.ndarray] | None = None,
    before_stream: Callable[[P], None] | None = None,
    on_cycle: Callable[[Cycle], None] | None = None,
    stop_event: threading.Event | None = None,
) -> Executed[P]:
    """Plan, torque on, plan again if the arm moved, stream; see the module docstring.

    Args:
        plan: q (bus order, shape (n,) [rad]) -> the checked plan from there (``Arm.plan`` or
            ``Arm.plan_joints``); it raises to refuse, and is then called before torque goes on.
        rate_hz: the control rate [Hz] (``control_rate``).
        start: the present pose, if the caller has read it already (e.g. to check the calibration);
            default: ``read()``.
        read: the present joint positions (default ``bus.read_positions``).
        before_stream: called with the plan that runs, after torque on, just before it streams.
        on_cycle, stop_event: as ``Arm.execute`` takes them.
    """
    read = bus.read_positions if read is None else read
    q0 = np.asarray(read() if start is None else start, dtype=float)
    planned = plan(q0)  # raises before any motion
    bus.torque(True)  # only now: a refused plan sends nothing
    q1 = np.asarray(read(), dtype=float)
    if np.max(np.abs(q1 - q0)) > REPLAN_RAD:  # the arm moved (sagged) while planning
        planned = plan(q1)
    if before_stream is not None:
        before_stream(planned)
    report = arm.execute(bus, planned, rate_hz=rate_hz, on_cycle=on_cycle, stop_event=stop_event)
    return Executed(planned, q0, report)


def check_speed(speed: float, name: str = "speed") -> None:
    """ValueError unless ``speed`` (``name`` in the message) is a fraction of the joints' velocity limits in (0, 1]."""
    if not 0 < speed <= 1:  # nan fails too
        raise ValueError(f"{name} must be a fraction in (0, 1], got {speed:g}")


def control_rate(given: float | None, arm: "Arm", name: str = "rate_hz") -> float:
    """The control rate [Hz]: ``given``, else the user's ``[settings] rate_hz``, else the default;
    ValueError (naming ``name``) outside ``RATE_RANGE_HZ``. Checked before the bus opens (torque on
    already writes goals)."""
    if given is None:
        return float(arm.user.settings.rate_hz or RATE_HZ_DEFAULT)  # the user file's is checked on load
    lo, hi = RATE_RANGE_HZ
    if not lo <= given <= hi:  # nan fails too
        raise ValueError(f"{name} must be within {lo:g}..{hi:g} Hz, got {given:g} Hz")
    return float(given)
