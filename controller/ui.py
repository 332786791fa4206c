"""``armctl ui``: the arm live in a browser, a target to drag, Move / Stop / Home (viser).

::

    armctl ui --arm so101                      # the simulation; prints http://127.0.0.1:8080 first
    armctl ui --arm so101 --port /dev/ttyACM0  # a real arm (or an ``armctl sim-bus`` port)

viser is an optional extra (``pip install 'armctl[ui]'``); without it ``armctl ui`` says how to
install it (exit 2). The page binds 127.0.0.1 unless ``--host`` names another address, and then
warns that anyone who reaches it can move the arm. What the page does: controller/ui_page.py.
This module stays light (no MuJoCo, no viser): the parser imports it for every armctl command.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import ipaddress
import threading
from typing import TYPE_CHECKING, Any

from armctl.models.errors import ConfigError

if TYPE_CHECKING:
    from armctl.controller.cli_common import Out

INSTALL = "armctl ui needs the ui extra (viser), which is not installed: pip install 'armctl[ui]'"
HTTP_PORT_DEFAULT = 8080


def require_viser() -> Any:
    """The viser module, or ConfigError (exit 2) saying how to install it."""
    try:
        import viser
    except ImportError as e:
        raise ConfigError(INSTALL) from e
    return viser


def is_loopback(host: str) -> bool:
    """True for an address only this machine reaches (127.0.0.0/8, ::1, localhost)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


# ------------------------------------------------------------------ the command
def _check_port_number(value: int) -> None:
    if not 1 <= value <= 65535:
        raise ValueError(f"--http-port must be a TCP port number 1..65535, got {value}")


def run(args: argparse.Namespace, out: "Out") -> int:
    """``armctl ui``: serve the page until Ctrl-C; the arm is held when it ends."""
    from armctl.controller import cli_common, poses
    from armctl.controller.ui_page import Page, serve

    viser = require_viser()  # before anything opens
    _check_port_number(args.http_port)
    arm = cli_common.arm_from(args)
    arm.require_driven_chain()
    rate = cli_common.rate_from(args, arm)
    solver_arm = cli_common.arm_from(args)  # the solver thread's own model data
    if not is_loopback(args.host):
        cli_common.warn(f"serving on {args.host}: anyone who can reach port {args.http_port} of this machine can move the arm")
    quit = cli_common.stop_event()
    with cli_common.open_bus(arm, args.port, out) as bus:
        q = bus.read_positions()
        cli_common.refuse_uncalibrated(arm, bus, q)
        with contextlib.redirect_stdout(io.StringIO()):  # viser's banner: armctl prints its own URL line
            server = viser.ViserServer(host=args.host, port=args.http_port, label=f"armctl ui: {arm.config.name}",
                                       verbose=False)
        solver: threading.Thread | None = None
        try:
            page = Page(server, arm, solver_arm, q, poses)
            scene = None
            if cli_common._SCENE is not None:
                from armctl.controller.ui_panels import SceneView

                scene = SceneView(server, cli_common._SCENE.path, arm)
            page.show_present(q)
            shown = "127.0.0.1" if args.host in ("0.0.0.0", "::") else args.host
            out.say(f"armctl ui: http://{shown}:{server.get_port()} ({arm.config.name}, "
                    f"{'port ' + (args.port or arm.user.settings.port) if (args.port or arm.user.settings.port) else 'simulation'}); Ctrl-C ends")
            solver = threading.Thread(target=page.solve_forever, args=(quit,), name="armctl-ui-solver", daemon=True)
            solver.start()
            serve(page, bus, arm, rate, quit, poses, scene)
        finally:
            quit.set()
            if solver is not None:  # a daemon thread still inside MuJoCo while Python shuts down can crash it
                solver.join(5.0)
            server.stop()
    out.say("armctl ui: stopped; the arm holds where it is")
    return cli_common.EXIT_OK


def add_parser(sub: Any, add_rate: Any) -> argparse.ArgumentParser:
    """``armctl ui``'s options (cli.py wires it)."""
    p = sub.add_parser("ui", help="a live 3-D page of the arm in a browser: drag a target, Move / Stop / Home "
                                  "(needs: pip install 'armctl[ui]')")
    p.add_argument("--arm", help="arm name or arm.toml path (default $ARMCTL_ARM or so101)")
    p.add_argument("--config", help="user settings/calibration file (default $ARMCTL_CONFIG or ~/.config/armctl/<arm>.toml)")
    p.add_argument("--port", help="serial port of the servo bus (default: the simulation)")
    p.add_argument("--scene", metavar="FILE",
                   help="the simulation with a scene's objects, drawn on the page: a shipped scene (cube) or an MJCF file")
    p.add_argument("--http-port", type=int, default=HTTP_PORT_DEFAULT,
                   help=f"the page's TCP port (default {HTTP_PORT_DEFAULT}; the next free one if taken)")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to serve on (default 127.0.0.1, this machine only; another lets anyone who reaches it move the arm)")
    add_rate(p)
    return p
