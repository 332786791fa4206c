"""The command ``armctl teleop``: a leader arm moved by hand drives this arm (``controller.teleop``).

``armctl teleop --leader PORT [--leader-arm A] [--leader-config FILE] [--port P] [--arm A]``: the
leader's torque goes off (it is moved by hand; it stays limp at the end), the follower's on; the
follower mirrors the leader joint for joint when both are the same model, else follows the leader's
tip (the same point and tool direction relative to each arm's base) by IK, so a Koch leader drives an
SO-101. Runs until Ctrl-C / ``armctl stop`` (or ``--duration``), then the follower decelerates and
holds where it is (exit 0). A leader pose the follower cannot reach holds it at the closest reachable
point (a warning line, once per stretch out of reach); a fault on either bus stops the follower
smoothly (exit 3).
"""

from __future__ import annotations

import argparse
import math
import threading
from typing import Any

import numpy as np

from armctl.controller import cli_common, teleop
from armctl.drivers.base import ExitPolicy


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("teleop", help="a leader arm moved by hand (--leader PORT) drives this arm",
                       description="A leader arm moved by hand drives this arm (the follower): joint for joint "
                                   "when both are the same model, else by the leader's tip through the follower's IK.")
    cli_common.add_common(p)
    cli_common.add_rate(p)
    p.add_argument("--leader", required=True, metavar="PORT", help="serial port of the leader arm's bus")
    p.add_argument("--leader-arm", metavar="ARM", help="the leader's arm name or arm.toml (default: the follower's)")
    p.add_argument("--leader-config", metavar="FILE",
                   help="the leader's calibration file (default: its arm's own user config; give it when both "
                        "arms are the same model, each with its calibration)")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: at Ctrl-C)")
    p.set_defaults(func=cmd_teleop)


def cmd_teleop(args: argparse.Namespace, out: cli_common.Out) -> int:
    from armctl.controller.arm import Arm

    follower = cli_common.arm_from(args)
    rate = cli_common.rate_from(args, follower)
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise ValueError(f"--duration must be a positive number of seconds, got {args.duration:g}")
    leader = Arm.load(args.leader_arm or args.arm or follower.config.name, args.leader_config)
    follower.require_driven_chain()
    port = args.port or follower.user.settings.port
    if port is not None and args.leader == port:
        raise ValueError(f"--leader {args.leader} is the follower's port too: give each arm its own bus")
    stop = cli_common.stop_event()
    if args.duration is not None:
        timer = threading.Timer(args.duration, stop.set)
        timer.daemon = True
    warned: set[str] = set()

    def on_held(h: Any) -> None:
        if h.reason not in warned:  # once per kind: a leader held out of reach would warn every cycle
            warned.add(h.reason)
            cli_common.warn(h.message)

    with leader.open_bus(args.leader, exit_policy=ExitPolicy.TORQUE_OFF) as leader_bus:
        leader_bus.torque(False)  # moved by hand
        cli_common.refuse_uncalibrated(leader, leader_bus, leader_bus.read_positions())
        with cli_common.open_bus(follower, args.port, out) as bus:
            cli_common.refuse_uncalibrated(follower, bus, bus.read_positions())
            bus.torque(True)
            how = "joint for joint" if teleop.mirrored(leader, follower) else "by the leader's tip"
            out.say(f"{follower.config.name}: following the {leader.config.name} leader on {args.leader} {how}; "
                    "Ctrl-C stops")
            if args.duration is not None:
                timer.start()
            report, source = teleop.teleop(leader, leader_bus, follower, bus, rate_hz=rate, stop_event=stop,
                                           on_held=on_held)
            q_leader, q_end = leader_bus.read_positions(), bus.read_positions()
    leader_tip, tip = leader.tip_pose(q_leader)[:3, 3], follower.tip_pose(q_end)[:3, 3]
    lag = float(np.median(source.lag)) if source.lag else math.nan
    out.data.update(arm=follower.config.name, leader=leader.config.name, mirrored=source.mirror,
                    readings=report.targets, followed=report.followed, held=len(report.held),
                    lag_median=lag, tip=tip, leader_tip=leader_tip, tip_distance=float(np.linalg.norm(tip - leader_tip)),
                    joints=dict(zip(follower.joint_names, q_end.tolist())), duration=report.move.duration,
                    overruns=report.move.overruns, retries=report.move.retries)
    out.say(f"stopped after {report.move.duration:.1f} s: {report.targets} leader readings; tip at {cli_common.vec(tip)} m, "
            f"{np.linalg.norm(tip - leader_tip) * 1000:.1f} mm from the leader's {cli_common.vec(leader_tip)} m; the arm holds there")
    return cli_common.EXIT_OK
