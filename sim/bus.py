"""The virtual servo bus: a pseudo-terminal that answers like a chain of real servos.

``python -m armctl.sim.bus --arm so101`` loads ``models/so101/arm.toml`` and its
MJCF, starts the physics (:class:`sim.world.World`) in a background thread,
opens a pseudo-terminal and prints the slave path (e.g. ``/dev/pts/3``) as
the first line of stdout. Anything that opens that path like a USB serial
adapter -- dynamixel_sdk, scservo_sdk, plain pyserial -- talks Protocol 2.0
(Dynamixel arms) or the Feetech protocol (Feetech arms) to virtual servos
whose control tables are those of the real models (:mod:`sim.tables`) and
whose joints are the physics (:mod:`sim.servos`).

The wire's behaviour is :class:`sim.server.BusServer`'s; what a real bus adds
(baud rate, answer times, a USB adapter) is :mod:`sim.wire`'s.

Around the wire: faults (:mod:`sim.faults`), a goal log (every Goal Position
written, with the physics angle it means), a control channel
(``--control PATH``, a Unix socket speaking JSON lines; see
:class:`ControlServer`) for tests in other processes, and a hand that poses
the limp arm (:mod:`sim.hand`; ``--hand`` reads its commands on stdin) for
trying ``armctl calibrate`` without hardware.
"""
from __future__ import annotations

import argparse
import math
import os
import signal
import sys
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from armctl.models import armtoml, scene_path
from armctl.sim.control import ControlServer, GoalLog
from armctl.sim.faults import KEYS, FaultEngine, FaultKind, FaultSpec
from armctl.sim.hand import HandCommands
from armctl.sim.server import BusServer
from armctl.sim.servos import VirtualServo
from armctl.sim.tables import Vendor, table
from armctl.sim.wire import FTDI_DEFAULT_LATENCY_MS, LATENCY_MS_MAX, USB_PACKET_DATA


# ---------------------------------------------------------------------------- arm.toml
@dataclass(frozen=True)
class JointEntry:
    """One ``[[joint]]`` of arm.toml as the bus needs it."""

    name: str
    id: int
    servo: str
    zero_ticks: int
    direction: int
    travel_per_turn: float = 2.0 * math.pi  # [rad] per servo turn; a slide's metres_per_turn [m]


@dataclass(frozen=True)
class ArmEntry:
    """The parts of arm.toml the bus reads: MJCF path, vendor, protocol, baud [bit/s], joints."""

    name: str
    mjcf: Path
    vendor: Vendor
    protocol: str
    baud: int
    rest: str | None
    joints: tuple[JointEntry, ...]


def load_arm(arm: str | Path) -> ArmEntry:
    """Read ``models/<arm>/arm.toml`` (an arm name, a folder or the toml path)."""
    path = armtoml.locate(arm)
    cfg = armtoml.read(path)
    try:
        a = cfg["arm"]
        vendor = Vendor(str(a["vendor"]).lower())
        joints = tuple(
            JointEntry(name=str(j["name"]), id=int(j["id"]), servo=str(j["servo"]).lower(),
                       zero_ticks=int(j.get("zero_ticks", 2048)), direction=int(j.get("direction", 1)),
                       travel_per_turn=float(j.get("metres_per_turn", 2.0 * math.pi)))
            for j in cfg["joint"]
        )
        default_protocol = "2.0" if vendor is Vendor.DYNAMIXEL else "sts"
        entry = ArmEntry(
            name=str(a.get("name", path.parent.name)), mjcf=path.parent / str(a["mjcf"]), vendor=vendor,
            protocol=str(a.get("protocol", default_protocol)).lower(), baud=int(a.get("baud", 1_000_000)),
            rest=(str(a["rest"]) if a.get("rest") else None), joints=joints,
        )
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{path}: needs [arm] mjcf/vendor and [[joint]] name/id/servo entries ({e!r})") from e
    for j in joints:
        if table(j.servo).vendor is not vendor:
            raise ValueError(f"{path}: joint {j.name} has a {j.servo} servo, not a {vendor.value} one")
    return entry


def random_zeros(ranges: np.ndarray, ticks_per_turn: Sequence[float], position_max: Sequence[int],
                 travel_per_turn: Sequence[float], seed: int, margin: int = 32) -> list[tuple[int, int]]:
    """Random (factory_zero [ticks], mount_sign) per joint keeping its whole range inside 0..position_max.

    ranges: (n, 2) joint limits [rad or m] (±inf: most of a turn is assumed);
    travel_per_turn: joint motion per servo turn [rad or m].
    """
    rng = np.random.default_rng(seed)
    out = []
    for (lo, hi), tpt, pmax, travel in zip(ranges, ticks_per_turn, position_max, travel_per_turn):
        if not (math.isfinite(lo) and math.isfinite(hi)):
            lo, hi = -0.45 * travel, 0.45 * travel
        k = tpt / travel
        sign = int(rng.choice([-1, 1]))
        if sign > 0:
            zmin, zmax = margin - lo * k, pmax - margin - hi * k
        else:
            zmin, zmax = margin + hi * k, pmax - margin + lo * k
        if zmin > zmax:  # range wider than the encoder: centre it
            zmin = zmax = 0.5 * (zmin + zmax)
        out.append((int(round(rng.uniform(zmin, zmax))), sign))
    return out


# ---------------------------------------------------------------------------- main
def build(arm: ArmEntry, world: Any, *, factory_zeros: str = "nominal", seed: int = 0,
          baud: int | None = None, servos: Sequence[str] | None = None,
          factory_new: Sequence[str] = ()) -> list[VirtualServo]:
    """The servos of an arm on ``world`` (joint i of the world = joint i of arm.toml)."""
    tables = [table(j.servo) for j in arm.joints]
    if factory_zeros == "random":
        zeros = random_zeros(np.asarray(world.joint_range), [t.ticks_per_turn for t in tables],
                             [t.position_max for t in tables], [j.travel_per_turn for j in arm.joints], seed)
    elif factory_zeros == "nominal":
        zeros = [(j.zero_ticks, j.direction) for j in arm.joints]
    else:
        raise ValueError(f"factory zeros must be 'nominal' or 'random', got {factory_zeros!r}")
    names = [j.name for j in arm.joints]
    for n in list(servos or []) + list(factory_new):
        if n not in names:
            raise ValueError(f"no joint {n!r} in {arm.name}; joints: {', '.join(names)}")
    out = []
    for i, (j, t, (zero, sign)) in enumerate(zip(arm.joints, tables, zeros)):
        if servos and j.name not in servos:
            continue
        new = j.name in factory_new
        sid = 1 if new else j.id
        rate = t.default_baud if new else (baud or arm.baud)
        out.append(VirtualServo(t, world, i, servo_id=sid, baud=rate, factory_zero=zero, mount_sign=sign,
                                travel_per_turn=j.travel_per_turn))
    return out


_HAND_HELP = """\
posing the limp arm by hand (--hand): type these where the bus runs, one per line, e.g. while
`armctl calibrate` waits for Enter in another terminal; each answers one line "hand: ..." once the arm
is there:
  zero                 hold the arm in its zero pose (every joint at 0)
  JOINT ANGLE ...      turn JOINT to ANGLE [deg; mm on a slide] and hold it, e.g. shoulder_pan 20
  sweep [JOINT ...]    from the zero pose, take each joint (default: every one) to both ends, one after
                       the other (folding the arm clear of the floor); then back to the pose held before
  where                the joints' angles now (the physics)
  let go               let go of the arm (it falls where torque is off)
The hand cannot overpower a servo whose torque is on."""


def _number(text: str, ok: Callable[[float], bool], need: str) -> float:
    """A finite number for which ``ok`` holds, else the argument error "must be ``need``"."""
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not (math.isfinite(v) and ok(v)):
        raise argparse.ArgumentTypeError(f"must be {need}, got {text!r}")
    return v


def _positive(text: str) -> float:
    return _number(text, lambda v: v > 0.0, "a number > 0")


def _latency_ms(text: str) -> float:
    return _number(text, lambda v: 0.0 <= v <= LATENCY_MS_MAX, f"a number of ms from 0 to {LATENCY_MS_MAX}")


def _natural(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        v = -1
    if v < 0:
        raise argparse.ArgumentTypeError(f"must be a whole number >= 0, got {text!r}")
    return v


def main(argv: Sequence[str] | None = None, prog: str = "python -m armctl.sim.bus",
         parser_class: type[argparse.ArgumentParser] = argparse.ArgumentParser) -> int:
    """``python -m armctl.sim.bus``: serve an arm's virtual servo bus until Ctrl-C / SIGTERM; returns the exit code.

    The slave path of the pty is the first line on stdout. Exit codes: 0
    after a clean stop, 2 for a bad argument or arm file. ``parser_class``:
    the argument parser to use (``armctl sim-bus`` hands in its own, whose
    errors are one line).
    """
    ap = parser_class(prog=prog, description=__doc__.split("\n\n")[0], epilog=_HAND_HELP,
                      formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--arm", default="so101", help="arm name under models/, or a folder / arm.toml path")
    ap.add_argument("--real-time-factor", type=_positive, default=1.0, help="simulation real-time factor (> 0, default 1)")
    ap.add_argument("--factory-zeros", choices=("nominal", "random"), default="nominal",
                    help="raw ticks at q=0 and mount signs: arm.toml's (nominal) or random (needs calibration)")
    ap.add_argument("--seed", type=_natural, default=0,
                    help="seed (>= 0) for --factory-zeros random and the servos' answer times (--wire-timing)")
    ap.add_argument("--link", help="also make this symlink to the pty (a stable port name)")
    ap.add_argument("--wire-timing", action="store_true",
                    help="delay replies by the bytes' time on the wire (10 bits per byte at the baud rate)")
    ap.add_argument("--usb-latency-ms", type=_latency_ms, default=0.0, metavar="MS",
                    help="replies reach the host as through a USB-serial adapter whose FTDI latency timer is MS "
                         f"(FTDI chips come with {FTDI_DEFAULT_LATENCY_MS}; 1 when set low): held until the timer "
                         f"runs out or {USB_PACKET_DATA} bytes fill a USB packet (default 0: no adapter)")
    ap.add_argument("--goal-log", help="append every goal written on the wire to this JSON-lines file")
    ap.add_argument("--control", help="Unix socket path of the JSON-lines control channel")
    ap.add_argument("--fault", action="append", default=[], metavar="SPEC",
                    help="fault to inject, KIND[:key=value]..., e.g. silent:id=3:after=1.5 or drop:p=0.1 "
                         "(repeatable); kinds: " + "; ".join(f"{k.value} ({', '.join(KEYS[k])})" for k in FaultKind))
    ap.add_argument("--hand", action="store_true",
                    help="read hand commands on stdin to pose the limp arm (for `armctl calibrate`; see below)")
    ap.add_argument("--baud", type=int, help="baud rate of every servo [bit/s] (default: arm.toml's)")
    ap.add_argument("--servos", help="comma-separated joints whose servos are connected (default: all)")
    ap.add_argument("--factory-new", action="append", default=[], metavar="JOINT",
                    help="this joint's servo is fresh from the factory: id 1 at the model's default baud")
    ap.add_argument("--keyframe", help="initial pose (default: arm.toml's rest keyframe if the MJCF has it)")
    ap.add_argument("--scene", metavar="FILE",
                    help="add a scene's objects to the world: a shipped scene's name (e.g. cube) or an MJCF file")
    ap.add_argument("--exit-on-stdin-eof", action="store_true",
                    help="stop when stdin closes (a test harness that dies takes the bus with it)")
    args = ap.parse_args(argv)

    try:
        faults = [FaultSpec.parse(f) for f in args.fault]
        arm = load_arm(args.arm)
        scene = None if args.scene is None else scene_path(args.scene)
    except (ValueError, KeyError, OSError) as e:
        print(f"{prog}: {e.args[0] if isinstance(e, KeyError) else e}", file=sys.stderr)
        return 2
    protocol = "dynamixel" if arm.vendor is Vendor.DYNAMIXEL else "feetech"
    if args.baud is not None:
        for j in arm.joints:
            t = table(j.servo)
            if args.baud not in t.baud_rates.values():
                print(f"{prog}: {j.servo} cannot run at {args.baud} bit/s; valid: "
                      f"{sorted(t.baud_rates.values())}", file=sys.stderr)
                return 2

    from armctl.sim.world import World

    joints = [j.name for j in arm.joints]
    motors = [j.servo for j in arm.joints]
    keyframe = args.keyframe or arm.rest
    gear = [2.0 * math.pi / j.travel_per_turn for j in arm.joints]  # servo shaft rad per joint unit
    try:
        world = World(arm.mjcf, joints, motors, keyframe=keyframe, transmission=gear, scene=scene)
    except ValueError as e:
        if args.keyframe or "keyframe" not in str(e):
            print(f"{prog}: {e}", file=sys.stderr)
            return 2
        world = World(arm.mjcf, joints, motors, transmission=gear, scene=scene)  # no such keyframe: the default pose
    try:
        servos = build(arm, world, factory_zeros=args.factory_zeros, seed=args.seed, baud=args.baud,
                       servos=[s for s in (args.servos or "").split(",") if s] or None,
                       factory_new=args.factory_new)
    except ValueError as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return 2

    engine = FaultEngine()
    for f in faults:
        engine.install(f)
    try:
        goal_log = GoalLog(args.goal_log)
    except OSError as e:
        print(f"{prog}: cannot open the goal log {args.goal_log}: {e.strerror or e}", file=sys.stderr)
        return 2
    hand = HandCommands(world) if args.hand else None
    bus = BusServer(world, servos, protocol, wire_timing=args.wire_timing, goal_log=goal_log,
                    faults=engine, link=args.link, hand=hand, usb_latency=1e-3 * args.usb_latency_ms, seed=args.seed)
    done = threading.Event()
    control: ControlServer | None = None
    try:
        control = ControlServer(args.control, bus, done.set) if args.control else None
        path = bus.open()
    except OSError as e:
        print(f"{prog}: cannot open the control socket or the pty: {e}", file=sys.stderr)
        if control is not None:
            control.close()
        return 2
    sys.setswitchinterval(0.0005)  # the wire thread answers within ~1 ms while physics runs
    world.start(args.real_time_factor)
    if control is not None:
        control.start()
    server = threading.Thread(target=bus.serve_forever, name="sim-bus-wire", daemon=True)
    server.start()

    def _signal(signum: int, frame: Any) -> None:
        done.set()

    signal.signal(signal.SIGTERM, _signal)
    signal.signal(signal.SIGINT, _signal)
    if args.exit_on_stdin_eof or hand is not None:
        def _watch_stdin() -> None:
            # os.read on the raw fd: a daemon thread blocked in sys.stdin would abort interpreter shutdown
            pending = b""
            try:
                while chunk := os.read(0, 4096):
                    if hand is None:
                        continue
                    pending += chunk
                    while b"\n" in pending:
                        line, pending = pending.split(b"\n", 1)
                        if line.strip():
                            print(_hand_reply(hand, line.decode(errors="replace")), flush=True)
            except OSError:
                pass
            if args.exit_on_stdin_eof:
                done.set()

        threading.Thread(target=_watch_stdin, name="sim-bus-stdin", daemon=True).start()
    print(path, flush=True)
    ids = ", ".join(f"{s.id}" for s in servos)
    print(f"sim.bus: {arm.name} ({protocol} {arm.protocol}) on {path}"
          + (f" -> {args.link}" if args.link else "")
          + f"; servos {ids}; control {args.control or 'off'}"
          + (f"; USB latency timer {args.usb_latency_ms:g} ms" if bus.adapter is not None else "")
          + ("; hand: type hand commands here (help lists them)" if hand is not None else ""), flush=True)
    try:
        while not done.wait(0.05):
            pass
    finally:
        bus.stop()
        server.join(timeout=2.0)
        if control is not None:
            control.close()
        world.stop()
        bus.close()
        goal_log.close()
    return 0


def _hand_reply(hand: HandCommands, line: str) -> str:
    """The one-line answer to a hand command typed on stdin (a bad command says what is valid)."""
    try:
        return hand.run(line)
    except ValueError as e:
        return f"hand: {e}"
    except Exception as e:  # noqa: BLE001 - the hand must not take the bus down
        return f"hand: failed: {type(e).__name__}: {e}"


if __name__ == "__main__":
    sys.exit(main())
