"""The ``armctl`` command: the parser of every subcommand and ``main``.

Each group of commands lives in its own module (``cli_motion``: move, ik, where, home, rest,
grip; ``cli_poses``: pose, go, move --joints / --relative; ``cli_follow``; ``cli_jog``; ``cli_teleop``;
``cli_run``: run; ``cli_servo``: torque, reboot, stop, scan, setup-servo; ``cli_calibrate``), with what
they share in ``cli_common``.
``armctl sim-bus ...`` is handed to the virtual bus's own parser.

Exit codes: 0 done; 1 target not reached or unreachable (or refused as unsafe); 2 usage or
configuration error; 3 hardware or communication fault (``cli_common``). Every error is one line
on stderr; ``--json`` prints one JSON object on stdout.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable, Sequence

# One BLAS thread for the armctl command (set before numpy loads OpenBLAS, where it runs first): its
# products are small, and a second BLAS thread only spins against the physics or another process on a
# 2-core machine (solve_many with the other core busy: 30,000 against 50,000 UR5e position solves/s, and
# a third more CPU when the machine is quiet, for the same rate; benchmarks/README.md). A value the
# user set is kept.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

from armctl.controller import (  # noqa: E402 (after the thread setting)
    cli_calibrate,
    cli_common,
    cli_follow,
    cli_jog,
    cli_motion,
    cli_poses,
    cli_run,
    cli_servo,
    cli_teleop,
    ik,
    ui,
    workspace,
)
from armctl.controller.arm import RefusedError, UnreachableError
from armctl.controller.calibrate import CalibrationAborted
from armctl.controller.cartesian import PathError
from armctl.models.errors import (
    ArmError,
    CommError,
    ConfigError,
    LimitError,
    ModelError,
    NotConnectedError,
    ServoFault,
)
from armctl.drivers.provision import ProvisionError


def sim_bus(argv: Sequence[str]) -> int:
    """``armctl sim-bus ...``: every argument goes to the virtual bus as it is (its own --help too),
    parsed with armctl's one-line errors."""
    from armctl.sim.bus import main as sim_bus_main  # here: the other commands need none of the bus

    return sim_bus_main(list(argv), prog="armctl sim-bus", parser_class=cli_common.Parser)


def cmd_run(args: argparse.Namespace, out: cli_common.Out) -> int:
    cli_common.check_positive("--tolerance", args.tolerance, "m")
    return cli_run.cmd_run(args, out)


def _add_workspace(sub: argparse._SubParsersAction) -> None:
    """``workspace`` (controller.workspace)."""
    p = sub.add_parser("workspace", help="where the tip can go (with move's checks): a top and a side slice through the base")
    cli_common.add_common(p, port=False)
    g = p.add_mutually_exclusive_group()
    g.add_argument("--axis", nargs=3, type=float, metavar=("AX", "AY", "AZ"),
                   help="the tool axis's world direction (e.g. 0 0 -1: pointing down)")
    g.add_argument("--rpy", nargs=3, type=float, metavar=("R", "P", "Y"), help="the whole tip orientation, roll pitch yaw [rad]")
    p.add_argument("--z", type=float, default=0.05, help="height of the top view's plane [m] (default 0.05)")
    p.add_argument("--y", type=float, default=0.0, help="the side view's plane: y = this [m] (default 0)")
    p.add_argument("--step", type=float, default=0.01, help="grid spacing [m], 0.002..0.2 (default 0.01)")
    p.add_argument("--plot", metavar="FILE", help="write both slices as a PNG (needs matplotlib: pip install 'armctl[plot]')")
    p.set_defaults(func=workspace.cmd_workspace)


def _add_run(sub: argparse._SubParsersAction) -> None:
    """``run FILE.toml`` (controller.program, controller.cli_run)."""
    p = sub.add_parser("run", help="run a program of steps (move, joints, go, grip, wait) from a TOML file, all checked first")
    p.add_argument("file", metavar="FILE.toml", help="the program (see examples/pick_place.toml)")
    cli_common.add_common(p)
    p.add_argument("--dry-run", action="store_true", help="plan and check every step, print the plan and its time; move nothing")
    p.add_argument("--tolerance", type=float, default=0.001, help="tip error counted as reached [m] (default 0.001)")
    cli_common.add_rate(p)
    p.set_defaults(func=cmd_run)


def build_parser() -> argparse.ArgumentParser:
    ap = cli_common.Parser(prog="armctl", description="Move a robot arm's tip to Cartesian targets (simulation by default).")
    # also before the command (`armctl --arm koch move ...`); the command's own --arm wins
    ap.add_argument("--arm", dest="global_arm", metavar="ARM", help="arm name or arm.toml path (default so101)")
    sub = ap.add_subparsers(dest="command", required=True, parser_class=cli_common.Parser)
    cli_motion.add_parsers(sub)
    cli_follow.add_parser(sub)
    cli_jog.add_parser(sub)
    cli_teleop.add_parser(sub)
    cli_poses.add_parsers(sub)
    _add_workspace(sub)
    _add_run(sub)
    cli_servo.add_parsers(sub)
    cli_calibrate.add_parser(sub)
    ui.add_parser(sub, cli_common.add_rate).set_defaults(func=ui.run)
    # listed for `armctl --help` only: main() hands `sim-bus ...` to the bus's own parser
    sub.add_parser("sim-bus", help="serve a virtual servo bus on a pseudo-terminal (armctl sim-bus --help)", add_help=False)
    return ap


def _exit_code(e: BaseException) -> int:
    if isinstance(e, (CommError, ServoFault, NotConnectedError)):
        return cli_common.EXIT_FAULT
    if isinstance(e, (UnreachableError, RefusedError, PathError, ProvisionError, CalibrationAborted)):
        return cli_common.EXIT_NOT_REACHED
    if isinstance(e, (ConfigError, ModelError, LimitError, ValueError)):
        return cli_common.EXIT_USAGE
    return cli_common.EXIT_FAULT


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["sim-bus"]:
        return sim_bus(argv[1:])
    args = build_parser().parse_args(argv)
    # Each command solves a few targets (or a few per tick): the interpreter's attempts are fast
    # enough, and loading armctl[fast]'s machine code would add about 0.5 s to every start
    # (ARMCTL_COMPILED=1 asks for it all the same). Given back after, for a caller in the same process.
    previous = ik.prefer_compiled(False)
    try:
        return _run(args)
    finally:
        ik.prefer_compiled(previous)


def _run(args: argparse.Namespace) -> int:
    if hasattr(args, "arm"):
        args.arm_given = args.arm or args.global_arm  # on the command line (a program's [arms] refuses it)
        args.arm = args.arm or args.global_arm or os.environ.get("ARMCTL_ARM") or "so101"
    out = cli_common.Out(getattr(args, "json", False))
    func: Callable[[argparse.Namespace, cli_common.Out], int] = args.func
    try:
        cli_common.set_scene(getattr(args, "scene", None))
        code = func(args, out)
    except BrokenPipeError:  # a write that bypassed cli_common.Out (stdout's reader has gone): end quietly
        cli_common.drop_stdout()
        return cli_common.EXIT_FAULT
    except (ArmError, ValueError) as e:
        msg = " ".join(str(e).split("\n")[0].split()) if not isinstance(e, ArmError) else str(e).splitlines()[0]
        extra = [ln.strip() for ln in str(e).splitlines()[1:] if ln.strip()]
        if extra:
            msg = f"{msg} {'; '.join(extra)}"
        return out.finish(_exit_code(e), msg)
    except OSError as e:
        return out.finish(cli_common.EXIT_FAULT, f"{e.strerror or e}" + (f": {e.filename}" if getattr(e, "filename", None) else ""))
    except KeyboardInterrupt:
        return out.finish(cli_common.EXIT_NOT_REACHED, "interrupted")
    return out.finish(code)


if __name__ == "__main__":
    raise SystemExit(main())
