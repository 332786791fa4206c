"""The commands for the servos themselves: ``armctl torque``, ``reboot``, ``stop``, ``scan`` and
``setup-servo`` (a new servo's id and baud rate, ``drivers.provision``)."""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import time
from collections.abc import Callable

from armctl.controller import cli_common
from armctl.controller.config import load_arm
from armctl.drivers import provision
from armctl.drivers.base import ExitPolicy
from armctl.drivers.serialport import port_holder, port_holders


def cmd_torque(args: argparse.Namespace, out: cli_common.Out) -> int:
    arm = cli_common.arm_from(args)
    on = args.state == "on"
    # the exit policy must not undo what was asked: hold keeps torque as it is
    with cli_common.open_bus(arm, args.port, out, exit_policy=ExitPolicy.HOLD) as bus:
        bus.torque(on)
    out.data.update(arm=arm.config.name, torque=on)
    out.say(f"{arm.config.name}: torque {'on (goal = present)' if on else 'off'}")
    return cli_common.EXIT_OK


def cmd_reboot(args: argparse.Namespace, out: cli_common.Out) -> int:
    """Dynamixel: reboot, then goal = present and torque back where it was on (``--torque-on``: on for all).
    Feetech has no reboot instruction: a latched error fails naming the power cycle (exit 3), and with
    none latched nothing is sent and armctl says so."""
    arm = cli_common.arm_from(args)
    with cli_common.open_bus(arm, args.port, out, exit_policy=ExitPolicy.HOLD) as bus:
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
            cli_common.EXIT_FAULT, f"servo {s.id} ({s.joint}) still reports {', '.join(s.errors)} after its reboot: remove the cause"
        )
    return cli_common.EXIT_OK


STOP_WAIT_S = 5.0  # how long `armctl stop` waits for the stopped process to let go of its port [s]


def cmd_stop(args: argparse.Namespace, out: cli_common.Out) -> int:
    """Stop the armctl that holds ``--port`` (every port of this user without it): SIGTERM, which a move
    takes as Ctrl-C (decelerate, hold), then wait until it has let go of the port."""
    if args.port:
        pid = port_holder(args.port)
        targets = {os.path.realpath(args.port): pid} if pid is not None else {}
    else:
        targets = port_holders()
    targets = {port: pid for port, pid in targets.items() if pid != os.getpid()}
    out.data.update(stopped=[{"port": p, "pid": pid} for p, pid in targets.items()])
    if not targets:
        where = f"on {args.port}" if args.port else "on any port"
        return out.finish(cli_common.EXIT_NOT_REACHED, f"nothing to stop: no armctl holds a servo bus {where}")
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
        return out.finish(cli_common.EXIT_FAULT, f"armctl (pid {pid}) still holds {port} {STOP_WAIT_S:.0f} s after the stop signal")
    for port, pid in targets.items():
        out.say(f"stopped armctl (pid {pid}) on {port}: a move decelerates to a halt and holds there")
    return cli_common.EXIT_OK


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


def _progress(out: cli_common.Out) -> Callable[[str, int, float, int], None]:
    def show(vendor: str, baud: int, fraction: float, found: int) -> None:
        out.progress(f"  {vendor} at {baud:>7d} baud  {fraction * 100:3.0f} %  {found} found")

    return show


def cmd_scan(args: argparse.Namespace, out: cli_common.Out) -> int:
    vendors = provision.VENDORS if args.vendor == "both" else (args.vendor,)
    ids = _ids(args.ids)
    cli_common.warn_latency(args.port)
    report = provision.scan(args.port, vendors, ids, args.bauds, progress=_progress(out))
    out.end_progress()
    rates = sum(len(r) for r in report.bauds.values())
    out.data.update(port=args.port, servos=[s.as_dict() for s in report.servos], elapsed=report.elapsed, notes=report.notes)
    where = f"{'/'.join(vendors)}, ids {ids[0]}-{ids[-1]}, {rates} baud rates, {report.elapsed:.1f} s"
    if not report.servos:
        return out.finish(cli_common.EXIT_NOT_REACHED, f"no servo answers on {args.port} ({where}): check power, cable and --vendor")
    out.say(f"{len(report.servos)} servo{'s' if len(report.servos) > 1 else ''} on {args.port} ({where}):")
    out.say(f"  {'id':>3s}  {'model':20s} {'baud':>8s}  {'firmware':8s}  protocol")
    for s in report.servos:
        out.say(f"  {s.id:3d}  {s.model_name:20s} {s.baud:8d}  {s.firmware or '?':8s}  {s.vendor} {s.protocol}")
    for note in report.notes:
        cli_common.warn(note)
    return cli_common.EXIT_OK


def cmd_setup_servo(args: argparse.Namespace, out: cli_common.Out) -> int:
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
    cli_common.warn_latency(args.port)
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
    return cli_common.EXIT_OK


# ------------------------------------------------------------------ arguments
def add_parsers(sub: argparse._SubParsersAction) -> None:
    """``torque``, ``reboot``, ``stop``, ``scan`` and ``setup-servo``."""
    p = sub.add_parser("torque", help="torque on (goal = present) or off")
    p.add_argument("state", choices=("on", "off"))
    cli_common.add_common(p)
    p.set_defaults(func=cmd_torque)

    p = sub.add_parser("reboot", help="reboot servos (clears latched hardware errors)")
    p.add_argument("ids", nargs="*", type=int, help="servo ids (default: all)")
    cli_common.add_common(p)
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
