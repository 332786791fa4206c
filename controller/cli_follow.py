"""The command ``armctl follow``.

One JSON target a line on stdin (``{"xyz": [0.2, 0, 0.15]}``, optionally ``"rpy"``, ``"quat"`` or
``"axis"`` as ``armctl move`` takes them); the arm follows them online (``controller.follow``). A
target out of reach is held at the closest reachable point and reported on stderr (a warning
line; with ``--json`` also in the object). At the end of the input the arm settles on the last
target and the command reports the tip's distance from it, measured: exit 0 within
``--tolerance``, else 1. A line that is not a target stops the arm smoothly, holds it and exits 2
naming the line; Ctrl-C / SIGTERM (``armctl stop``) stops it smoothly too (exit 1, as ``move``).
"""

from __future__ import annotations

import argparse
import math
import sys
import time

import numpy as np

from armctl.controller import cli_common, follow


def cmd_follow(args: argparse.Namespace, out: cli_common.Out) -> int:
    arm = cli_common.arm_from(args)
    rate = cli_common.rate_from(args, arm)
    cli_common.check_positive("--tolerance", args.tolerance, "m")
    arm.require_driven_chain()
    tolerance = arm.user.settings.orientation_tolerance
    held: list[follow.Held] = []

    def on_held(h: follow.Held) -> None:
        held.append(h)
        cli_common.warn(h.message)

    def parse(line: object) -> object:
        return follow.parse_line(str(line), orientation_tolerance=tolerance)

    with cli_common.open_bus(arm, args.port, out, real_time_factor=args.real_time_factor) as bus:
        cli_common.refuse_uncalibrated(arm, bus, bus.read_positions())
        bus.torque(True)
        out.say(f"{arm.config.name}: following the targets on stdin, one JSON object a line")
        try:
            report = follow.follow(arm, bus, iter(sys.stdin.readline, ""), rate_hz=rate, parse=parse, what="line",
                                   on_held=on_held, stop_event=cli_common.stop_event())
        except ValueError as e:
            out.data.update(arm=arm.config.name, held=[_held_json(h) for h in held])
            raise ValueError(f"{e}: the arm stopped and holds where it is") from e
        time.sleep(0.05)
        q_end = bus.read_positions()
    move = report.move
    tip = arm.tip_pose(q_end)[:3, 3]
    last = report.last
    err = float(np.linalg.norm(tip - last.position)) if last is not None else math.nan
    out.data.update(
        arm=arm.config.name,
        targets=report.targets,
        followed=report.followed,
        held=[_held_json(h) for h in report.held],
        target=None if last is None else last.position,
        reached=None if last is None else bool(move.reached and err < args.tolerance),
        interrupted=move.interrupted,
        tip_error=None if last is None else err,
        tip=tip,
        joints=dict(zip(arm.joint_names, q_end.tolist())),
        rate_hz=rate,
        **cli_common.loop_data(move),
    )
    if move.interrupted:
        return out.finish(cli_common.EXIT_NOT_REACHED, cli_common.INTERRUPTED)
    if last is None:
        out.say("no target on stdin: the arm holds where it was")
        return cli_common.EXIT_OK
    out.say(
        f"done in {move.duration:.2f} s: {report.targets} targets, tip at {cli_common.vec(tip)} m, error {err * 1000:.2f} mm "
        f"from the last ({cli_common.loop_counts(move)})"
    )
    if err >= args.tolerance:
        why = f"last target {cli_common.vec(last.position)} m not reached: tip error {err * 1000:.2f} mm (tolerance " \
              f"{args.tolerance * 1000:.1f} mm)"
        if report.held and np.array_equal(report.held[-1].target, last.position):
            why += f"; {report.held[-1].message}"
        return out.finish(cli_common.EXIT_NOT_REACHED, why)
    return cli_common.EXIT_OK


def _held_json(h: follow.Held) -> dict[str, object]:
    return {"line": h.number, "target": h.target, "reason": h.reason, "closest": h.closest,
            "distance": None if math.isnan(h.distance) else h.distance, "message": h.message}


def add_parser(sub: argparse._SubParsersAction) -> None:
    """``follow``: targets streamed on stdin."""
    p = sub.add_parser("follow", help="follow tip targets streamed on stdin, one JSON object a line ({\"xyz\": [X, Y, Z]})")
    cli_common.add_common(p)
    cli_common.add_rate(p)
    p.add_argument("--tolerance", type=float, default=0.001,
                   help="tip error from the last target counted as reached [m] (default 0.001)")
    cli_common.add_real_time_factor(p)
    p.set_defaults(func=cmd_follow)
