"""Moving an arm from Python: ``connect()`` and the ``Session`` it opens.

::

    from armctl.controller import connect
    with connect("so101", port=None) as arm:      # None: the in-process simulation
        arm.move_to([0.20, 0.00, 0.15])
        arm.go("home")
        print(arm.where())

Every move runs what the ``armctl`` command runs, with the same checks before anything moves
(IK, the calibrated limits, collisions, holding torque: ``Arm.plan`` / ``Arm.plan_joints``) and
the same control loop (``Arm.execute``). Torque is managed: it goes on for a move (a servo that
holds already keeps its goal), the arm is held when the ``with`` block ends (the bus closes with
the "hold" exit policy unless told otherwise) and it is released only by ``release()``. A serial
port is locked against other armctl processes while the session is open (the drivers' port lock).

Errors are the ``armctl`` command's, as exceptions (``armctl.models.errors.ArmError`` and its
subclasses): ``UnreachableError`` / ``RefusedError`` (nothing moved), ``NotReachedError`` (the move
ran and ended short; it carries the result), ``LimitError`` / ``ConfigError`` / ``ValueError`` for
bad input, ``CommError`` / ``ServoFault`` for bus faults. Ctrl-C during a move decelerates the arm to
a halt and holds it (the control loop's stop), then raises ``KeyboardInterrupt``.

Streaming: ``stream(targets)`` follows targets as an iterable yields them (a generator reading a
camera, a queue), as ``armctl follow`` follows the lines on stdin (``controller.follow``: online,
time-optimal within the joints' velocity, acceleration and jerk limits, re-planned at each new
target; one out of reach is held at the closest reachable point, logged as a warning and listed
in the result's ``held``); ``servo_to(xyz)`` follows one target from the arm's present motion.

Units: [m] and [rad] ([m] on a slide joint); positions in the world frame of ``armctl move``.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike

from armctl.controller import follow, poses
from armctl.controller.arm import Arm
from armctl.controller.target import Target
from armctl.controller.execute import check_speed, control_rate, plan_and_execute
from armctl.drivers.base import ExitPolicy, ServoBus
from armctl.models.errors import ArmError, ConfigError, NotConnectedError

if TYPE_CHECKING:
    from armctl.controller.gripper import GripResult


@dataclass(frozen=True)
class Where:
    """The arm's present pose: joints name -> value [rad or m] (bus order), tip p_WE shape (3,) [m],
    tip_rotation R_WE shape (3, 3) (None for an arm whose chain no servo drives wholly)."""

    joints: Mapping[str, float]
    tip: np.ndarray | None
    tip_rotation: np.ndarray | None
    slides: frozenset[str] = field(default=frozenset(), repr=False)  # joints in [m], printed in mm

    def __str__(self) -> str:
        joints = ", ".join(f"{k} {v * 1000:+.1f} mm" if k in self.slides else f"{k} {math.degrees(v):+.1f} deg"
                           for k, v in self.joints.items())
        tip = "" if self.tip is None else f"; tip at ({', '.join(f'{x:.4f}' for x in self.tip)}) m"
        return f"{joints}{tip}"


@dataclass(frozen=True)
class MoveResult:
    """One finished move: reached (settled, the tip within tolerance of the goal's); tip p_WE [m] and
    tip_error [m] from the goal's tip (NaN without a driven chain); joints [rad or m] measured at the
    end; duration [s]; cycles / overruns / retries of the control loop."""

    reached: bool
    tip: np.ndarray | None
    tip_error: float
    joints: Mapping[str, float]
    duration: float
    cycles: int
    overruns: int
    retries: int


@dataclass(frozen=True)
class StreamResult(MoveResult):
    """A finished ``stream``: a ``MoveResult`` whose tip_error is from the last target [m]; targets:
    how many came; held: those not followed as asked (``controller.follow.Held``), in order."""

    targets: int = 0
    held: tuple[follow.Held, ...] = ()


_log = logging.getLogger(__name__)


class NotReachedError(ArmError):
    """The move ran but ended short of its goal (the arm holds where it stopped); ``result`` says where."""

    def __init__(self, message: str, result: MoveResult) -> None:
        super().__init__(message)
        self.result = result


class Session:
    """An open arm: its model and calibration (``arm``), its bus, and the moves. Open it with ``connect``."""

    def __init__(self, arm: Arm, bus: ServoBus, *, rate_hz: float, tolerance: float) -> None:
        self.arm = arm
        self.bus = bus
        self.rate_hz = rate_hz
        self.tolerance = tolerance
        self._open = True
        self._together: Any = None  # a ``together`` block collecting this session's move (controller.multiarm)

    # ------------------------------------------------------------ context
    def __enter__(self) -> "Session":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Close the bus (the arm is held, unless ``connect`` was given another exit policy)."""
        if self._open:
            self._open = False
            self.bus.close()

    def _require_open(self) -> None:
        if not self._open:
            raise NotConnectedError(f"the {self.arm.config.name} session is closed: open another with connect()")

    # ------------------------------------------------------------ torque
    def hold(self) -> None:
        """Torque on: every servo holds (where it is, or the goal it holds already)."""
        self._require_open()
        self.bus.torque(True)

    def release(self) -> None:
        """Torque off: the arm goes limp (support it)."""
        self._require_open()
        self.bus.torque(False)

    # ------------------------------------------------------------ reading
    def where(self) -> Where:
        """The present joint values and tip pose, read from the bus."""
        self._require_open()
        q = self.bus.read_positions()
        joints = MappingProxyType(dict(zip(self.arm.joint_names, map(float, q))))
        slides = frozenset(j.name for j in self.arm.config.joints if j.is_slide)
        if self.arm.kinematic_only:
            return Where(joints, None, None, slides)
        X = self.arm.tip_pose(q)
        return Where(joints, X[:3, 3].copy(), X[:3, :3].copy(), slides)

    # ------------------------------------------------------------ moves
    def move_to(
        self,
        xyz: ArrayLike,
        *,
        rpy: ArrayLike | None = None,
        quat: ArrayLike | None = None,
        axis: ArrayLike | None = None,
        linear: bool = False,
        speed: float = 1.0,
    ) -> MoveResult:
        """Move the tip to ``xyz`` [m] (optionally with an orientation: rpy [rad], quat w-x-y-z, or the
        tool axis's world direction), as ``armctl move``. Raises UnreachableError / RefusedError before
        anything moves, NotReachedError when the move ends short."""
        self._require_open()
        tol = self.arm.user.settings.orientation_tolerance
        target = Target.parse(xyz, rpy=rpy, quat=quat, axis=axis, orientation_tolerance=tol)
        self.arm.require_driven_chain()
        check_speed(speed)

        return self._run(self.arm.planner(target, linear=linear, speed=speed), target.position,
                         f"target {_fmt(target.position)} m")

    def move_relative(self, offset: ArrayLike, *, tool: bool = False, linear: bool = False, speed: float = 1.0) -> MoveResult:
        """Move the tip by ``offset`` [m] from where it is, along the world axes or (``tool``) the tip frame's."""
        self._require_open()
        self.arm.require_driven_chain()
        _, p = poses.relative_target(self.arm, self.bus.read_positions(), offset, "tool" if tool else "base")
        return self.move_to(p, linear=linear, speed=speed)

    def move_joints(self, q: ArrayLike, *, degrees: bool = False, speed: float = 1.0) -> MoveResult:
        """A joint-space move to ``q``: one value per servo joint in ``arm.joint_names`` order [rad or m]
        ([deg or mm] with ``degrees``), as ``armctl move --joints``."""
        self._require_open()
        goal = poses.joint_goal(self.arm, list(np.asarray(q, dtype=float).reshape(-1)), degrees=degrees)
        return self._joints(goal, "joints", speed)

    def go(self, name: str, *, speed: float = 1.0) -> MoveResult:
        """Move to a saved pose or a keyframe of the model (``home``, ``rest``), as ``armctl go NAME``."""
        self._require_open()
        goal = poses.resolve(self.arm, name)
        result = self._joints(goal.q, f"{goal.kind} {name}", speed)
        if goal.clipped:
            raise NotReachedError(
                f"{name} pose not reached as asked: the calibrated limits ({self.arm.user.path}) clipped "
                f"{', '.join(goal.clipped)}", dataclasses.replace(result, reached=False))
        return result

    def save_pose(self, name: str) -> Path:
        """Save the present joint values as pose ``name`` in the user's file (as ``armctl pose save``)."""
        self._require_open()
        saved = poses.save(self.arm, name, self.bus.read_positions(), self.bus.limit_margin)
        # the session's own view of the file follows what it wrote
        self.arm.user = dataclasses.replace(self.arm.user, poses=_reread_poses(self.arm))
        return saved.path

    def grip(self, action: str | float, *, force: float | None = None) -> "GripResult":
        """``"open"``, ``"close"`` or a width [mm], as ``armctl grip``: close stops on what it meets and
        keeps a bounded grip force (``force`` [N], default a quarter of the servo's stall torque at the
        jaw). Returns the jaws' end as measured (``holding``, ``width`` [m])."""
        from armctl.controller import gripper

        self._require_open()
        what, width = gripper.parse_action(action)
        geometry = gripper.arm_geometry(self.arm)
        return gripper.grip(self.bus, self.arm.config, geometry, what, width=width, force=force)

    # ------------------------------------------------------------ streaming
    def stream(self, targets: Iterable[object]) -> StreamResult:
        """Follow ``targets`` as the iterable yields them, then settle on the last, as ``armctl follow``.

        Each item: ``[x, y, z]`` [m], a mapping ``{"xyz": [x, y, z]}`` with optionally one of ``"rpy"``
        [rad], ``"quat"`` (w, x, y, z), ``"axis"``, or a ``Target``. The iterable is read in a thread of
        its own while the arm moves; the newest target is followed, re-planned as each arrives.
        Returns a StreamResult (tip_error from the last target). Raises ValueError ("target N: ...",
        the arm stopped smoothly and holding) for a bad item, NotReachedError when the arm ends more
        than ``tolerance`` from the last target (one out of reach: held at the closest point),
        KeyboardInterrupt after a smooth stop on Ctrl-C, CommError / ServoFault for the bus.
        """
        self._require_open()
        self.arm.require_driven_chain()
        tol = self.arm.user.settings.orientation_tolerance

        def parse(item: object) -> Target:
            return follow.parse_target(item, orientation_tolerance=tol)

        self.bus.torque(True)
        report = follow.follow(self.arm, self.bus, targets, rate_hz=self.rate_hz, parse=parse,
                               on_held=lambda h: _log.warning("%s", h.message))
        q = self.bus.read_positions()
        tip = self.arm.tip_pose(q)[:3, 3]
        last = report.last
        err = math.nan if last is None else float(np.linalg.norm(tip - last.position))
        move = report.move
        reached = move.reached and not move.interrupted and (last is None or err < self.tolerance)
        result = StreamResult(reached, tip, err, MappingProxyType(dict(zip(self.arm.joint_names, map(float, q)))),
                              move.duration, move.cycles, move.overruns, move.retries, report.targets, report.held)
        if move.interrupted:
            raise KeyboardInterrupt("the arm was stopped smoothly and holds where it is")
        if not reached:
            assert last is not None
            why = f"last target {_fmt(last.position)} m not reached: tip error {err * 1000:.2f} mm"
            if report.held and np.array_equal(report.held[-1].target, last.position):
                why += f"; {report.held[-1].message}"
            raise NotReachedError(why, result)
        return result

    def servo_to(
        self,
        xyz: ArrayLike,
        *,
        rpy: ArrayLike | None = None,
        quat: ArrayLike | None = None,
        axis: ArrayLike | None = None,
    ) -> StreamResult:
        """Follow one target (``xyz`` [m], optionally an orientation as ``move_to``) with ``stream``'s
        online motion (jerk-limited, from the present state) and settle there."""
        self._require_open()
        target = Target.parse(xyz, rpy=rpy, quat=quat, axis=axis,
                              orientation_tolerance=self.arm.user.settings.orientation_tolerance)
        return self.stream([target])

    # ------------------------------------------------------------ the one path
    def _joints(self, goal: np.ndarray, label: str, speed: float) -> MoveResult:
        check_speed(speed)
        goal_tip = None if self.arm.kinematic_only else self.arm.tip_pose(goal)[:3, 3]
        return self._run(lambda q: self.arm.plan_joints(goal, q, speed=speed), goal_tip, label)

    def _run(self, plan: Any, goal_tip: np.ndarray | None, label: str) -> MoveResult:
        """``execute.plan_and_execute`` (refusals raise before anything is sent), then measure.
        Ctrl-C decelerates the arm to a halt (the loop's stop), then raises KeyboardInterrupt. Inside a
        ``together`` block the move is only collected (it runs, with the others, when the block ends; the
        call returns None)."""
        if self._together is not None:
            return self._together.add(self, plan, goal_tip, label)
        report = plan_and_execute(self.arm, self.bus, plan, rate_hz=self.rate_hz).report
        return self._result(report, goal_tip, label)

    def _result(self, report: Any, goal_tip: np.ndarray | None, label: str) -> MoveResult:
        """The result of a streamed move, measured; KeyboardInterrupt after a Ctrl-C stop, NotReachedError
        when it ended short."""
        q = self.bus.read_positions()
        tip = None if goal_tip is None else self.arm.tip_pose(q)[:3, 3]
        err = math.nan if tip is None else float(np.linalg.norm(tip - goal_tip))
        reached = report.reached and not report.interrupted and (tip is None or err < self.tolerance)
        result = MoveResult(reached, tip, err, MappingProxyType(dict(zip(self.arm.joint_names, map(float, q)))),
                            report.duration, report.cycles, report.overruns, report.retries)
        if report.interrupted:  # Ctrl-C: the loop has brought the arm to a smooth stop; the script ends as usual
            raise KeyboardInterrupt("the arm was stopped smoothly and holds where it is")
        if not reached:
            why = "; ".join(filter(None, [
                f"{label} not reached" + ("" if tip is None else f": tip error {err * 1000:.2f} mm"),
                self.arm.shortfall(report)]))
            raise NotReachedError(why, result)
        return result


def connect(
    arm: str | Path = "so101",
    port: str | None = None,
    *,
    config: str | Path | None = None,
    rate_hz: float | None = None,
    tolerance: float = 1e-3,
    exit_policy: ExitPolicy | str = ExitPolicy.HOLD,
    real_time_factor: float | None = None,
) -> Session:
    """Open an arm for moving, as the ``armctl`` command does; use it as a context manager.

    Args:
        arm: a shipped arm's name (``so101``, ``koch``, ...) or the path of an arm.toml.
        port: the servo bus's serial port; None: ``[settings] port`` of the user file, else the
            in-process MuJoCo simulation (which starts at the ``home`` keyframe).
        config: the user file (calibration, settings, poses); default as the command's.
        rate_hz: control-loop rate [Hz] (default ``[settings] rate_hz``, else 100).
        tolerance: tip error counted as reached [m].
        exit_policy: what closing does to the arm: "hold" (default), "torque-off" or "rest".
        real_time_factor: the simulation's sim time per wall time (default ``[settings] real_time_factor``, else 1),
            for port None; not ``speed``, the fraction of the joints' velocity limits a move takes.

    Returns:
        An open ``Session``; the bus handshake has run and the arm has been checked calibrated.

    Raises:
        ConfigError (bad arm, file, or an arm that reads uncalibrated), CommError / ServoFault (bus).
    """
    a = Arm.load(arm, config)
    rate = control_rate(rate_hz, a)
    bus = a.open_bus(port, exit_policy=ExitPolicy(exit_policy), real_time_factor=real_time_factor)
    bus.open()
    try:
        why = a.uncalibrated(bus.read_positions(), bus.limit_margin)
        if why:
            raise ConfigError(why)
    except BaseException:
        bus.close()
        raise
    return Session(a, bus, rate_hz=rate, tolerance=tolerance)


def _reread_poses(arm: Arm) -> Mapping[str, Mapping[str, float]]:
    from armctl.controller.userconfig import load_user_config

    return load_user_config(arm.config.name, arm.user.path, missing_ok=True).poses


def _fmt(v: ArrayLike) -> str:
    return "(" + ", ".join(f"{x:.4f}" for x in np.asarray(v, dtype=float)) + ")"
