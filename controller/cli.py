"""The ``armctl`` command.

Exit codes: 0 done; 1 target not reached or unreachable (or refused as
unsafe); 2 usage or configuration error; 3 hardware or communication fault.
Every error is one line on stderr; ``--json`` prints one JSON object on stdout.
A reader that closes stdout early (``armctl where | head -1``) ends nothing:
the run goes on with its output dropped and exits with its own code.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import re
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, NoReturn

import numpy as np

from armctl.drivers.errors import (
    ArmError,
    CommError,
    ConfigError,
    LimitError,
    ModelError,
    NotConnectedError,
    ServoFault,
)

if TYPE_CHECKING:
    from armctl.controller.arm import Arm
    from armctl.drivers.base import ServoBus

EXIT_OK, EXIT_NOT_REACHED, EXIT_USAGE, EXIT_FAULT = 0, 1, 2, 3


# A number argparse must take as a positional, not an option: "-1e-2", "-.5", "-inf", "-nan" too
# (argparse's own pattern knows only "-1" and "-1.5"; none of armctl's options looks like a number).
_NEGATIVE_NUMBER = re.compile(r"^-(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$|^-(inf|infinity|nan)$", re.IGNORECASE)


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (exit 2), so a typo never prints a wall of usage."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._negative_number_matcher = _NEGATIVE_NUMBER

    def error(self, message: str) -> NoReturn:
        sys.stderr.write(f"{self.prog}: error: {message} (see {self.prog} --help)\n")
        raise SystemExit(EXIT_USAGE)


class _Out:
    """Plain lines for people, or one JSON object for scripts (``finish`` prints it, once per run)."""

    def __init__(self, as_json: bool) -> None:
        self.as_json = as_json
        self.data: dict[str, Any] = {}
        self.live = not as_json and sys.stdout.isatty()
        self.finished = False

    def say(self, line: str) -> None:
        if not self.as_json:
            _write_stdout(line + "\n")

    def progress(self, line: str) -> None:
        if self.live:
            _write_stdout("\r\033[K" + line)

    def end_progress(self) -> None:
        if self.live:
            _write_stdout("\r\033[K")

    def finish(self, code: int, error: str | None = None) -> int:
        """End the run with ``code`` (and its error line); the first call prints, later ones only return."""
        if self.finished:
            return code
        self.finished = True
        if error:
            if self.as_json:
                self.data["error"] = error
            else:
                self.end_progress()
                with contextlib.suppress(BrokenPipeError):
                    print(f"armctl: {error}", file=sys.stderr, flush=True)
        if self.as_json:
            self.data["exit_code"] = code
            _write_stdout(json.dumps(self.data, default=_jsonable) + "\n")
        return code


_STDOUT_GONE = False


def _write_stdout(text: str) -> None:
    """Write and flush stdout; once its reader has gone (EPIPE), drop this and all later output.

    Python ignores SIGPIPE, so a closed pipe is a BrokenPipeError on write; stdout is then pointed
    at /dev/null so the flush at exit cannot fail again (Python's docs, "Note on SIGPIPE")."""
    if _STDOUT_GONE:
        return
    try:
        sys.stdout.write(text)
        sys.stdout.flush()
    except BrokenPipeError:
        _drop_stdout()


def _drop_stdout() -> None:
    global _STDOUT_GONE
    _STDOUT_GONE = True
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())
    os.close(devnull)


def _jsonable(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    return str(v)


def _deg(q: np.ndarray) -> str:
    return " ".join(f"{math.degrees(v):8.2f}" for v in q)


# ---------------------------------------------------------------- commands
def _load(args: argparse.Namespace):
    from armctl.controller.arm import Arm

    return Arm.load(args.arm, getattr(args, "config", None))


def _target(args: argparse.Namespace, arm: "Arm"):
    from armctl.controller.target import Target

    tol = args.orientation_tolerance
    if tol is not None:
        if not math.isfinite(tol):
            raise ValueError(f"--orientation-tolerance must be a number of degrees, got {tol:g}")
        tol = math.radians(tol)
    else:
        tol = arm.user.settings.orientation_tolerance
    return Target.parse((args.x, args.y, args.z), rpy=args.rpy, quat=args.quat, axis=args.axis, orientation_tolerance=tol)


def _check_speed(speed: float) -> None:
    if not 0 < speed <= 1:
        raise ValueError(f"--speed must be a fraction in (0, 1], got {speed:g}")


def _rate(args: argparse.Namespace, arm: "Arm") -> float:
    """The control rate [Hz]: --rate, else [settings] rate_hz, else the default; checked before the bus
    opens (torque on already writes goals)."""
    from armctl.controller.config import RATE_HZ_DEFAULT, RATE_RANGE_HZ

    if args.rate is None:
        return arm.user.settings.rate_hz or RATE_HZ_DEFAULT
    lo, hi = RATE_RANGE_HZ
    if not lo <= args.rate <= hi:  # nan fails too
        raise ValueError(f"--rate must be within {lo:g}..{hi:g} Hz, got {args.rate:g} Hz")
    return float(args.rate)


def _refuse_uncalibrated(arm: "Arm", bus: "ServoBus", q: np.ndarray) -> None:
    """ConfigError (before torque on) when the servos read where no joint of the model can be."""
    why = arm.uncalibrated(q, bus.limit_margin)
    if why:
        raise ConfigError(why)


def _ik_start(args: argparse.Namespace, arm: "Arm", out: _Out) -> tuple[np.ndarray, str]:
    """Where ``move`` would start (bus order [rad]) and what that is: the present pose on a bus
    (--port or [settings] port), else the simulation's start, the home keyframe."""
    from armctl.drivers.base import ExitPolicy

    port = args.port or arm.user.settings.port
    if port:
        with _open_bus(arm, port, out, exit_policy=ExitPolicy.HOLD) as bus:  # reads only
            q = bus.read_positions()
            _refuse_uncalibrated(arm, bus, q)
        where = "present pose"
    else:
        q, where = arm.config.keyframe(arm.config.home), f"{arm.config.home} keyframe"
    if args.seed_mid:
        q, where = arm.bus_q(arm.chain.mid_range(), q), "middle of the limits"
    return q, where


def cmd_ik(args: argparse.Namespace, out: _Out) -> int:
    from armctl.controller.arm import UnreachableError

    arm = _load(args)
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
    return EXIT_OK


def cmd_move(args: argparse.Namespace, out: _Out) -> int:
    if args.joints is not None or args.relative is not None or args.deg or args.tool:
        from armctl.controller.cli_poses import cmd_move_other

        return cmd_move_other(args, out)
    missing = [axis.upper() for axis in "xyz" if getattr(args, axis) is None]
    if missing:  # X Y Z are optional to argparse only so that --joints / --relative can stand instead
        raise ValueError(f"the following arguments are required: {', '.join(missing)} "
                         "(or --joints Q1 ... Qn, or --relative DX DY DZ)")
    arm = _load(args)
    target = _target(args, arm)
    _check_speed(args.speed)
    rate = _rate(args, arm)
    _check_positive("--tolerance", args.tolerance, "m")
    arm.require_driven_chain()
    if args.plot:
        from armctl.controller.plot import require

        require(args.plot)  # before anything moves
    if args.viewer:
        _check_viewer(args.port or arm.user.settings.port)
    with _open_bus(arm, args.port, out, speed=args.sim_speed) as bus:
        state = bus.read_state()
        q0 = state.positions
        _refuse_uncalibrated(arm, bus, q0)
        plan = arm.plan(target, q0, linear=args.linear, speed=args.speed)  # raises before any motion
        goal_tip = target.position

        def on_tick(t) -> None:
            d = float(np.linalg.norm(arm.tip_pose(t.measured)[:3, 3] - goal_tip))
            out.progress(f"  {t.elapsed:5.2f} s  {t.phase.value if hasattr(t.phase, 'value') else t.phase:8s} distance {d * 1000:7.1f} mm")

        viewer = _start_viewer(bus) if args.viewer else None
        bus.torque(True)  # only now: an unreachable or refused target sends nothing
        q1 = bus.read_positions()
        if np.max(np.abs(q1 - q0)) > 0.02:  # the arm moved (sagged) while planning
            plan = arm.plan(target, q1, linear=args.linear, speed=args.speed)
        # the plan that runs, once it is accepted
        out.say(
            f"{arm.config.name}: moving to {_vec(target.position)} m ({plan.mode}"
            f"{', straight line' if args.linear else ''}), {plan.trajectory.duration:.2f} s"
        )
        report = arm.execute(bus, plan, rate_hz=rate, on_tick=on_tick, stop_event=_sigint_event())
        out.end_progress()
        time.sleep(0.05)
        q_end = bus.read_positions()
        if viewer is not None:
            out.say("the viewer shows the arm: close its window to end")
            viewer.join()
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
        duration=report.duration,
        ticks=report.ticks,
        overruns=report.overruns,
        retries=report.retries,
    )
    if args.plot:
        from armctl.controller.plot import plot_move

        plot_move(args.plot, arm, report, q0, plan.goal, target=target.position)
        out.say(f"plot written to {args.plot}")
    if report.interrupted:
        return out.finish(EXIT_NOT_REACHED, "interrupted: the arm was stopped smoothly and holds where it is")
    out.say(
        f"done in {report.duration:.2f} s: tip at {_vec(tip[:3, 3])} m, error {err * 1000:.2f} mm"
        f" ({report.ticks} ticks, {report.overruns} overruns, {report.retries} retries)"
    )
    if err >= args.tolerance:
        return out.finish(EXIT_NOT_REACHED, "; ".join(filter(None, [f"target not reached: tip error {err * 1000:.2f} mm (tolerance {args.tolerance * 1000:.1f} mm)", arm.shortfall(report)])))
    return EXIT_OK


def _check_positive(option: str, value: float, unit: str) -> None:
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"{option} must be a positive number [{unit}], got {value:g}")


def cmd_where(args: argparse.Namespace, out: _Out) -> int:
    """The pose, also with a latched hardware error: the state read that reports it is printed, then the
    error with its remedy (exit 3: the arm is in a fault until it is cleared)."""
    arm = _load(args)
    fault: ServoFault | None = None
    with _open_bus(arm, args.port, out) as bus:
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
        out.say(f"tip {arm.config.tip} at {_vec(X[:3, 3])} m")
    if uncalibrated:
        out.data["warning"] = uncalibrated
        _warn(uncalibrated)
    if fault is not None:
        out.data.update(fault={"servo_id": fault.servo_id, "errors": list(fault.errors)})
        raise fault  # after the pose: one line naming servo, error and remedy, exit 3
    return EXIT_OK


def cmd_named(args: argparse.Namespace, out: _Out) -> int:
    from armctl.controller import trajectory

    arm = _load(args)
    name = arm.config.home if args.command == "home" else arm.config.rest
    goal, clipped = arm.clipped(arm.config.keyframe(name))
    _check_speed(args.speed)
    rate = _rate(args, arm)
    with _open_bus(arm, args.port, out) as bus:
        _refuse_uncalibrated(arm, bus, bus.read_positions())
        bus.torque(True)
        traj = trajectory.plan_joint_move(bus.read_positions(), goal, arm.limits, speed=args.speed)
        report = arm.execute(bus, traj, rate_hz=rate, stop_event=_sigint_event())
    as_asked = report.reached and not clipped
    out.data.update(arm=arm.config.name, pose=name, reached=as_asked, clipped=clipped, final_joint_error=report.final_joint_error)
    if clipped:  # the nearest pose inside the limits, not the one asked
        out.say(f"{arm.config.name}: {name} pose within the calibrated limits "
                f"{'reached' if report.reached else 'not reached'} in {report.duration:.2f} s")
        return out.finish(
            EXIT_NOT_REACHED,
            f"{name} pose not reached as asked: the calibrated limits ({arm.user.path}) clipped {', '.join(clipped)}",
        )
    out.say(f"{arm.config.name}: {name} pose {'reached' if report.reached else 'not reached'} in {report.duration:.2f} s")
    return EXIT_OK if report.reached else EXIT_NOT_REACHED


def cmd_grip(args: argparse.Namespace, out: _Out) -> int:
    from armctl.controller import gripper

    arm = _load(args)
    action, width = gripper.parse_action(args.action)
    geometry = gripper.arm_geometry(arm)
    gripper.grip_fraction(arm.config, geometry, args.force)  # a bad --force or width before the bus opens
    if width is not None:
        geometry.angle(width)
    with _open_bus(arm, args.port, out) as bus:
        _refuse_uncalibrated(arm, bus, bus.read_positions())
        r = gripper.grip(bus, arm.config, geometry, action, width=width, force=args.force)
    out.data.update(arm=arm.config.name, action=action, width=r.width, angle=r.angle, holding=r.holding,
                    force=r.force if action != "open" else None, load=r.load, current_limited=r.current_limited)
    if action == "close" or r.holding:
        what = f"holding an object about {r.width * 1000:.0f} mm wide" if r.holding else "closed on nothing"
        out.data["result"] = what
        out.say(f"{arm.config.name}: gripper {what} (jaw at {math.degrees(r.angle):.1f} deg, grip {r.force:.1f} N)")
    else:
        out.say(f"{arm.config.name}: gripper open {r.width * 1000:.1f} mm (jaw at {math.degrees(r.angle):.1f} deg)")
    return EXIT_OK


def cmd_torque(args: argparse.Namespace, out: _Out) -> int:
    arm = _load(args)
    from armctl.drivers.base import ExitPolicy

    on = args.state == "on"
    # the exit policy must not undo what was asked: hold keeps torque as it is
    with _open_bus(arm, args.port, out, exit_policy=ExitPolicy.HOLD) as bus:
        bus.torque(on)
    out.data.update(arm=arm.config.name, torque=on)
    out.say(f"{arm.config.name}: torque {'on (goal = present)' if on else 'off'}")
    return EXIT_OK


def cmd_reboot(args: argparse.Namespace, out: _Out) -> int:
    """Dynamixel: reboot, then goal = present and torque back where it was on (``--torque-on``: on for all).
    Feetech has no reboot instruction: a latched error fails naming the power cycle (exit 3), and with
    none latched nothing is sent and armctl says so."""
    arm = _load(args)
    from armctl.drivers.base import ExitPolicy

    with _open_bus(arm, args.port, out, exit_policy=ExitPolicy.HOLD) as bus:
        ids = tuple(args.ids) if args.ids else bus.ids
        bus.reboot(ids)  # Feetech: ServoFault (exit 3) naming the power cycle when an error is latched
        if args.torque_on:
            bus.torque(True)
        status = bus.status()
    rebooted = list(ids) if bus.reboots else []
    out.data.update(arm=arm.config.name, rebooted=rebooted, status=[s.__dict__ for s in status])
    if bus.reboots:
        out.say(f"{arm.config.name}: rebooted {', '.join(map(str, ids))} (goal = present, torque as it was)")
    else:
        out.say(
            f"{arm.config.name}: nothing rebooted: these servos have no reboot instruction, and none reports an error"
        )
    for s in status:
        torque = "" if s.torque_enabled is None else f", torque {'on' if s.torque_enabled else 'off'}"
        out.say(f"  id {s.id:3d} {s.joint:16s} {'ok' if s.ok else ', '.join(s.errors)}{torque}")
    still = [s for s in status if s.id in ids and not s.ok]
    if still:
        s = still[0]
        return out.finish(
            EXIT_FAULT, f"servo {s.id} ({s.joint}) still reports {', '.join(s.errors)} after its reboot: remove the cause"
        )
    return EXIT_OK


STOP_WAIT_S = 5.0  # how long `armctl stop` waits for the stopped process to let go of its port [s]


def cmd_stop(args: argparse.Namespace, out: _Out) -> int:
    """Stop the armctl that holds ``--port`` (every port of this user without it): SIGTERM, which a move
    takes as Ctrl-C (decelerate, hold), then wait until it has let go of the port."""
    from armctl.drivers.serialport import port_holder, port_holders

    if args.port:
        pid = port_holder(args.port)
        targets = {os.path.realpath(args.port): pid} if pid is not None else {}
    else:
        targets = port_holders()
    targets = {port: pid for port, pid in targets.items() if pid != os.getpid()}
    out.data.update(stopped=[{"port": p, "pid": pid} for p, pid in targets.items()])
    if not targets:
        where = f"on {args.port}" if args.port else "on any port"
        return out.finish(EXIT_NOT_REACHED, f"nothing to stop: no armctl holds a servo bus {where}")
    for pid in targets.values():
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGTERM)
    deadline = time.monotonic() + STOP_WAIT_S
    while time.monotonic() < deadline:
        left = {p: pid for p, pid in targets.items() if port_holder(p) == pid}
        if not left:
            break
        time.sleep(0.02)
    else:
        port, pid = next(iter(left.items()))
        return out.finish(EXIT_FAULT, f"armctl (pid {pid}) still holds {port} {STOP_WAIT_S:.0f} s after the stop signal")
    for port, pid in targets.items():
        out.say(f"stopped armctl (pid {pid}) on {port}: a move decelerates to a halt and holds there")
    return EXIT_OK


def _ids(text: str) -> list[int]:
    """ "0-20" or "1,2,5-7" -> ids; ValueError (exit 2) on anything else."""
    ids: list[int] = []
    try:
        for part in text.split(","):
            a, _, b = part.strip().partition("-")
            ids.extend(range(int(a), int(b) + 1) if b else [int(a)])
    except ValueError:
        raise ValueError(f"--ids must look like 0-20 or 1,2,5-7, got {text!r}") from None
    if not ids or min(ids) < 0 or max(ids) > 252:
        raise ValueError(f"--ids must be within 0..252, got {text!r}")
    return sorted(set(ids))


def _progress(out: _Out) -> Callable[[str, int, float, int], None]:
    def show(vendor: str, baud: int, fraction: float, found: int) -> None:
        out.progress(f"  {vendor} at {baud:>7d} baud  {fraction * 100:3.0f} %  {found} found")

    return show


def cmd_scan(args: argparse.Namespace, out: _Out) -> int:
    from armctl.drivers import provision

    vendors = provision.VENDORS if args.vendor == "both" else (args.vendor,)
    ids = _ids(args.ids)
    _warn_latency(args.port)
    report = provision.scan(args.port, vendors, ids, args.bauds, progress=_progress(out))
    out.end_progress()
    rates = sum(len(r) for r in report.bauds.values())
    out.data.update(port=args.port, servos=[s.as_dict() for s in report.servos], elapsed=report.elapsed, notes=report.notes)
    where = f"{'/'.join(vendors)}, ids {ids[0]}-{ids[-1]}, {rates} baud rates, {report.elapsed:.1f} s"
    if not report.servos:
        return out.finish(EXIT_NOT_REACHED, f"no servo answers on {args.port} ({where}): check power, cable and --vendor")
    out.say(f"{len(report.servos)} servo{'s' if len(report.servos) > 1 else ''} on {args.port} ({where}):")
    out.say(f"  {'id':>3s}  {'model':20s} {'baud':>8s}  {'firmware':8s}  protocol")
    for s in report.servos:
        out.say(f"  {s.id:3d}  {s.model_name:20s} {s.baud:8d}  {s.firmware or '?':8s}  {s.vendor} {s.protocol}")
    for note in report.notes:
        _warn(note)
    return EXIT_OK


def cmd_setup_servo(args: argparse.Namespace, out: _Out) -> int:
    from armctl.controller.config import load_arm
    from armctl.drivers import provision

    config = load_arm(args.arm)
    vendor = args.vendor or config.vendor
    new_id, expect = args.id, None
    if args.joint:
        j = config.joint(args.joint)
        if new_id is not None and new_id != j.id:
            raise ValueError(f"--id {new_id} differs from {args.joint}'s id {j.id} in {config.path.name}; give one of them")
        new_id, expect = j.id, j.servo
    if new_id is None:
        raise ValueError("give the new id: --id N (or --joint NAME to take it from the arm's arm.toml)")
    baud = args.baud if args.baud is not None else (config.baud if vendor == config.vendor else None)
    _warn_latency(args.port)
    out.say(f"looking for one {vendor} servo on {args.port} ...")
    result = provision.setup_servo(
        args.port, vendor, new_id, baud, expect_model=expect, ids=_ids(args.ids), bauds=args.bauds, progress=_progress(out)
    )
    out.end_progress()
    b, a = result.before, result.after
    out.data.update(port=args.port, before=b.as_dict(), after=a.as_dict(), changed=result.changed, elapsed=result.elapsed)
    out.say(f"found {b.model_name} as id {b.id} at {b.baud} baud (firmware {b.firmware or '?'})")
    if not result.changed:
        out.say(f"it is already id {a.id} at {a.baud} baud: nothing written")
    else:
        out.say(f"done in {result.elapsed:.1f} s: it answers as id {a.id} at {a.baud} baud")
    if args.joint:
        out.say(f"this is the {args.joint} servo of the {config.name}: label it, then connect the next one")
    return EXIT_OK


def _ask(out: _Out) -> Callable[[str], None]:
    from armctl.controller.calibrate import CalibrationAborted

    stream = sys.stderr if out.as_json else sys.stdout

    def ask(text: str) -> None:
        print(text, file=stream, flush=True)
        if not sys.stdin.readline():
            raise CalibrationAborted("calibration aborted: end of input (nothing was written)")

    return ask


def cmd_calibrate(args: argparse.Namespace, out: _Out) -> int:
    from armctl.controller import calibrate
    from armctl.controller.arm import Arm
    from armctl.controller.config import Calibration, UserConfig, load_arm, load_user_config, write_calibration
    from armctl.drivers.base import ExitPolicy

    config = load_arm(args.arm)
    user = load_user_config(config.name, args.config, missing_ok=not args.out)  # it writes that file
    dest = Path(args.out).expanduser() if args.out else user.path
    say = (lambda line: print(line, file=sys.stderr, flush=True)) if out.as_json else out.say
    if args.from_lerobot:
        from armctl.drivers.calibration import from_lerobot

        imported = from_lerobot(
            args.from_lerobot,
            config.joint_names,
            lower={j.name: j.lower for j in config.joints},
            upper={j.name: j.upper for j in config.joints},
            directions={j.name: j.direction for j in config.joints},
            drive_mode_in_servo=config.vendor == "dynamixel",
        )
        results = [
            calibrate.JointResult(n, c.zero_ticks, c.direction, c.lower, c.upper, "LeRobot file") for n, c in imported.items()
        ]
    else:
        port = args.port or user.settings.port
        if not port:
            raise ValueError("calibrate needs the arm's serial port: --port PORT (or --from-lerobot FILE)")
        # the nominal calibration: whatever the user file says now is what is being replaced
        arm = Arm(config, UserConfig(Calibration(source=user.path), user.settings, user.path))
        from armctl.drivers.provision import read_raw_positions

        with _open_bus(arm, port, out, exit_policy=ExitPolicy.HOLD) as bus:
            say(f"{config.name} on {port}: torque goes off now, the arm goes limp: support it.")
            bus.torque(False)
            results = calibrate.run(
                config,
                lambda: read_raw_positions(bus, samples=3),
                ask=_ask(out),
                say=say,
                ranges=not args.no_ranges,
                directions=args.directions,
            )
    cal = calibrate.to_calibration(results)
    calibrate.check(config, cal, results)
    path = write_calibration(dest, config.name, cal)
    out.data.update(
        arm=config.name,
        path=str(path),
        calibration={
            r.name: {"zero_ticks": r.zero_ticks, "direction": r.direction, "lower": r.lower, "upper": r.upper,
                     "direction_source": r.direction_source, "note": r.note}
            for r in results
        },
    )
    specs = {s.joint: s.calibration for s in config.servo_specs(cal)}
    out.say(f"calibration of the {config.name} written to {path}:")
    out.say(f"  {'joint':16s} {'zero_ticks':>10s}  {'direction':18s} {'lower':>8s} {'upper':>8s} [deg]")
    for r in results:
        c = specs[r.name]
        out.say(
            f"  {r.name:16s} {r.zero_ticks:10d}  {r.direction:+d} {r.direction_source:15s} "
            f"{math.degrees(c.lower):8.1f} {math.degrees(c.upper):8.1f}" + (f"  {r.note}" if r.note else "")
        )
    if not args.from_lerobot:
        out.say("torque is off (the arm is limp); `armctl torque on` holds it where it is")
    return EXIT_OK


def sim_bus(argv: Sequence[str]) -> int:
    """``armctl sim-bus ...``: every argument goes to the virtual bus as it is (its own --help too),
    parsed with armctl's one-line errors."""
    from armctl.sim.bus import main as sim_main

    return sim_main(list(argv), prog="armctl sim-bus", parser_class=_Parser)


# ------------------------------------------------------------------ buses
def _warn(line: str) -> None:
    print(f"armctl: warning: {line}", file=sys.stderr, flush=True)


def _warn_latency(port: str) -> None:
    """One line on stderr when the USB adapter's latency timer is not 1 ms.

    ``$ARMCTL_USB_SYSFS`` replaces /sys/bus/usb-serial/devices (for tests).
    """
    from armctl.drivers.serialport import USB_SERIAL_SYSFS, latency_warning

    text = latency_warning(port, Path(os.environ.get("ARMCTL_USB_SYSFS") or USB_SERIAL_SYSFS))
    if text:
        _warn(text)


@contextlib.contextmanager
def _open_bus(arm: "Arm", port: str | None, out: _Out, **kw: Any) -> Iterator["ServoBus"]:
    """The arm's bus, open; on a serial port, the latency warning and the driver's warnings go to stderr."""
    port = port or arm.user.settings.port
    if port:
        _warn_latency(port)
    if _SCENE is not None:
        if port:
            raise ValueError(f"--scene is for the simulation, not the bus on {port}: "
                             f"serve the scene with armctl sim-bus --scene {_SCENE.given}")
        kw["scene"] = _SCENE.path
    with arm.open_bus(port, **kw) as bus:
        for w in getattr(bus, "warnings", ()):
            if w != getattr(bus, "latency_warning", None):
                _warn(w)
        yield bus


def _check_viewer(port: str | None) -> None:
    """Refuse --viewer (before anything moves) where it cannot work: on a serial bus, or without a display."""
    if port:
        raise ValueError("--viewer shows the simulation only: leave out --port (use --plot out.png for a real arm)")
    if os.name != "nt" and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise ValueError("--viewer needs a display (DISPLAY or WAYLAND_DISPLAY is not set); use --plot out.png instead")
    try:
        import mujoco.viewer  # noqa: F401
    except ImportError as e:
        raise ValueError(f"--viewer: MuJoCo's viewer cannot be loaded here ({e}); use --plot out.png instead") from e


def _start_viewer(bus: Any) -> threading.Thread:
    """MuJoCo's passive viewer on the simulated arm, in a thread (it ends when its window is closed)."""

    def show() -> None:
        try:
            bus.world.viewer()
        except Exception as e:  # noqa: BLE001 - a viewer that fails must not stop the move
            _warn(f"the viewer failed: {' '.join(str(e).split())}")

    t = threading.Thread(target=show, name="armctl-viewer", daemon=True)
    t.start()
    return t


# ------------------------------------------------------------------ wiring
def _vec(v) -> str:
    return "(" + ", ".join(f"{x:.4f}" for x in np.asarray(v, dtype=float)) + ")"


_STOP: threading.Event | None = None


class _Scene:
    """--scene as given and the MJCF it names (every command's simulation opens it)."""

    def __init__(self, given: str) -> None:
        from armctl.models import scene_path

        try:
            self.path = scene_path(given)
        except FileNotFoundError as e:
            raise ValueError(f"--scene: {e}") from None
        self.given = given


_SCENE: _Scene | None = None


def _sigint_event() -> threading.Event:
    """An event set by Ctrl-C / SIGTERM / SIGHUP (``armctl stop``, a closed terminal), so a move decelerates
    and holds instead of dying mid-packet; a second signal interrupts at once."""
    global _STOP
    _STOP = threading.Event()

    def handler(signum, frame) -> None:  # noqa: ARG001
        assert _STOP is not None
        if _STOP.is_set():
            raise KeyboardInterrupt
        _STOP.set()

    for sig in (signal.SIGINT, signal.SIGTERM, getattr(signal, "SIGHUP", None)):
        if sig is not None:
            signal.signal(sig, handler)
    return _STOP


def _add_target(p: argparse.ArgumentParser, *, optional: bool = False) -> None:
    # three positionals, not nargs=3 with a tuple metavar: argparse cannot name a missing tuple in its error
    for axis in "xyz":
        a = p.add_argument(axis, type=float, metavar=axis.upper(), help=f"tip target {axis} in the world frame [m]")
        if optional:  # not nargs "?", which would take X alone and leave Y Z after an option unparsed:
            a.required = False  # one value each still; the command names any missing (--joints may stand instead)
    g = p.add_mutually_exclusive_group()
    g.add_argument("--rpy", nargs=3, type=float, metavar=("R", "P", "Y"), help="tip orientation, roll pitch yaw [rad]")
    g.add_argument("--quat", nargs=4, type=float, metavar=("W", "X", "Y", "Z"), help="tip orientation quaternion")
    g.add_argument("--axis", nargs=3, type=float, metavar=("AX", "AY", "AZ"), help="world direction of the tool axis")
    p.add_argument("--orientation-tolerance", type=float, metavar="DEG",
                   help="how close --rpy/--quat/--axis must be reached [deg] (default 1, or [settings] orientation_tolerance_deg)")


def _add_rate(p: argparse.ArgumentParser) -> None:
    from armctl.controller.config import RATE_HZ_DEFAULT, RATE_RANGE_HZ

    p.add_argument("--rate", type=float, default=None,
                   help=f"control rate [Hz], {RATE_RANGE_HZ[0]:g}..{RATE_RANGE_HZ[1]:g} (default {RATE_HZ_DEFAULT:g}, "
                        "or [settings] rate_hz)")


def _add_move_poses(p: argparse.ArgumentParser) -> None:
    """``move --joints`` / ``--relative`` (controller.cli_poses)."""
    g = p.add_mutually_exclusive_group()
    g.add_argument("--joints", nargs="+", type=float, metavar="Q",
                   help="a joint-space move: one value per servo joint in arm.toml order (gripper included) [rad, m on a slide]")
    g.add_argument("--relative", nargs=3, type=float, metavar=("DX", "DY", "DZ"),
                   help="move the tip by this much from where it is [m], along the base (world) axes")
    p.add_argument("--deg", action="store_true", help="--joints values in deg (mm on a slide), as armctl where prints them")
    p.add_argument("--tool", action="store_true", help="--relative along the tool (tip) frame's axes instead")


def _add_pose_commands(sub: Any, common: Callable[..., None]) -> None:
    """``pose save|list|delete`` and ``go NAME`` (controller.cli_poses)."""
    p = sub.add_parser("pose", help="save, list or delete named poses (joint angles, gripper included)")
    verbs = p.add_subparsers(dest="pose_command", metavar="{save,list,delete}", required=True, parser_class=_Parser)
    q = verbs.add_parser("save", help="save the present joint angles as NAME (in the user config file)")
    q.add_argument("name", metavar="NAME", help="a simple identifier, not a keyframe's name (home, rest)")
    common(q)
    q = verbs.add_parser("list", help="the saved poses and the model's keyframes")
    common(q, port=False)
    q = verbs.add_parser("delete", help="delete the saved pose NAME")
    q.add_argument("name", metavar="NAME")
    common(q, port=False)
    p.set_defaults(func=cmd_pose)

    p = sub.add_parser("go", help="move to a saved pose or a keyframe of the model (joint space, move's checks)")
    p.add_argument("name", metavar="NAME", help="a saved pose (armctl pose list) or a keyframe (home, rest)")
    common(p)
    p.add_argument("--speed", type=float, default=1.0, help="fraction of the joints' velocity limits (0, 1]")
    _add_rate(p)
    p.set_defaults(func=cmd_go)


def _add_workspace(sub: Any, common: Callable[..., None]) -> None:
    """``workspace`` (controller.workspace)."""
    p = sub.add_parser("workspace", help="where the tip can go (with move's checks): a top and a side slice through the base")
    common(p, port=False)
    g = p.add_mutually_exclusive_group()
    g.add_argument("--axis", nargs=3, type=float, metavar=("AX", "AY", "AZ"),
                   help="the tool axis's world direction (e.g. 0 0 -1: pointing down)")
    g.add_argument("--rpy", nargs=3, type=float, metavar=("R", "P", "Y"), help="the whole tip orientation, roll pitch yaw [rad]")
    p.add_argument("--z", type=float, default=0.05, help="height of the top view's plane [m] (default 0.05)")
    p.add_argument("--y", type=float, default=0.0, help="the side view's plane: y = this [m] (default 0)")
    p.add_argument("--step", type=float, default=0.01, help="grid spacing [m], 0.002..0.2 (default 0.01)")
    p.add_argument("--plot", metavar="FILE", help="write both slices as a PNG (needs matplotlib: pip install 'armctl[plot]')")
    p.set_defaults(func=cmd_workspace)


def _add_run(sub: Any, common: Callable[..., None]) -> None:
    """``run FILE.toml`` (controller.program)."""
    p = sub.add_parser("run", help="run a program of steps (move, joints, go, grip, wait) from a TOML file, all checked first")
    p.add_argument("file", metavar="FILE.toml", help="the program (see examples/pick_place.toml)")
    common(p)
    p.add_argument("--dry-run", action="store_true", help="plan and check every step, print the plan and its time; move nothing")
    p.add_argument("--tolerance", type=float, default=0.001, help="tip error counted as reached [m] (default 0.001)")
    _add_rate(p)
    p.set_defaults(func=cmd_run)


def cmd_run(args: argparse.Namespace, out: _Out) -> int:
    from armctl.controller.program import cmd_run as run

    _check_positive("--tolerance", args.tolerance, "m")
    return run(args, out)


def cmd_workspace(args: argparse.Namespace, out: _Out) -> int:
    from armctl.controller.workspace import cmd_workspace as run

    return run(args, out)


def cmd_pose(args: argparse.Namespace, out: _Out) -> int:
    from armctl.controller.cli_poses import cmd_pose as run

    return run(args, out)


def cmd_go(args: argparse.Namespace, out: _Out) -> int:
    from armctl.controller.cli_poses import cmd_go as run

    return run(args, out)


def _add_follow_command(sub: Any, common: Callable[..., None]) -> None:
    """``follow``: targets streamed on stdin (controller.cli_follow)."""
    p = sub.add_parser("follow", help="follow tip targets streamed on stdin, one JSON object a line ({\"xyz\": [X, Y, Z]})")
    common(p)
    _add_rate(p)
    p.add_argument("--tolerance", type=float, default=0.001,
                   help="tip error from the last target counted as reached [m] (default 0.001)")
    p.add_argument("--sim-speed", type=float, default=None, help=argparse.SUPPRESS)
    p.set_defaults(func=cmd_follow)


def cmd_follow(args: argparse.Namespace, out: _Out) -> int:
    from armctl.controller.cli_follow import cmd_follow as run

    return run(args, out)


def cmd_ui(args: argparse.Namespace, out: _Out) -> int:
    from armctl.controller.ui import run

    return run(args, out)


def build_parser() -> argparse.ArgumentParser:
    ap = _Parser(prog="armctl", description="Move a robot arm's tip to Cartesian targets (simulation by default).")
    # also before the command (`armctl --arm koch move ...`); the command's own --arm wins
    ap.add_argument("--arm", dest="global_arm", metavar="ARM", help="arm name or arm.toml path (default so101)")
    sub = ap.add_subparsers(dest="command", required=True, parser_class=_Parser)

    def common(p: argparse.ArgumentParser, *, port: bool = True) -> None:
        p.add_argument("--arm", help="arm name or arm.toml path (default $ARMCTL_ARM or so101)")
        p.add_argument("--config", help="user settings/calibration file (default $ARMCTL_CONFIG or ~/.config/armctl/<arm>.toml)")
        if port:
            p.add_argument("--port", help="serial port of the servo bus (default: the simulation)")
        p.add_argument("--json", action="store_true", help="print one JSON object")
        p.add_argument("--scene", metavar="FILE",
                       help="the simulation with a scene's objects: a shipped scene (cube) or an MJCF file")

    p = sub.add_parser("move", help="move the tip to X Y Z [m] (or --joints, --relative)")
    _add_target(p, optional=True)
    common(p)
    p.add_argument("--linear", action="store_true", help="straight Cartesian line")
    p.add_argument("--speed", type=float, default=1.0, help="fraction of the joints' velocity limits (0, 1]")
    _add_rate(p)
    p.add_argument("--tolerance", type=float, default=0.001, help="tip error counted as reached [m] (default 0.001)")
    p.add_argument("--plot", metavar="PNG", help="write a PNG of the motion (needs: pip install 'armctl[plot]')")
    p.add_argument("--viewer", action="store_true", help="show the simulated arm in MuJoCo's viewer (needs a display)")
    p.add_argument("--sim-speed", type=float, default=None, help=argparse.SUPPRESS)
    _add_move_poses(p)
    p.set_defaults(func=cmd_move)

    p = sub.add_parser("ik", help="what move would do for X Y Z [m]: the joint angles, after move's checks (no motion)")
    _add_target(p)
    common(p)
    p.add_argument("--seed-mid", action="store_true",
                   help="seed from the middle of the limits (default: as move: the present pose on a bus, else home)")
    p.set_defaults(func=cmd_ik)

    p = sub.add_parser("where", help="present joint angles and tip pose")
    common(p)
    p.set_defaults(func=cmd_where)

    _add_follow_command(sub, common)

    for name in ("home", "rest"):
        p = sub.add_parser(name, help=f"move to the {name} pose")
        common(p)
        p.add_argument("--speed", type=float, default=1.0, help="fraction of the joints' velocity limits (0, 1]")
        _add_rate(p)
        p.set_defaults(func=cmd_named)

    _add_pose_commands(sub, common)
    _add_workspace(sub, common)
    _add_run(sub, common)

    p = sub.add_parser("grip", help="open or close the gripper, or set its width [mm]; close reports what it holds")
    p.add_argument("action", metavar="open|close|WIDTH_MM", help="open, close (until the jaws stop on something), or a width [mm]")
    common(p)
    p.add_argument("--force", type=float, default=None, metavar="N",
                   help="grip force at the jaw [N] (default a quarter of the servo's stall torque; at most half)")
    p.set_defaults(func=cmd_grip)

    p = sub.add_parser("torque", help="torque on (goal = present) or off")
    p.add_argument("state", choices=("on", "off"))
    common(p)
    p.set_defaults(func=cmd_torque)

    p = sub.add_parser("reboot", help="reboot servos (clears latched hardware errors)")
    p.add_argument("ids", nargs="*", type=int, help="servo ids (default: all)")
    common(p)
    p.add_argument("--torque-on", action="store_true", help="torque back on afterwards (goal = present)")
    p.set_defaults(func=cmd_reboot)

    p = sub.add_parser("stop", help="stop the armctl moving the arm on a port (from another terminal): it decelerates and holds")
    p.add_argument("--port", help="serial port of the servo bus (default: every port an armctl holds)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_stop)

    p = sub.add_parser("scan", help="find the servos on a port (every baud rate, a range of ids)")
    p.add_argument("--port", required=True, help="serial port")
    p.add_argument("--vendor", choices=("dynamixel", "feetech", "both"), default="both", help="which protocol(s) (default both)")
    p.add_argument("--ids", default="0-20", help="ids to look for, e.g. 0-20 or 1,2,5-7 (default 0-20)")
    p.add_argument("--bauds", nargs="+", type=int, metavar="BAUD", help="baud rates to try (default: every rate the vendor has)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_scan)

    p = sub.add_parser("setup-servo", help="give the one servo on the bus its id and baud rate (EEPROM)")
    p.add_argument("--port", required=True, help="serial port with only the servo to set up connected")
    p.add_argument("--id", type=int, help="new id (0..252); default with --joint: the joint's id in arm.toml")
    p.add_argument("--baud", type=int, help="new baud rate [bit/s] (default: the arm's, from arm.toml)")
    p.add_argument("--arm", help="arm name or arm.toml path (default $ARMCTL_ARM or so101)")
    p.add_argument("--joint", help="the arm's joint this servo drives (its id, model check)")
    p.add_argument("--vendor", choices=("dynamixel", "feetech"), help="protocol (default: the arm's)")
    p.add_argument("--ids", default="0-20", help="ids to search (default 0-20; 0-252 to search every id)")
    p.add_argument("--bauds", nargs="+", type=int, metavar="BAUD", help="baud rates to search (default: all)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_setup_servo)

    p = sub.add_parser("calibrate", help="record the zero pose (and ranges, directions) by hand; writes the user calibration")
    common(p)
    p.add_argument("--no-ranges", action="store_true", help="skip the range-of-motion step (keep the model's limits)")
    p.add_argument("--directions", action="store_true", help="also measure each joint's direction (a step per joint)")
    p.add_argument("--out", metavar="FILE", help="write here instead of the user config file")
    p.add_argument("--from-lerobot", metavar="JSON", help="import a LeRobot calibration file instead (no port needed)")
    p.set_defaults(func=cmd_calibrate)

    from armctl.controller.ui import add_parser as add_ui

    add_ui(sub, _add_rate).set_defaults(func=cmd_ui)

    # listed for `armctl --help` only: main() hands `sim-bus ...` to the bus's own parser
    sub.add_parser("sim-bus", help="serve a virtual servo bus on a pseudo-terminal (armctl sim-bus --help)", add_help=False)
    return ap


def _exit_code(e: BaseException) -> int:
    if isinstance(e, (CommError, ServoFault, NotConnectedError)):
        return EXIT_FAULT  # before the imports below (~50 ms): a bus fault is named within its time bound
    from armctl.controller.arm import RefusedError, UnreachableError
    from armctl.controller.calibrate import CalibrationAborted
    from armctl.controller.cartesian import PathError
    from armctl.drivers.provision import ProvisionError

    if isinstance(e, (UnreachableError, RefusedError, PathError, ProvisionError, CalibrationAborted)):
        return EXIT_NOT_REACHED
    if isinstance(e, (CommError, ServoFault, NotConnectedError)):
        return EXIT_FAULT
    if isinstance(e, (ConfigError, ModelError, LimitError, ValueError)):
        return EXIT_USAGE
    if isinstance(e, ArmError):
        return EXIT_FAULT
    return EXIT_FAULT


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["sim-bus"]:
        return sim_bus(argv[1:])
    args = build_parser().parse_args(argv)
    if hasattr(args, "arm"):
        args.arm = args.arm or args.global_arm or os.environ.get("ARMCTL_ARM") or "so101"
    out = _Out(getattr(args, "json", False))
    func: Callable[[argparse.Namespace, _Out], int] = args.func
    global _SCENE
    try:
        _SCENE = _Scene(args.scene) if getattr(args, "scene", None) else None
        code = func(args, out)
    except BrokenPipeError:  # a write that bypassed _Out (stdout's reader has gone): end quietly
        _drop_stdout()
        return EXIT_FAULT
    except (ArmError, ValueError) as e:
        msg = " ".join(str(e).split("\n")[0].split()) if not isinstance(e, ArmError) else str(e).splitlines()[0]
        extra = [ln.strip() for ln in str(e).splitlines()[1:] if ln.strip()]
        if extra:
            msg = f"{msg} {'; '.join(extra)}"
        return out.finish(_exit_code(e), msg)
    except OSError as e:
        return out.finish(EXIT_FAULT, f"{e.strerror or e}" + (f": {e.filename}" if getattr(e, "filename", None) else ""))
    except KeyboardInterrupt:
        return out.finish(EXIT_NOT_REACHED, "interrupted")
    return out.finish(code)


if __name__ == "__main__":
    raise SystemExit(main())
