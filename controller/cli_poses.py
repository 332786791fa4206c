"""The commands ``armctl pose save|list|delete``, ``armctl go NAME`` and ``armctl move --joints |
--relative`` (``controller.cli_motion`` hands ``move`` with those options here).

A joint-space move (``go``, ``move --joints``) runs as ``armctl home`` does, with ``move``'s checks:
the goal inside the calibrated limits, no collision at it or along the path, the holding torque
within the servos' (``Arm.plan_joints``), all before torque goes on; then the same loop
(``execute.plan_and_execute``) and a report of where the tip ended, measured. ``move --relative``
turns the offset into an absolute target from the present tip, which ``move`` then moves to.
"""

from __future__ import annotations

import argparse
import math

import numpy as np

from armctl.controller import cli_common, poses
from armctl.controller.execute import plan_and_execute
from armctl.controller.loop_types import Cycle
from armctl.controller.plot import plot_move
from armctl.drivers.base import ExitPolicy


def _joints_text(arm, q: np.ndarray) -> str:
    return ", ".join(f"{name} {arm.joint_value(i, v)}" for i, (name, v) in enumerate(zip(arm.joint_names, q)))


# ------------------------------------------------------------------ pose
def cmd_pose(args: argparse.Namespace, out: cli_common.Out) -> int:
    arm = cli_common.arm_from(args)
    out.data.update(arm=arm.config.name, path=str(arm.user.path))
    if args.pose_command == "save":
        return _save(args, out, arm)
    if args.pose_command == "delete":
        path = poses.delete(arm, args.name)
        out.data.update(deleted=args.name)
        out.say(f"{arm.config.name}: deleted pose {args.name} from {path}")
        return cli_common.EXIT_OK
    return _list(out, arm)


def _save(args: argparse.Namespace, out: cli_common.Out, arm) -> int:
    poses.check_name(arm, args.name)  # before the bus opens
    port = args.port or arm.user.settings.port
    # only reads: the exit policy must leave the arm as it is (torque as it was)
    with cli_common.open_bus(arm, port, out, exit_policy=ExitPolicy.HOLD) as bus:
        q = bus.read_positions()
        cli_common.refuse_uncalibrated(arm, bus, q)
        s = poses.save(arm, args.name, q, bus.limit_margin)
    where = "" if port else f" (the simulation's start pose, the {arm.config.home} keyframe: without --port every run starts there)"
    out.data.update(pose=s.name, joints=dict(zip(arm.joint_names, s.q.tolist())), replaced=s.replaced,
                    clipped=list(s.clipped), simulation=not port)
    out.say(f"{arm.config.name}: {'replaced' if s.replaced else 'saved'} pose {s.name} in {s.path}{where}")
    out.say(f"  {_joints_text(arm, s.q)}")
    if s.clipped:
        out.say(f"  saved at the calibrated limits: {', '.join(s.clipped)}")
    return cli_common.EXIT_OK


def _list(out: cli_common.Out, arm) -> int:
    saved = poses.saved(arm)
    frames = poses.keyframes(arm)
    out.data.update(poses={n: dict(v) for n, v in saved.items()}, keyframes=list(frames))
    if saved:
        out.say(f"{arm.config.name}: {len(saved)} saved pose{'s' if len(saved) > 1 else ''} in {arm.user.path}:")
        for name, values in saved.items():
            out.say(f"  {name:12s} {_joints_text(arm, poses.pose_q(arm, name, values))}")
    else:
        out.say(f"{arm.config.name}: no saved poses in {arm.user.path} (armctl pose save NAME saves the present one)")
    out.say(f"keyframes of the model: {', '.join(frames)}")
    return cli_common.EXIT_OK


# ------------------------------------------------------------------ go / move --joints
def cmd_go(args: argparse.Namespace, out: cli_common.Out) -> int:
    arm = cli_common.arm_from(args)
    goal = poses.resolve(arm, args.name)  # an unknown name: exit 2 before the bus opens
    cli_common.speed_from(args)
    rate = cli_common.rate_from(args, arm)
    label = f"{'pose' if goal.kind == 'pose' else 'keyframe'} {goal.name}"
    out.data.update(pose=goal.name, kind=goal.kind, clipped=list(goal.clipped))
    code = _joint_move(args, out, arm, goal.q, label, rate=rate)
    if code == cli_common.EXIT_OK and goal.clipped:  # the nearest pose inside the limits, not the one asked
        out.data["reached"] = False
        return out.finish(
            cli_common.EXIT_NOT_REACHED,
            f"{goal.name} pose not reached as asked: the calibrated limits ({arm.user.path}) clipped {', '.join(goal.clipped)}",
        )
    return code


def cmd_move_joints(args: argparse.Namespace, out: cli_common.Out) -> int:
    _refuse_cartesian_options(args, "--joints")
    arm = cli_common.arm_from(args)
    goal = poses.joint_goal(arm, args.joints, degrees=args.deg)
    cli_common.speed_from(args)
    rate = cli_common.rate_from(args, arm)
    cli_common.check_positive("--tolerance", args.tolerance, "m")
    cli_common.check_plot_viewer(args, arm)
    return _joint_move(args, out, arm, goal, "joints", rate=rate, tolerance=args.tolerance, plot=args.plot,
                       viewer=args.viewer, real_time_factor=args.real_time_factor)


def _refuse_cartesian_options(args: argparse.Namespace, what: str) -> None:
    given = [opt for opt, v in (("X Y Z", args.x is not None or args.y is not None or args.z is not None),
                                ("--linear", args.linear), ("--rpy", args.rpy is not None),
                                ("--quat", args.quat is not None), ("--axis", args.axis is not None),
                                ("--orientation-tolerance", args.orientation_tolerance is not None)) if v]
    if given:
        raise ValueError(f"{what} is a joint-space move: leave out {', '.join(given)} (those are for a tip target)")


def _joint_move(args: argparse.Namespace, out: cli_common.Out, arm, goal: np.ndarray, label: str, *, rate: float,
                tolerance: float | None = None, plot: str | None = None, viewer: bool = False,
                real_time_factor: float | None = None) -> int:
    """Plan (with the checks), torque on, stream, report: the path of ``go`` and ``move --joints``."""
    goal_tip = None if arm.kinematic_only else arm.tip_pose(goal)[:3, 3]
    shown = None

    def starting(traj) -> None:
        nonlocal shown
        shown = cli_common.start_viewer(bus) if viewer else None
        out.say(f"{arm.config.name}: moving to {label}, {traj.duration:.2f} s")
        out.say(f"  {_joints_text(arm, goal)}")

    def on_cycle(c: Cycle) -> None:
        if goal_tip is None:
            out.progress(f"  {c.elapsed:5.2f} s  {c.phase:8s} joint distance {math.degrees(c.distance):6.2f} deg")
        else:
            d = float(np.linalg.norm(arm.tip_pose(c.measured)[:3, 3] - goal_tip))
            out.progress(f"  {c.elapsed:5.2f} s  {c.phase:8s} distance {d * 1000:7.1f} mm")

    with cli_common.open_bus(arm, args.port, out, real_time_factor=real_time_factor) as bus:
        q0 = bus.read_positions()
        cli_common.refuse_uncalibrated(arm, bus, q0)
        report = plan_and_execute(arm, bus, lambda q: arm.plan_joints(goal, q, speed=args.speed), rate_hz=rate,
                                  start=q0, before_stream=starting, on_cycle=on_cycle,
                                  stop_event=cli_common.stop_event()).report
        out.end_progress()
        q_end = bus.read_positions()
        if shown is not None:
            out.say("the viewer shows the arm: close its window to end")
            shown.join()
    err = None
    if goal_tip is not None:
        tip = arm.tip_pose(q_end)[:3, 3]
        err = float(np.linalg.norm(tip - goal_tip))
        out.data.update(tip=tip, goal_tip=goal_tip, tip_error=err)
    reached = report.reached and (tolerance is None or err is None or err < tolerance)
    out.data.update(
        arm=arm.config.name,
        reached=reached,
        interrupted=report.interrupted,
        goal=dict(zip(arm.joint_names, goal.tolist())),
        joints=dict(zip(arm.joint_names, q_end.tolist())),
        final_joint_error=report.final_joint_error,
        rate_hz=rate,
        **cli_common.loop_data(report),
    )
    if plot:
        plot_move(plot, arm, report, report.history.measured[0] if len(report.history.measured) else goal, goal,
                  target=goal_tip)
        out.say(f"plot written to {plot}")
    if report.interrupted:
        return out.finish(cli_common.EXIT_NOT_REACHED, cli_common.INTERRUPTED)
    where = f"tip at {cli_common.vec(tip)} m, {err * 1000:.2f} mm from the goal's" if err is not None else \
        f"joints {math.degrees(report.final_joint_error):.2f} deg from the goal"
    out.say(f"done in {report.duration:.2f} s: {where} ({cli_common.loop_counts(report)})")
    if not report.reached:
        return out.finish(cli_common.EXIT_NOT_REACHED, "; ".join(filter(None, [f"{label} not reached", arm.shortfall(report)])))
    if not reached:
        return out.finish(cli_common.EXIT_NOT_REACHED, f"{label} not reached: tip error {err * 1000:.2f} mm "
                                            f"(tolerance {tolerance * 1000:.1f} mm)")
    return cli_common.EXIT_OK


# ------------------------------------------------------------------ move --relative
def relative_to_absolute(args: argparse.Namespace, out: cli_common.Out) -> None:
    """The present tip (read from the bus, or the simulation's start) plus the offset: X Y Z of ``args``."""
    if args.x is not None or args.y is not None or args.z is not None:
        raise ValueError("--relative moves from the present tip: leave out X Y Z")
    arm = cli_common.arm_from(args)
    arm.require_driven_chain()
    frame: poses.Frame = "tool" if args.tool else "base"
    port = args.port or arm.user.settings.port
    # only reads (the move opens the bus again): the exit policy leaves the arm as it is, and the
    # driver's warnings wait for the move's own open so each is said once
    with arm.open_bus(port, exit_policy=ExitPolicy.HOLD) as bus:
        q = bus.read_positions()
        cli_common.refuse_uncalibrated(arm, bus, q)
    p_start, p_target = poses.relative_target(arm, q, args.relative, frame)
    out.data.update(relative=list(map(float, args.relative)), frame=frame, start_tip=p_start)
    out.say(f"{arm.config.name}: the tip is at {cli_common.vec(p_start)} m; {cli_common.vec(args.relative)} m along the "
            f"{'tool' if args.tool else 'base'} frame's axes")
    args.x, args.y, args.z = (float(v) for v in p_target)
    args.relative, args.tool = None, False  # now an absolute target


def check_move_options(args: argparse.Namespace) -> None:
    """``move``'s --deg goes with --joints, --tool with --relative."""
    if args.deg and args.joints is None:
        raise ValueError("--deg gives --joints values in degrees: add --joints Q1 ... Qn")
    if args.tool and args.relative is None:
        raise ValueError("--tool gives the --relative offset in the tool frame: add --relative DX DY DZ")


# ------------------------------------------------------------------ arguments
def add_move_options(p: argparse.ArgumentParser) -> None:
    """``move --joints`` / ``--relative``."""
    g = p.add_mutually_exclusive_group()
    g.add_argument("--joints", nargs="+", type=float, metavar="Q",
                   help="a joint-space move: one value per servo joint in arm.toml order (gripper included) [rad, m on a slide]")
    g.add_argument("--relative", nargs=3, type=float, metavar=("DX", "DY", "DZ"),
                   help="move the tip by this much from where it is [m], along the base (world) axes")
    p.add_argument("--deg", action="store_true", help="--joints values in deg (mm on a slide), as armctl where prints them")
    p.add_argument("--tool", action="store_true", help="--relative along the tool (tip) frame's axes instead")


def add_parsers(sub: argparse._SubParsersAction) -> None:
    """``pose save|list|delete`` and ``go NAME``."""
    p = sub.add_parser("pose", help="save, list or delete named poses (joint angles, gripper included)")
    verbs = p.add_subparsers(dest="pose_command", metavar="{save,list,delete}", required=True, parser_class=cli_common.Parser)
    q = verbs.add_parser("save", help="save the present joint angles as NAME (in the user config file)")
    q.add_argument("name", metavar="NAME", help="a simple identifier, not a keyframe's name (home, rest)")
    cli_common.add_common(q)
    q = verbs.add_parser("list", help="the saved poses and the model's keyframes")
    cli_common.add_common(q, port=False)
    q = verbs.add_parser("delete", help="delete the saved pose NAME")
    q.add_argument("name", metavar="NAME")
    cli_common.add_common(q, port=False)
    p.set_defaults(func=cmd_pose)

    p = sub.add_parser("go", help="move to a saved pose or a keyframe of the model (joint space, move's checks)")
    p.add_argument("name", metavar="NAME", help="a saved pose (armctl pose list) or a keyframe (home, rest)")
    cli_common.add_common(p)
    cli_common.add_speed(p)
    cli_common.add_rate(p)
    p.set_defaults(func=cmd_go)
