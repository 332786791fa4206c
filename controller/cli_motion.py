"""The commands that move the tip or read where it is: ``armctl move X Y Z``, ``ik``, ``where``,
``home``, ``rest`` and ``grip`` (``move --joints`` / ``--relative``: ``controller.cli_poses``).

A move is planned and checked before torque goes on (``execute.plan_and_execute``); the report
is measured at the end: the tip's distance from the target, by FK of the positions read.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from armctl.controller import cli_common, cli_poses, gripper, trajectory
from armctl.controller.arm import Arm, UnreachableError
from armctl.controller.target import Target
from armctl.controller.execute import plan_and_execute
from armctl.controller.loop_types import Cycle
from armctl.controller.plot import plot_move
from armctl.drivers.base import ExitPolicy
from armctl.models.errors import ServoFault


def _target(args: argparse.Namespace, arm: Arm) -> Target:
    tol = args.orientation_tolerance
    if tol is not None:
        if not math.isfinite(tol):
            raise ValueError(f"--orientation-tolerance must be a number of degrees, got {tol:g}")
        tol = math.radians(tol)
    else:
        tol = arm.user.settings.orientation_tolerance
    return Target.parse((args.x, args.y, args.z), rpy=args.rpy, quat=args.quat, axis=args.axis, orientation_tolerance=tol)


def _ik_start(args: argparse.Namespace, arm: Arm, out: cli_common.Out) -> tuple[np.ndarray, str]:
    """Where ``move`` would start (bus order [rad]) and what that is: the present pose on a bus
    (--port or [settings] port), else the simulation's start, the home keyframe."""
    port = args.port or arm.user.settings.port
    if port:
        with cli_common.open_bus(arm, port, out, exit_policy=ExitPolicy.HOLD) as bus:  # reads only
            q = bus.read_positions()
            cli_common.refuse_uncalibrated(arm, bus, q)
        where = "present pose"
    else:
        q, where = arm.config.keyframe(arm.config.home), f"{arm.config.home} keyframe"
    if args.seed_mid:
        q, where = arm.bus_q(arm.chain.mid_range(), q), "middle of the limits"
    return q, where


def cmd_ik(args: argparse.Namespace, out: cli_common.Out) -> int:
    arm = cli_common.arm_from(args)
    target = _target(args, arm)
    t0 = time.perf_counter()
    try:
        if arm.kinematic_only:  # no servo drives the whole chain: IK alone (move refuses this arm)
            seed = "middle of the limits"
            result, mode = arm.solve(target, None)
            if not result.success:
                raise arm.unreachable(target, result, mode, result.q)
        else:
            q_start, seed = _ik_start(args, arm, out)
            t0 = time.perf_counter()
            # what move plans: the same IK seed, collision and holding-torque checks, and path
            plan = arm.plan(target, q_start)
            result, mode = plan.result, plan.mode
    except UnreachableError as e:
        out.data["closest_distance"] = e.distance if math.isfinite(e.distance) else None  # JSON has no inf
        raise
    elapsed = time.perf_counter() - t0
    out.data.update(
        arm=arm.config.name,
        mode=mode,
        seed=seed,
        success=result.success,
        joints=dict(zip(arm.chain.joint_names, result.q.tolist())),
        position_error=result.position_error,
        orientation_error=result.orientation_error,
        iterations=result.iterations,
        restarts=result.restarts,
        solve_time=elapsed,
    )
    out.say(
        f"{arm.config.name}: {mode} IK from the {seed} in {elapsed * 1000:.1f} ms "
        f"({result.iterations} iterations, {result.restarts} restarts)"
    )
    for name, v in zip(arm.chain.joint_names, result.q):
        out.say(f"  {name:16s} {v:+.5f} rad  {math.degrees(v):+8.2f} deg")
    out.say(f"tip error {result.position_error * 1000:.4f} mm, {math.degrees(result.orientation_error):.4f} deg")
    return cli_common.EXIT_OK


def cmd_move(args: argparse.Namespace, out: cli_common.Out) -> int:
    if args.joints is not None or args.relative is not None or args.deg or args.tool:
        cli_poses.check_move_options(args)
        if args.joints is not None:
            return cli_poses.cmd_move_joints(args, out)
        cli_poses.relative_to_absolute(args, out)  # X Y Z from the present tip; then the move below
    missing = [axis.upper() for axis in "xyz" if getattr(args, axis) is None]
    if missing:  # X Y Z are optional to argparse only so that --joints / --relative can stand instead
        raise ValueError(f"the following arguments are required: {', '.join(missing)} "
                         "(or --joints Q1 ... Qn, or --relative DX DY DZ)")
    arm = cli_common.arm_from(args)
    target = _target(args, arm)
    speed = cli_common.speed_from(args)
    rate = cli_common.rate_from(args, arm)
    cli_common.check_positive("--tolerance", args.tolerance, "m")
    arm.require_driven_chain()
    cli_common.check_plot_viewer(args, arm)
    goal_tip = target.position

    def on_cycle(c: Cycle) -> None:
        d = float(np.linalg.norm(arm.tip_pose(c.measured)[:3, 3] - goal_tip))
        out.progress(f"  {c.elapsed:5.2f} s  {c.phase:8s} distance {d * 1000:7.1f} mm")

    viewer = None

    def starting(plan) -> None:  # the plan that runs, once it is accepted
        nonlocal viewer
        viewer = cli_common.start_viewer(bus) if args.viewer else None
        out.say(
            f"{arm.config.name}: moving to {cli_common.vec(target.position)} m ({plan.mode}"
            f"{', straight line' if args.linear else ''}), {plan.trajectory.duration:.2f} s"
        )

    with cli_common.open_bus(arm, args.port, out, real_time_factor=args.real_time_factor) as bus:
        q0 = bus.read_state().positions
        cli_common.refuse_uncalibrated(arm, bus, q0)
        ran = plan_and_execute(arm, bus, arm.planner(target, linear=args.linear, speed=speed),
                               rate_hz=rate, start=q0, before_stream=starting, on_cycle=on_cycle,
                               stop_event=cli_common.stop_event())
        out.end_progress()
        time.sleep(0.05)
        q_end = bus.read_positions()
        if viewer is not None:
            out.say("the viewer shows the arm: close its window to end")
            viewer.join()
    plan, report = ran.plan, ran.report
    tip = arm.tip_pose(q_end)
    err = float(np.linalg.norm(tip[:3, 3] - target.position))
    out.data.update(
        arm=arm.config.name,
        mode=plan.mode,
        reached=report.reached and err < args.tolerance,
        interrupted=report.interrupted,
        tip_error=err,
        tip=tip[:3, 3],
        joints=dict(zip(arm.joint_names, q_end.tolist())),
        rate_hz=rate,
        **cli_common.loop_data(report),
    )
    if args.plot:
        plot_move(args.plot, arm, report, ran.start, plan.goal, target=target.position)
        out.say(f"plot written to {args.plot}")
    if report.interrupted:
        return out.finish(cli_common.EXIT_NOT_REACHED, cli_common.INTERRUPTED)
    out.say(f"done in {report.duration:.2f} s: tip at {cli_common.vec(tip[:3, 3])} m, error {err * 1000:.2f} mm"
            f" ({cli_common.loop_counts(report)})")
    if err >= args.tolerance:
        why = f"target not reached: tip error {err * 1000:.2f} mm (tolerance {args.tolerance * 1000:.1f} mm)"
        return out.finish(cli_common.EXIT_NOT_REACHED, "; ".join(filter(None, [why, arm.shortfall(report)])))
    return cli_common.EXIT_OK


def cmd_where(args: argparse.Namespace, out: cli_common.Out) -> int:
    """The pose, also with a latched hardware error: the state read that reports it is printed, then the
    error with its remedy (exit 3: the arm is in a fault until it is cleared)."""
    arm = cli_common.arm_from(args)
    fault: ServoFault | None = None
    with cli_common.open_bus(arm, args.port, out) as bus:
        try:
            q = bus.read_positions()
        except ServoFault as e:
            positions = getattr(e.state, "positions", None)
            if positions is None or not np.all(np.isfinite(positions)):
                raise
            q, fault = np.asarray(positions, dtype=float), e
        uncalibrated = arm.uncalibrated(q, bus.limit_margin)
    out.data.update(arm=arm.config.name, joints=dict(zip(arm.joint_names, q.tolist())))
    slides = any(j.is_slide for j in arm.config.joints)
    out.say(f"{arm.config.name} joints [deg{', mm for slides' if slides else ''}]:")
    for j, v in zip(arm.config.joints, q):
        out.say(f"  {j.name:16s} {v * 1000:+8.2f} mm" if j.is_slide else f"  {j.name:16s} {math.degrees(v):+8.2f}")
    if not arm.kinematic_only:
        X = arm.tip_pose(q)
        out.data.update(tip=X[:3, 3], tip_rotation=X[:3, :3])
        out.say(f"tip {arm.config.tip} at {cli_common.vec(X[:3, 3])} m")
    if uncalibrated:
        out.data["warning"] = uncalibrated
        cli_common.warn(uncalibrated)
    if fault is not None:
        out.data.update(fault={"servo_id": fault.servo_id, "errors": list(fault.errors)})
        raise fault  # after the pose: one line naming servo, error and remedy, exit 3
    return cli_common.EXIT_OK


def cmd_named(args: argparse.Namespace, out: cli_common.Out) -> int:
    arm = cli_common.arm_from(args)
    name = arm.config.home if args.command == "home" else arm.config.rest
    goal, clipped = arm.clipped(arm.config.keyframe(name))
    speed = cli_common.speed_from(args)
    rate = cli_common.rate_from(args, arm)
    with cli_common.open_bus(arm, args.port, out) as bus:
        q0 = bus.read_positions()
        cli_common.refuse_uncalibrated(arm, bus, q0)
        report = plan_and_execute(arm, bus, lambda q: trajectory.plan_joint_move(q, goal, arm.limits, speed=speed),
                                  rate_hz=rate, start=q0, stop_event=cli_common.stop_event()).report
    as_asked = report.reached and not clipped
    out.data.update(arm=arm.config.name, pose=name, reached=as_asked, clipped=clipped, final_joint_error=report.final_joint_error)
    if clipped:  # the nearest pose inside the limits, not the one asked
        out.say(f"{arm.config.name}: {name} pose within the calibrated limits "
                f"{'reached' if report.reached else 'not reached'} in {report.duration:.2f} s")
        return out.finish(
            cli_common.EXIT_NOT_REACHED,
            f"{name} pose not reached as asked: the calibrated limits ({arm.user.path}) clipped {', '.join(clipped)}",
        )
    out.say(f"{arm.config.name}: {name} pose {'reached' if report.reached else 'not reached'} in {report.duration:.2f} s")
    return cli_common.EXIT_OK if report.reached else cli_common.EXIT_NOT_REACHED


def cmd_grip(args: argparse.Namespace, out: cli_common.Out) -> int:
    arm = cli_common.arm_from(args)
    action, width = gripper.parse_action(args.action)
    geometry = gripper.arm_geometry(arm)
    gripper.grip_fraction(arm.config, geometry, args.force)  # a bad --force or width before the bus opens
    if width is not None:
        geometry.angle(width)
    with cli_common.open_bus(arm, args.port, out) as bus:
        cli_common.refuse_uncalibrated(arm, bus, bus.read_positions())
        r = gripper.grip(bus, arm.config, geometry, action, width=width, force=args.force)
    out.data.update(arm=arm.config.name, action=action, width=r.width, angle=r.angle, holding=r.holding,
                    force=r.force if action != "open" else None, load=r.load, current_limited=r.current_limited)
    if action == "close" or r.holding:
        what = f"holding an object about {r.width * 1000:.0f} mm wide" if r.holding else "closed on nothing"
        out.data["result"] = what
        out.say(f"{arm.config.name}: gripper {what} (jaw at {math.degrees(r.angle):.1f} deg, grip {r.force:.1f} N)")
    else:
        out.say(f"{arm.config.name}: gripper open {r.width * 1000:.1f} mm (jaw at {math.degrees(r.angle):.1f} deg)")
    return cli_common.EXIT_OK


# ------------------------------------------------------------------ arguments
def add_parsers(sub: argparse._SubParsersAction) -> None:
    """``move``, ``ik``, ``where``, ``home``, ``rest`` and ``grip``."""
    p = sub.add_parser("move", help="move the tip to X Y Z [m] (or --joints, --relative)")
    cli_common.add_target(p, optional=True)
    cli_common.add_common(p)
    p.add_argument("--linear", action="store_true", help="straight Cartesian line")
    cli_common.add_speed(p)
    cli_common.add_rate(p)
    p.add_argument("--tolerance", type=float, default=0.001, help="tip error counted as reached [m] (default 0.001)")
    p.add_argument("--plot", metavar="PNG", help="write a PNG of the motion (needs: pip install 'armctl[plot]')")
    p.add_argument("--viewer", action="store_true", help="show the simulated arm in MuJoCo's viewer (needs a display)")
    cli_common.add_real_time_factor(p)
    cli_poses.add_move_options(p)
    p.set_defaults(func=cmd_move)

    p = sub.add_parser("ik", help="what move would do for X Y Z [m]: the joint angles, after move's checks (no motion)")
    cli_common.add_target(p)
    cli_common.add_common(p)
    p.add_argument("--seed-mid", action="store_true",
                   help="seed from the middle of the limits (default: as move: the present pose on a bus, else home)")
    p.set_defaults(func=cmd_ik)

    p = sub.add_parser("where", help="present joint angles and tip pose")
    cli_common.add_common(p)
    p.set_defaults(func=cmd_where)

    for name in ("home", "rest"):
        p = sub.add_parser(name, help=f"move to the {name} pose")
        cli_common.add_common(p)
        cli_common.add_speed(p)
        cli_common.add_rate(p)
        p.set_defaults(func=cmd_named)

    p = sub.add_parser("grip", help="open or close the gripper, or set its width [mm]; close reports what it holds")
    p.add_argument("action", metavar="open|close|WIDTH_MM", help="open, close (until the jaws stop on something), or a width [mm]")
    cli_common.add_common(p)
    p.add_argument("--force", type=float, default=None, metavar="N",
                   help="grip force at the jaw [N] (default a quarter of the servo's stall torque; at most half)")
    p.set_defaults(func=cmd_grip)
