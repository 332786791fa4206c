"""``armctl calibrate``: the zero pose (and ranges, directions) recorded by hand, or imported from a
LeRobot calibration file; written to the user's file (``controller.calibrate`` walks the steps)."""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable
from pathlib import Path

from armctl.controller import calibrate, cli_common
from armctl.controller.arm import Arm
from armctl.controller.calibrate import CalibrationAborted
from armctl.controller.config import load_arm
from armctl.controller.userconfig import Calibration, UserConfig, load_user_config, write_calibration
from armctl.drivers.base import ExitPolicy
from armctl.drivers.calibration import from_lerobot
from armctl.drivers.provision import read_raw_positions


def _ask(out: cli_common.Out) -> Callable[[str], None]:
    stream = sys.stderr if out.as_json else sys.stdout

    def ask(text: str) -> None:
        print(text, file=stream, flush=True)
        if not sys.stdin.readline():
            raise CalibrationAborted("calibration aborted: end of input (nothing was written)")

    return ask


def cmd_calibrate(args: argparse.Namespace, out: cli_common.Out) -> int:
    config = load_arm(args.arm)
    user = load_user_config(config.name, args.config, missing_ok=not args.out)  # it writes that file
    dest = Path(args.out).expanduser() if args.out else user.path
    say = (lambda line: print(line, file=sys.stderr, flush=True)) if out.as_json else out.say
    if args.from_lerobot:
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
        with cli_common.open_bus(arm, port, out, exit_policy=ExitPolicy.HOLD) as bus:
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
    return cli_common.EXIT_OK


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("calibrate", help="record the zero pose (and ranges, directions) by hand; writes the user calibration")
    cli_common.add_common(p)
    p.add_argument("--no-ranges", action="store_true", help="skip the range-of-motion step (keep the model's limits)")
    p.add_argument("--directions", action="store_true", help="also measure each joint's direction (a step per joint)")
    p.add_argument("--out", metavar="FILE", help="write here instead of the user config file")
    p.add_argument("--from-lerobot", metavar="JSON", help="import a LeRobot calibration file instead (no port needed)")
    p.set_defaults(func=cmd_calibrate)
