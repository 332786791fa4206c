"""What every ``armctl`` command shares: exit codes, the parser with one-line errors, the output
(plain lines or one JSON object), the common options, the bus as a command opens it, and the
pieces of a move's report.

Exit codes: 0 done; 1 target not reached or unreachable (or refused as unsafe); 2 usage or
configuration error; 3 hardware or communication fault. Every error is one line on stderr;
``--json`` prints one JSON object on stdout. A reader that closes stdout early (``armctl where |
head -1``) ends nothing: the run goes on with its output dropped and exits with its own code.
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
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any, NoReturn

import numpy as np

from armctl.controller import plot
from armctl.controller.arm import Arm
from armctl.controller.userconfig import RATE_HZ_DEFAULT, RATE_RANGE_HZ
from armctl.controller.execute import check_speed, control_rate
from armctl.controller.loop_types import MoveReport
from armctl.models.errors import ConfigError
from armctl.drivers.serialport import USB_SERIAL_SYSFS, latency_warning
from armctl.models import scene_path

if TYPE_CHECKING:
    from armctl.drivers.base import ServoBus

EXIT_OK, EXIT_NOT_REACHED, EXIT_USAGE, EXIT_FAULT = 0, 1, 2, 3
INTERRUPTED = "interrupted: the arm was stopped smoothly and holds where it is"


# A number argparse must take as a positional, not an option: "-1e-2", "-.5", "-inf", "-nan" too
# (argparse's own pattern knows only "-1" and "-1.5"; none of armctl's options looks like a number).
_NEGATIVE_NUMBER = re.compile(r"^-(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$|^-(inf|infinity|nan)$", re.IGNORECASE)


class Parser(argparse.ArgumentParser):
    """argparse with one-line errors (exit 2), so a typo never prints a wall of usage."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._negative_number_matcher = _NEGATIVE_NUMBER

    def error(self, message: str) -> NoReturn:
        sys.stderr.write(f"{self.prog}: error: {message} (see {self.prog} --help)\n")
        raise SystemExit(EXIT_USAGE)


class Out:
    """Plain lines for people, or one JSON object for scripts (``finish`` prints it, once per run)."""

    def __init__(self, as_json: bool) -> None:
        self.as_json = as_json
        self.data: dict[str, Any] = {}
        self.live = not as_json and sys.stdout.isatty()
        self.finished = False

    def say(self, line: str) -> None:
        if not self.as_json:
            write_stdout(line + "\n")

    def progress(self, line: str) -> None:
        if self.live:
            write_stdout("\r\033[K" + line)

    def end_progress(self) -> None:
        if self.live:
            write_stdout("\r\033[K")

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
            write_stdout(json.dumps(self.data, default=_jsonable) + "\n")
        return code


_STDOUT_GONE = False


def write_stdout(text: str) -> None:
    """Write and flush stdout; once its reader has gone (EPIPE), drop this and all later output.

    Python ignores SIGPIPE, so a closed pipe is a BrokenPipeError on write; stdout is then pointed
    at /dev/null so the flush at exit cannot fail again (Python's docs, "Note on SIGPIPE")."""
    if _STDOUT_GONE:
        return
    try:
        sys.stdout.write(text)
        sys.stdout.flush()
    except BrokenPipeError:
        drop_stdout()


def drop_stdout() -> None:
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


# ------------------------------------------------------------------ arguments
def arm_from(args: argparse.Namespace) -> Arm:
    """The arm a command names (--arm, --config)."""
    return Arm.load(args.arm, getattr(args, "config", None))


def speed_from(args: argparse.Namespace) -> float:
    """--speed, checked: a fraction of the joints' velocity limits in (0, 1]."""
    check_speed(args.speed, "--speed")
    return float(args.speed)


def rate_from(args: argparse.Namespace, arm: Arm) -> float:
    """The control rate [Hz]: --rate, else [settings] rate_hz, else the default (``execute.control_rate``)."""
    return control_rate(args.rate, arm, "--rate")


def check_positive(option: str, value: float, unit: str) -> None:
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"{option} must be a positive number [{unit}], got {value:g}")


def refuse_uncalibrated(arm: Arm, bus: "ServoBus", q: np.ndarray) -> None:
    """ConfigError (before torque on) when the servos read where no joint of the model can be."""
    why = arm.uncalibrated(q, bus.limit_margin)
    if why:
        raise ConfigError(why)


def check_plot_viewer(args: argparse.Namespace, arm: Arm) -> None:
    """--plot and --viewer refused before anything moves where they cannot work."""
    if args.plot:
        plot.require(args.plot)  # matplotlib is an optional extra
    if args.viewer:
        check_viewer(args.port or arm.user.settings.port)


# ------------------------------------------------------------------ a move's report
def loop_data(report: MoveReport) -> dict[str, Any]:
    """The control loop's counts as every moving command's JSON has them."""
    return {"duration": report.duration, "cycles": report.cycles, "overruns": report.overruns,
            "retries": report.retries}


def loop_counts(report: MoveReport) -> str:
    return f"{report.cycles} cycles, {report.overruns} overruns, {report.retries} retries"


# ------------------------------------------------------------------ buses
def warn(line: str) -> None:
    print(f"armctl: warning: {line}", file=sys.stderr, flush=True)


def warn_latency(port: str) -> None:
    """One line on stderr when the USB adapter's latency timer is not 1 ms.

    ``$ARMCTL_USB_SYSFS`` replaces /sys/bus/usb-serial/devices (for tests).
    """
    text = latency_warning(port, Path(os.environ.get("ARMCTL_USB_SYSFS") or USB_SERIAL_SYSFS))
    if text:
        warn(text)


@contextlib.contextmanager
def open_bus(arm: Arm, port: str | None, out: Out, *, real_time_factor: float | None = None,
             **kw: Any) -> Iterator["ServoBus"]:
    """The arm's bus, open; on a serial port, the latency warning and the driver's warnings go to stderr.
    ``real_time_factor``: the simulation's sim time per wall time (default ``[settings] real_time_factor``, else 1)."""
    port = port or arm.user.settings.port
    if port:
        warn_latency(port)
    if _SCENE is not None:
        if port:
            raise ValueError(f"--scene is for the simulation, not the bus on {port}: "
                             f"serve the scene with armctl sim-bus --scene {_SCENE.given}")
        kw["scene"] = _SCENE.path
    with arm.open_bus(port, real_time_factor=real_time_factor, **kw) as bus:
        for w in getattr(bus, "warnings", ()):
            if w != getattr(bus, "latency_warning", None):
                warn(w)
        yield bus


def check_viewer(port: str | None) -> None:
    """Refuse --viewer (before anything moves) where it cannot work: on a serial bus, or without a display."""
    if port:
        raise ValueError("--viewer shows the simulation only: leave out --port (use --plot out.png for a real arm)")
    if os.name != "nt" and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise ValueError("--viewer needs a display (DISPLAY or WAYLAND_DISPLAY is not set); use --plot out.png instead")
    try:
        import mujoco.viewer  # noqa: F401  (needs a display library that a headless host may lack)
    except ImportError as e:
        raise ValueError(f"--viewer: MuJoCo's viewer cannot be loaded here ({e}); use --plot out.png instead") from e


def start_viewer(bus: Any) -> threading.Thread:
    """MuJoCo's passive viewer on the simulated arm, in a thread (it ends when its window is closed)."""

    def show() -> None:
        try:
            bus.world.viewer()
        except Exception as e:  # noqa: BLE001 - a viewer that fails must not stop the move
            warn(f"the viewer failed: {' '.join(str(e).split())}")

    t = threading.Thread(target=show, name="armctl-viewer", daemon=True)
    t.start()
    return t


# ------------------------------------------------------------------ wiring
def vec(v) -> str:
    return "(" + ", ".join(f"{x:.4f}" for x in np.asarray(v, dtype=float)) + ")"


_STOP: threading.Event | None = None


class _Scene:
    """--scene as given and the MJCF it names (every command's simulation opens it)."""

    def __init__(self, given: str) -> None:
        try:
            self.path = scene_path(given)
        except FileNotFoundError as e:
            raise ValueError(f"--scene: {e}") from None
        self.given = given


_SCENE: _Scene | None = None


def set_scene(given: str | None) -> None:
    """--scene for this run: every simulation the command opens has the scene's objects."""
    global _SCENE
    _SCENE = _Scene(given) if given else None


def stop_event() -> threading.Event:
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


def add_target(p: argparse.ArgumentParser, *, optional: bool = False) -> None:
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


def add_rate(p: argparse.ArgumentParser) -> None:
    p.add_argument("--rate", type=float, default=None,
                   help=f"control rate [Hz], {RATE_RANGE_HZ[0]:g}..{RATE_RANGE_HZ[1]:g} (default {RATE_HZ_DEFAULT:g}, "
                        "or [settings] rate_hz)")


def add_common(p: argparse.ArgumentParser, *, port: bool = True) -> None:
    """The options every arm command takes: --arm, --config, --port, --json, --scene."""
    p.add_argument("--arm", help="arm name or arm.toml path (default $ARMCTL_ARM or so101)")
    p.add_argument("--config", help="user settings/calibration file (default $ARMCTL_CONFIG or ~/.config/armctl/<arm>.toml)")
    if port:
        p.add_argument("--port", help="serial port of the servo bus (default: the simulation)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--scene", metavar="FILE",
                   help="the simulation with a scene's objects: a shipped scene (cube) or an MJCF file")


def add_speed(p: argparse.ArgumentParser) -> None:
    p.add_argument("--speed", type=float, default=1.0, help="fraction of the joints' velocity limits (0, 1]")


def add_real_time_factor(p: argparse.ArgumentParser) -> None:
    """The simulation's sim time per wall time (for tests and demos; not --speed, the joints' fraction)."""
    p.add_argument("--real-time-factor", type=float, default=None, help=argparse.SUPPRESS)
