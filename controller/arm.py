"""An arm ready to move: its configuration, kinematic chain, bus and moves.

This is the glue the CLI uses; every step of ``armctl move`` lives here so it
can be tested without a terminal. Frames as in ``controller.kinematics``: W
world, B the chain's base (arm.toml ``base``; W when none), E tip, T target;
positions [m], angles [rad].

Frame contract: everything an ``Arm`` takes and gives is in the world frame W,
the frame of the MJCF, the simulation and a scene's objects: a ``Target``
(p_WT, R_WT, the tool-axis direction), ``tip_pose`` (X_WE), the closest point
of an unreachable target, the waypoints of a straight line. Only the chain and
its IK work in B; ``Arm`` converts with X_WB (``Chain.base_pose``), so an arm
whose base body is mounted away from the world's origin, or turned, reaches
the world point it is given.

Bus order vs chain order: the bus carries every servo joint (arm + gripper),
the chain only the joints between the base and the tip. ``Arm.chain_index``
maps one onto the other; joints off the chain (the gripper) keep their
present position during a move.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

from armctl.controller import buses, cartesian, checks, ik, loop, trajectory
from armctl.controller.config import ArmConfig, load_arm
from armctl.controller.loop_types import Cycle, MoveReport
from armctl.controller.kinematics import Chain
from armctl.controller.target import Target, format_length, format_position, rot_z, within_reach_of_numbers
from armctl.controller.userconfig import UserConfig, load_user_config
from armctl.drivers.base import ServoBus
from armctl.models.errors import ArmError, ConfigError, LimitError, ModelError
from armctl.drivers.tables import servo_model

# IK settings for commanding a real arm: a generous budget (one solve per move)
# and several solutions so the one nearest the present pose is taken.
_IK_TIMEOUT = 0.25  # [s]
# [s] for a first solution in each try but the last (then the next mode or the wider limits are tried):
# 10x the 5 ms in which benchmarks/ik.py finds 99.9 % of reachable targets
_IK_FIRST_TIMEOUT = 0.05
_IK_SOLUTIONS = 8
_POSITION_TOLERANCE = 1e-5  # [m]
_CLIP_NOTICE = 1e-6  # [rad or m] a keyframe clipped by more than this into the calibrated limits is reported
# IK first looks this fraction of each joint's range away from its limits (see Arm.solve).
_LIMIT_MARGIN = 0.05


class UnreachableError(ArmError):
    """The target cannot be reached; carries the closest reachable distance [m]."""

    def __init__(self, message: str, *, distance: float, closest: np.ndarray) -> None:
        super().__init__(message)
        self.distance = distance
        self.closest = closest


class RefusedError(ArmError):
    """The goal is reachable but unsafe to hold or to reach (collision, torque)."""

    def __init__(self, message: str, problems: list[str]) -> None:
        super().__init__(message)
        self.problems = problems


@dataclass(frozen=True)
class Plan:
    """A checked move: the IK answer, the goal (bus order) and the trajectory."""

    result: ik.IKResult
    mode: str
    goal: np.ndarray
    trajectory: trajectory.JointTrajectory


class Arm:
    """One arm: configuration, user calibration, the tip chain; opens buses and plans moves."""

    def __init__(self, config: ArmConfig, user: UserConfig | None = None) -> None:
        self.config = config
        self.user = user if user is not None else load_user_config(config.name)
        self.specs = config.servo_specs(self.user.calibration)
        try:
            self.chain = Chain.from_mjcf(config.mjcf, config.tip, config.base or None)
        except ModelError as e:
            raise ModelError(f"{config.path}: {e}") from e
        self.solver = ik.Solver(self.chain)  # the chain's IK state, kept for every solve of this arm
        self.X_WB = self.chain.base_pose()  # the chain's base in the world [m]
        self.X_BW = np.linalg.inv(self.X_WB)
        names = list(config.joint_names)
        missing = [j for j in self.chain.joint_names if j not in names]
        self.kinematic_only = tuple(missing)
        self.chain_index = np.array([names.index(j) for j in self.chain.joint_names if j in names], dtype=int)
        # servo joints off the chain (the gripper): a move that leaves them keeps the goal they hold
        self.off_chain = np.array([j not in self.chain.joint_names for j in names], dtype=bool)
        self.lower = np.array([s.calibration.lower for s in self.specs])
        self.upper = np.array([s.calibration.upper for s in self.specs])
        self.limits = trajectory.JointLimits(
            self.lower, self.upper, config.max_velocity, config.max_acceleration, config.joint_names
        )
        self.stall = np.array([servo_model(j.servo).stall_torque for j in config.joints])
        # feed-forward of the servos' sag under gravity (trimmed while settling)
        stiffness = np.array([servo_model(j.servo).stiffness for j in config.joints])
        self.sag_offset = checks.sag_offset(self.chain.model, config.joint_names, stiffness)

    @classmethod
    def load(cls, name_or_path: str | Path, user_config: str | Path | None = None) -> "Arm":
        config = load_arm(name_or_path)
        return cls(config, load_user_config(config.name, user_config))

    # ------------------------------------------------------------- joints
    @property
    def joint_names(self) -> tuple[str, ...]:
        return self.config.joint_names

    def require_driven_chain(self) -> None:
        """ConfigError naming, in arm.toml terms, each joint on the chain to the tip that no servo drives."""
        if self.kinematic_only:
            kinds = {j.name: j.kind.value for j in self.chain.joints}
            missing = ", ".join(f"{name!r} (a {kinds[name]} joint in {self.config.mjcf.name})" for name in self.kinematic_only)
            raise ConfigError(
                f"{self.config.path}: the {self.config.name} cannot be moved: joint {missing} on the chain to the tip "
                f"{self.config.tip!r} has no [[joint]] entry (no servo drives it; servos drive hinge and slide joints "
                "only); armctl ik solves for it without moving"
            )

    def chain_q(self, q_bus: ArrayLike) -> np.ndarray:
        """The chain's coordinates from bus-order joint values, shape (chain.n,)."""
        self.require_driven_chain()
        return np.asarray(q_bus, dtype=float)[self.chain_index]

    def bus_q(self, q_chain: ArrayLike, q_bus_present: ArrayLike) -> np.ndarray:
        """Bus-order joint values: the chain's from q_chain, the others as present."""
        q = np.array(q_bus_present, dtype=float)
        q[self.chain_index] = q_chain
        return q

    def joint_value(self, i: int, value: float, *, unit: bool = True) -> str:
        """Bus-order joint ``i``'s value [rad or m] for a message: deg for a hinge, mm for a slide."""
        slide = self.config.joints[i].is_slide
        text = f"{value * 1000:+.1f}" if slide else f"{math.degrees(value):+.1f}"
        return f"{text} {'mm' if slide else 'deg'}" if unit else text

    def uncalibrated(self, q_bus: ArrayLike, margin: float) -> str | None:
        """Why the arm looks uncalibrated, or None: joints that read more than ``margin`` [rad or m]
        outside the model's range (arm.toml / MJCF), where no joint of a calibrated arm can be."""
        q = np.asarray(q_bus, dtype=float)
        out = []
        for i, (j, v) in enumerate(zip(self.config.joints, q)):
            if v < j.lower - margin or v > j.upper + margin:
                out.append(f"{j.name} reads {self.joint_value(i, v)} (range {self.joint_value(i, j.lower, unit=False)} "
                           f"to {self.joint_value(i, j.upper)})")
        if not out:
            return None
        path = self.user.path
        cal = f"with the calibration in {path}" if self.user.exists else f"with no calibration ({path} does not exist)"
        return (
            f"the {self.config.name} looks uncalibrated {cal}: {', '.join(out)}, outside the model's range; "
            "run armctl calibrate"
        )

    def clipped(self, q_bus: ArrayLike) -> tuple[np.ndarray, list[str]]:
        """``q_bus`` clipped into the calibrated limits, and one phrase per joint it moved
        ("wrist_flex by 22.0 deg to -80.0 deg"); no phrases when nothing was clipped."""
        q = np.asarray(q_bus, dtype=float)
        goal = np.clip(q, self.lower, self.upper)
        notes = [
            f"{name} by {self.joint_value(i, abs(a - b)).lstrip('+')} to {self.joint_value(i, b)}"
            for i, (name, a, b) in enumerate(zip(self.joint_names, q, goal))
            if abs(a - b) > _CLIP_NOTICE
        ]
        return goal, notes

    def tip_pose(self, q_bus: ArrayLike) -> np.ndarray:
        """X_WE, shape (4, 4), for bus-order joint values [rad]."""
        return self.X_WB @ self.chain.fk(self.chain_q(q_bus))

    # ------------------------------------------------------------------ IK
    def solve(
        self,
        target: Target,
        q_seed: ArrayLike | None = None,
        *,
        warm: bool = False,
        budget: float | None = None,
        rng: np.random.Generator | None = None,
    ) -> tuple[ik.IKResult, str]:
        """IK for ``target`` from a chain-order seed; returns (result, mode used).

        For the online follower (``controller.follow``), instead of a move's several solutions
        within ``_IK_TIMEOUT``: warm, one solution from the seed itself, with no restarts and no
        time budget (a restart could land on another branch, which the arm would swing over to);
        budget [s], the first solution found within that time in all, restarts drawn from ``rng``
        (a search a cycle at a time, each cycle carrying on with the same generator).

        Without orientation, the arm's default mode: "axis" points the tool
        axis along the arm's approach direction turned towards the target's
        azimuth; if that cannot be reached, the position alone is solved.

        Solutions stay inside the servos' calibrated ranges. Where one exists,
        a solution ``_LIMIT_MARGIN`` of each range away from its ends is taken
        first (in either mode), then one anywhere in the ranges: the loop adds
        the servos' sag feed-forward and the settle trim to the goal it sends,
        and on a goal at a limit those are clipped away, so the joint sags and
        the tip ends short.
        """
        target = within_reach_of_numbers(target)
        approach = self.X_BW[:3, :3] @ self._approach(target.position) if self.config.ik_mode == "axis" else None
        target = target.expressed_in(self.X_BW)  # the chain solves in its base frame
        common = dict(
            position_tolerance=_POSITION_TOLERANCE,
            orientation_tolerance=target.orientation_tolerance,
            timeout=_IK_TIMEOUT,
            solutions=_IK_SOLUTIONS,
            tool_axis=self.config.tool_axis,
        )
        lower, upper = self.ik_limits()
        q0 = None if q_seed is None else np.clip(np.asarray(q_seed, dtype=float), lower, upper)
        if target.rotation is not None:
            tries = [("pose", target.pose(), None)]
        elif target.axis is not None:
            tries = [("axis", target.position, target.axis)]
        elif self.config.ik_mode == "axis":
            tries = [("axis", target.position, approach), ("position", target.position, None)]
        else:
            tries = [("position", target.position, None)]
        if warm:
            common.update(solutions=1, max_restarts=0, timeout=None)
        elif budget is not None:
            common.update(solutions=1, timeout=budget / (2 * len(tries)), seed=rng if rng is not None else 0)
        margin = _LIMIT_MARGIN * np.where(np.isfinite(upper - lower), upper - lower, 0.0)
        attempts = [(limits, t) for limits in ((lower + margin, upper - margin), (lower, upper)) for t in tries]
        res: ik.IKResult | None = None
        for k, (limits, (mode, goal, axis)) in enumerate(attempts):
            # a move's search gives up early on all but the last try (whose closest configuration
            # says how far out an unreachable target is)
            first = _IK_FIRST_TIMEOUT if not warm and budget is None and k < len(attempts) - 1 else None
            res = self.solver.solve(goal, q0, mode=mode, axis=axis, limits=limits, first_timeout=first,
                                    **common)  # type: ignore[arg-type]
            if res.success:
                return res, mode
        assert res is not None
        return res, mode

    def ik_limits(self) -> tuple[np.ndarray, np.ndarray]:
        """(lower, upper) per chain coordinate, shapes (chain.n,): the model's ranges narrowed to
        the servos' calibrated ones (joints without a servo keep the model's)."""
        lower, upper = self.chain.lower.copy(), self.chain.upper.copy()
        names = list(self.joint_names)
        for j in self.chain.joints:
            if j.size == 1 and j.name in names:
                k = names.index(j.name)
                lower[j.index] = max(lower[j.index], self.lower[k])
                upper[j.index] = min(upper[j.index], self.upper[k])
        return lower, upper

    def _approach(self, p: np.ndarray) -> np.ndarray:
        """The configured approach direction (world frame), turned about world z towards the target
        p_WT [m] as seen from the base's origin."""
        a = np.asarray(self.config.approach, dtype=float)
        dx, dy = p[0] - self.X_WB[0, 3], p[1] - self.X_WB[1, 3]
        if math.hypot(dx, dy) < 1e-6:
            return a
        return rot_z(math.atan2(dy, dx)) @ a

    # ---------------------------------------------------------------- bus
    #: ``arm.open_bus(port=None, *, real_time_factor, exit_policy, keyframe, scene)``: the bus for this arm, not yet open
    open_bus = buses.open_bus

    # --------------------------------------------------------------- moves
    def plan(self, target: Target, q_present: ArrayLike, *, linear: bool = False, speed: float = 1.0,
             solved: Plan | None = None) -> Plan:
        """IK, safety checks and the trajectory from the present pose; nothing moves.

        solved: a plan for the same target whose IK answer is kept (no IK): only the goal's other
        joints, the checks and the trajectory are made again, from ``q_present``.

        Raises UnreachableError (with the closest reachable distance),
        RefusedError (collision / holding torque) or cartesian.PathError.
        """
        q_present = np.asarray(q_present, dtype=float)
        if solved is None:
            result, mode = self.solve(target, self.chain_q(q_present))
            if not result.success:
                raise self.unreachable(target, result, mode, self.chain_q(q_present))
        else:
            result, mode = solved.result, solved.mode
        goal = np.clip(self.bus_q(result.q, q_present), self.lower, self.upper)
        self._check_goal(goal)
        if linear:
            traj = self._plan_line(target, q_present, result, mode, speed)
        else:
            traj = trajectory.plan_joint_move(q_present, goal, self.limits, speed=speed)
        self._check_path(traj, q_present)
        return Plan(result, mode, np.asarray(traj.goal), traj)

    def planner(self, target: Target, *, linear: bool = False, speed: float = 1.0) -> Callable[[ArrayLike], Plan]:
        """``plan(target, q)`` for one move (``execute.plan_and_execute``): when it is called again, from
        where torque on holds the arm after it sagged, it keeps the first call's IK answer (the target
        has not changed) and makes only the checks and the path again."""
        first: list[Plan] = []

        def plan(q_present: ArrayLike) -> Plan:
            made = self.plan(target, q_present, linear=linear, speed=speed, solved=first[0] if first else None)
            if not first:
                first.append(made)
            return made

        return plan

    def plan_joints(self, goal: ArrayLike, q_present: ArrayLike, *, speed: float = 1.0) -> trajectory.JointTrajectory:
        """A joint-space move to ``goal`` (bus order, shape (n,) [rad or m]) with ``plan``'s checks
        (no IK); nothing moves.

        Raises LimitError naming the first joint outside its calibrated limits, RefusedError
        (collision at the goal or along the path, holding torque) or cartesian.PathError.
        """
        goal = np.asarray(goal, dtype=float)
        self.check_limits(goal)
        self._check_goal(goal)
        traj = trajectory.plan_joint_move(np.asarray(q_present, dtype=float), goal, self.limits, speed=speed)
        self._check_path(traj, np.asarray(q_present, dtype=float))
        return traj

    def check_limits(self, q_bus: ArrayLike) -> None:
        """LimitError naming the first joint of ``q_bus`` (bus order [rad or m]) outside its calibrated
        limits, with the limits in a person's units (deg, mm on a slide)."""
        for i, (name, v, lo, hi) in enumerate(zip(self.joint_names, np.asarray(q_bus, dtype=float), self.lower, self.upper)):
            if not lo <= v <= hi:
                raise LimitError(
                    f"{name} = {self.joint_value(i, v)} is outside its limits {self.joint_value(i, lo, unit=False)} "
                    f"to {self.joint_value(i, hi)}"
                )

    def _check_goal(self, goal: np.ndarray) -> None:
        """RefusedError when holding the arm at ``goal`` (bus order) collides or needs too much torque."""
        full = checks.full_qpos(self.chain.model, self.joint_names, goal)
        problems = checks.check_goal(self.chain.model, full, self.joint_names, self.stall)
        if problems:
            raise RefusedError("refusing to move: " + "; ".join(problems), problems)

    def _check_path(self, traj: trajectory.JointTrajectory, q_present: np.ndarray) -> None:
        """RefusedError when the path collides."""
        # An arm that rested unpowered may lean on itself or the table: the contact it starts
        # in is allowed (not deeper), so it can move out of it.
        tolerance = max(1e-4, checks.penetration(self.chain.model, self.joint_names, np.clip(q_present, self.lower, self.upper)) + 5e-4)
        problems = checks.check_path(self.chain.model, traj, self.joint_names, penetration_tolerance=tolerance)
        if problems:
            raise RefusedError("refusing to move: the path collides " + "; ".join(problems), problems)

    def _plan_line(
        self, target: Target, q_present: np.ndarray, result: ik.IKResult, mode: str, speed: float
    ) -> trajectory.JointTrajectory:
        """A straight tip line to the IK goal, IK per waypoint warm-started from the previous one.

        The line ends at the goal's pose X_WG = FK(goal): in "pose" mode its full
        orientation is slerped, in "axis" mode only the tool axis follows, in
        "position" mode orientation is free. Waypoint IK makes no random
        restarts: a restart could jump to another branch, which the planner
        would report as a jump rather than as the real failure.
        """
        X_goal = self.X_WB @ self.chain.fk(result.q)  # X_WG
        X_goal[:3, 3] = target.position
        tool = np.asarray(self.config.tool_axis, dtype=float)
        kw = dict(
            position_tolerance=_POSITION_TOLERANCE,
            orientation_tolerance=target.orientation_tolerance,
            timeout=None,
            max_restarts=0,
            tool_axis=tool,
        )

        def solve_waypoint(X_W: np.ndarray, q_prev: np.ndarray) -> _BusResult:
            qc = self.chain_q(q_prev)
            # the line is planned in W (its fk is tip_pose); the chain solves in B
            X = self.X_BW @ X_W if np.ndim(X_W) == 2 else self.X_BW[:3, :3] @ X_W + self.X_BW[:3, 3]
            if mode == "pose":
                r = self.solver.solve(X, qc, mode="pose", **kw)
            elif mode == "axis":
                r = self.solver.solve(X[:3, 3], qc, mode="axis", axis=X[:3, :3] @ tool, **kw)
            else:  # a position line hands over points p_WT, shape (3,), not poses
                p = X[:3, 3] if np.ndim(X) == 2 else X
                r = self.solver.solve(p, qc, mode="position", **kw)
            return _BusResult(self.bus_q(r.q, q_prev), r.success, r.position_error)

        return cartesian.plan_line(
            q_present,
            X_goal if mode != "position" else target.position,
            solve=solve_waypoint,
            fk=self.tip_pose,
            limits=self.limits,
            speed=speed,
            tool_axis=tool if mode == "axis" else None,
        )

    def unreachable(self, target: Target, result: ik.IKResult, mode: str, q_seed: np.ndarray) -> UnreachableError:
        """The error for a target IK could not reach: how far the closest reachable point is,
        or, when the position itself is reachable, how far off the orientation stays."""
        closest = (self.X_WB @ self.chain.fk(result.q))[:3, 3]  # p_WE
        if within_reach_of_numbers(target) is target:
            best = self.closest_distance(target, q_seed)
        else:  # solved along its direction: the distance from the closest point found
            best = math.hypot(*(float(a) - float(b) for a, b in zip(target.position, closest)))
        where = f"target {format_position(target.position)} m"
        if best > 10 * _POSITION_TOLERANCE or mode == "position":
            msg = (
                f"{where} is out of reach for {self.config.name}: the closest reachable point is "
                f"{format_length(best)} away, at {format_position(closest)} m"
            )
        else:
            what = "orientation" if mode == "pose" else "tool axis direction"
            msg = (
                f"{where} is reachable by {self.config.name}, but not with that {what}: the best found has the tip "
                f"{result.position_error * 1000:.1f} mm away and the {what} {math.degrees(result.orientation_error):.2f} "
                f"deg off (tolerance {math.degrees(target.orientation_tolerance):g} deg, --orientation-tolerance); "
                "drop --rpy/--quat/--axis to reach the position alone"
            )
        return UnreachableError(msg, distance=best, closest=closest)

    def closest_distance(self, target: Target, q_seed: np.ndarray) -> float:
        """Distance [m] from the target position to the closest reachable tip position."""
        res = self.solver.solve(
            within_reach_of_numbers(target).expressed_in(self.X_BW).position, q_seed, mode="position", timeout=_IK_TIMEOUT,
            solutions=_IK_SOLUTIONS,
        )
        return float(res.position_error)

    def _amount(self, k: int, v: float) -> str:
        """A joint value in a person's units, unsigned when positive: mm on a slide, deg on a hinge."""
        return self.joint_value(k, v).lstrip("+")

    def shortfall(self, report: MoveReport) -> str:
        """Why a move ended short of its goal, from its report: the chain's joints whose last
        goal sent was clipped onto a limit, and those whose settle trim ended at its maximum
        (a servo too weak for the load); "" when the report shows neither."""
        sent = report.history.commanded[-1] if len(report.history.commanded) else report.goal
        reasons = []
        for k in sorted(self.chain_index.tolist()):  # the joints that move the tip
            name = self.joint_names[k]
            if k < len(report.at_limit) and report.at_limit[k]:
                side = "lower" if sent[k] <= 0.5 * (self.lower[k] + self.upper[k]) else "upper"
                reasons.append(
                    f"{name} is at its {side} limit ({self._amount(k, sent[k])}) and ends "
                    f"{self._amount(k, abs(report.goal[k] - report.final_positions[k]))} from its goal: "
                    "the goal sent cannot lead its sag there"
                )
            elif k < len(report.trim_saturated) and report.trim_saturated[k]:
                reasons.append(
                    f"{name} is saturated (its trim at the {self._amount(k, abs(report.trim[k]))} maximum) and ends "
                    f"{self._amount(k, abs(report.goal[k] - report.final_positions[k]))} from its goal: "
                    "its servo carries more load than the model expects"
                )
        if not reasons and not report.reached and not report.interrupted:
            reasons.append(f"the joints had not settled when the settle time ran out ({report.duration:.2f} s)")
        return "; ".join(reasons)

    def execute(
        self,
        bus: ServoBus,
        plan_or_trajectory: "Plan | trajectory.JointTrajectory",
        *,
        rate_hz: float = 100.0,
        on_cycle: Callable[[Cycle], None] | None = None,
        stop_event: threading.Event | None = None,
    ) -> MoveReport:
        """Stream a planned trajectory to an open bus (torque on; it must start at the present pose).

        The settle judges the tip (``loop.run``'s ``tip_distance``): it trims until the tip, by
        FK of the measured positions, is within ``loop_cycle.TIP_TOLERANCE`` of the goal's.
        """
        traj = plan_or_trajectory.trajectory if isinstance(plan_or_trajectory, Plan) else plan_or_trajectory
        tip_distance = None
        if not self.kinematic_only:
            p_goal = self.tip_pose(np.asarray(traj.sample(traj.duration), dtype=float))[:3, 3]

            def tip_distance(q: np.ndarray) -> float:
                return float(np.linalg.norm(self.tip_pose(q)[:3, 3] - p_goal))

        return loop.run(
            bus,
            traj,
            rate_hz=rate_hz,
            on_cycle=on_cycle,
            stop_event=stop_event,
            goal_offset=self.sag_offset,
            tip_distance=tip_distance,
            keep_held=self.off_chain,
        )


@dataclass(frozen=True)
class _BusResult:
    q: np.ndarray
    success: bool
    position_error: float
