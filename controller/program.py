"""``armctl run FILE.toml``: a program of steps, planned and checked whole before anything moves.

A program is TOML::

    arm = "so101"          # optional: the arm it is written for (refused on another)
    speed = 0.5            # optional: default fraction of the joints' velocity limits
    repeat = 1             # optional: run the steps this many times

    [[step]]
    go = "home"            # a saved pose or a keyframe (armctl go)
    [[step]]
    move = [0.135, 0.075, 0.0625]      # a tip target [m] (armctl move), with optionally
    axis = [0, 0, -1]                  # rpy = [R, P, Y] | quat = [W, X, Y, Z] | axis = [AX, AY, AZ]
    linear = true                      # a straight tip line (default false); speed = F per step too
    [[step]]
    joints = [0, -20, 10, 30, 0, 10]   # a joint-space move (armctl move --joints), deg = true for degrees
    deg = true
    [[step]]
    grip = "close"         # "open", "close" or a width [mm] (armctl grip); force = N
    [[step]]
    wait = 0.5             # [s]

Before anything moves the whole program is planned step by step, each step from the previous
step's goal, with the checks each command makes (IK, the calibrated limits, collisions along the
path and at the goal, holding torque; a grip's width and force): a step that cannot be done refuses
the program, naming its number, and nothing moves. ``--dry-run`` prints that plan and its time.
Then the steps run as the commands do (each move planned again from where the arm really is).
"""

from __future__ import annotations

import argparse
import math
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from armctl.drivers.errors import ArmError, ConfigError

if TYPE_CHECKING:
    from armctl.controller.arm import Arm

KINDS = ("move", "joints", "go", "grip", "wait")
_KEYS = {
    "move": {"move", "rpy", "quat", "axis", "linear", "speed"},
    "joints": {"joints", "deg", "speed"},
    "go": {"go", "speed"},
    "grip": {"grip", "force"},
    "wait": {"wait"},
}
GRIP_TIME_S = 1.5  # [s] a grip takes about this long (the jaw ramps and settles): for the plan's time only


class ProgramError(ConfigError):
    """A program file that cannot be read as a program (exit 2)."""


@dataclass(frozen=True)
class Step:
    number: int  # from 1, as in the file
    kind: str
    spec: dict[str, Any]

    def describe(self) -> str:
        s = self.spec
        if self.kind == "move":
            extra = "".join(f" {k} {_vec(s[k])}" for k in ("rpy", "quat", "axis") if k in s)
            return f"move to {_vec(s['move'])} m{extra}{' (line)' if s.get('linear') else ''}"
        if self.kind == "joints":
            return f"joints {_vec(s['joints'])} {'deg' if s.get('deg') else 'rad'}"
        if self.kind == "go":
            return f"go {s['go']}"
        if self.kind == "grip":
            g = s["grip"]
            return f"grip {g}" + (" mm" if not isinstance(g, str) else "")
        return f"wait {s['wait']:g} s"


@dataclass(frozen=True)
class Program:
    path: Path
    arm: str | None
    speed: float
    repeat: int
    steps: tuple[Step, ...]


@dataclass(frozen=True)
class PlannedStep:
    step: Step
    duration: float  # [s]
    goal: np.ndarray  # bus order [rad or m], where the arm is after it


def load(path: str | Path) -> Program:
    """Read and validate a program file; ProgramError (one line naming the file and step) when malformed."""
    path = Path(path).expanduser()
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ProgramError(f"program file not found: {path}") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ProgramError(f"{path}: cannot read it ({e})") from None
    except tomllib.TOMLDecodeError as e:
        raise ProgramError(f"{path}: not valid TOML ({e})") from None
    unknown = set(data) - {"arm", "speed", "repeat", "step"}
    if unknown:
        raise ProgramError(f"{path}: unknown top-level key {sorted(unknown)[0]!r} (known: arm, speed, repeat, [[step]])")
    speed = _fraction(data.get("speed", 1.0), f"{path}: speed")
    repeat = data.get("repeat", 1)
    if not isinstance(repeat, int) or isinstance(repeat, bool) or not 1 <= repeat <= 1000:
        raise ProgramError(f"{path}: repeat must be a whole number 1..1000, got {repeat!r}")
    raw = data.get("step", [])
    if not isinstance(raw, list) or not raw:
        raise ProgramError(f"{path}: no steps: add [[step]] tables (one of {', '.join(KINDS)} each)")
    steps = []
    for k, s in enumerate(raw, start=1):
        where = f"{path}: step {k}"
        if not isinstance(s, dict):
            raise ProgramError(f"{where}: must be a table")
        kinds = [kind for kind in KINDS if kind in s]
        if len(kinds) != 1:
            raise ProgramError(f"{where}: needs exactly one of {', '.join(KINDS)}, got {', '.join(kinds) or 'none'}")
        kind = kinds[0]
        extra = set(s) - _KEYS[kind]
        if extra:
            raise ProgramError(f"{where}: {kind} does not take {sorted(extra)[0]!r} (it takes {', '.join(sorted(_KEYS[kind] - {kind}))})")
        if kind == "move":
            _numbers(s["move"], 3, f"{where}: move")
            if sum(k in s for k in ("rpy", "quat", "axis")) > 1:
                raise ProgramError(f"{where}: give one of rpy, quat, axis")
            for key, n in (("rpy", 3), ("quat", 4), ("axis", 3)):
                if key in s:
                    _numbers(s[key], n, f"{where}: {key}")
        elif kind == "joints":
            if not isinstance(s["joints"], list):
                raise ProgramError(f"{where}: joints must be a list of numbers")
            _numbers(s["joints"], len(s["joints"]), f"{where}: joints")
        elif kind == "go" and not isinstance(s["go"], str):
            raise ProgramError(f"{where}: go takes a pose or keyframe name")
        elif kind == "grip" and not (s["grip"] in ("open", "close") or _is_number(s["grip"])):
            raise ProgramError(f"{where}: grip takes \"open\", \"close\" or a width in mm, got {s['grip']!r}")
        elif kind == "wait" and not (_is_number(s["wait"]) and 0 <= s["wait"] <= 3600):
            raise ProgramError(f"{where}: wait takes seconds, 0..3600, got {s['wait']!r}")
        if "speed" in s:
            _fraction(s["speed"], f"{where}: speed")
        steps.append(Step(k, kind, dict(s)))
    arm = data.get("arm")
    if arm is not None and not isinstance(arm, str):
        raise ProgramError(f"{path}: arm must be an arm's name")
    return Program(path, arm, speed, repeat, tuple(steps))


def plan(arm: "Arm", program: Program, q_start: np.ndarray) -> list[PlannedStep]:
    """Every step planned from the previous one's goal, with the commands' checks; ProgramError(refused)
    naming the step that cannot be done."""
    from armctl.controller import gripper, poses
    from armctl.controller.arm import RefusedError
    from armctl.controller.target import Target

    q = np.asarray(q_start, dtype=float)
    out: list[PlannedStep] = []
    geometry = None
    for _ in range(program.repeat):
        for step in program.steps:
            s = step.spec
            speed = float(s.get("speed", program.speed))
            try:
                if step.kind == "move":
                    target = Target.parse(s["move"], rpy=s.get("rpy"), quat=s.get("quat"), axis=s.get("axis"),
                                          orientation_tolerance=arm.user.settings.orientation_tolerance)  # fmt: skip
                    p = arm.plan(target, q, linear=bool(s.get("linear", False)), speed=speed)
                    duration, q = p.trajectory.duration, np.asarray(p.goal, dtype=float)
                elif step.kind in ("joints", "go"):
                    goal = (poses.joint_goal(arm, [float(v) for v in s["joints"]], degrees=bool(s.get("deg", False)))
                            if step.kind == "joints" else poses.resolve(arm, s["go"]).q)  # fmt: skip
                    traj = arm.plan_joints(goal, q, speed=speed)
                    duration, q = traj.duration, np.asarray(goal, dtype=float)
                elif step.kind == "grip":
                    geometry = geometry or gripper.arm_geometry(arm)
                    action, width = gripper.parse_action(s["grip"])
                    gripper.grip_fraction(arm.config, geometry, s.get("force"))
                    angle = {"open": geometry.open, "close": geometry.closed}.get(action)
                    angle = geometry.angle(width) if angle is None else angle  # a width out of range raises here
                    q = q.copy()
                    q[list(arm.joint_names).index(geometry.joint)] = float(
                        np.clip(angle, *arm_limits(arm, geometry.joint)))
                    duration = GRIP_TIME_S
                else:
                    duration = float(s["wait"])
            except (ArmError, ValueError) as e:
                why = str(e).splitlines()[0].removesuffix("; nothing was moved")
                msg = f"{program.path.name}: step {step.number} ({step.describe()}): {why}; nothing was moved"
                raise RefusedError(msg, [msg]) from e
            out.append(PlannedStep(step, duration, q))
    return out


def arm_limits(arm: "Arm", joint: str) -> tuple[float, float]:
    k = list(arm.joint_names).index(joint)
    return float(arm.lower[k]), float(arm.upper[k])


def run(session: Any, planned: list[PlannedStep], default_speed: float = 1.0, on_step: Any = None,
        records: list[dict[str, Any]] | None = None) -> list[dict[str, Any]]:  # fmt: skip
    """Carry out the planned steps on an open ``Session``; one record per step done (into ``records``)."""
    records = [] if records is None else records
    for p in planned:
        s, t0 = p.step.spec, time.monotonic()
        if on_step is not None:
            on_step(p)
        speed = s.get("speed", default_speed)
        rec: dict[str, Any] = {"step": p.step.number, "what": p.step.describe()}
        if p.step.kind == "move":
            r = session.move_to(s["move"], rpy=s.get("rpy"), quat=s.get("quat"), axis=s.get("axis"),
                                linear=bool(s.get("linear", False)), speed=speed)  # fmt: skip
            rec.update(tip_error=r.tip_error)
        elif p.step.kind == "joints":
            r = session.move_joints(s["joints"], degrees=bool(s.get("deg", False)), speed=speed)
            rec.update(tip_error=r.tip_error)
        elif p.step.kind == "go":
            r = session.go(s["go"], speed=speed)
            rec.update(tip_error=r.tip_error)
        elif p.step.kind == "grip":
            g = session.grip(s["grip"], force=s.get("force"))
            rec.update(width=g.width, holding=g.holding)
        else:
            time.sleep(float(s["wait"]))
        rec["duration"] = time.monotonic() - t0
        records.append(rec)
    return records


def cmd_run(args: argparse.Namespace, out: Any) -> int:
    """``armctl run FILE.toml [--dry-run]``."""
    from armctl.controller import cli
    from armctl.controller.session import NotReachedError, Session

    program = load(args.file)
    arm = cli._load(args)
    if program.arm is not None and program.arm != arm.config.name:
        raise ConfigError(f"{program.path} is written for the {program.arm}, not the {arm.config.name}: "
                          f"run it with --arm {program.arm}")  # fmt: skip
    rate = cli._rate(args, arm)
    with cli._open_bus(arm, args.port, out) as bus:
        q0 = bus.read_positions()
        cli._refuse_uncalibrated(arm, bus, q0)
        planned = plan(arm, program, q0)
        total = sum(p.duration for p in planned)
        out.data.update(arm=arm.config.name, program=str(program.path), steps=len(planned), planned_time=total)
        out.say(f"{arm.config.name}: {program.path.name}: {len(planned)} steps planned and checked "
                f"(IK, limits, collisions, holding torque), about {total:.1f} s")  # fmt: skip
        for p in planned:
            out.say(f"  {p.step.number:3d}. {p.step.describe():60s} {p.duration:5.2f} s")
        if args.dry_run:
            out.data["dry_run"] = True
            out.say("dry run: nothing moved")
            return 0
        session = Session(arm, bus, rate_hz=rate, tolerance=args.tolerance)
        records: list[dict[str, Any]] = []
        out.data["results"] = records
        code = 0
        try:
            run(session, planned, program.speed, lambda p: out.progress(f"step {p.step.number}: {p.step.describe()}"),
                records)  # fmt: skip
        except NotReachedError as e:  # the move ran and ended short: the program stops there, the arm held
            step = planned[len(records)].step
            out.end_progress()
            out.data["failed_step"] = step.number
            out.say(f"step {step.number} ({step.describe()}): {str(e).splitlines()[0]}; the program stops, the arm holds")
            code = 1
        out.end_progress()
        world = getattr(bus, "world", None)
        if world is not None and hasattr(world, "free_bodies"):
            bodies = world.free_bodies()
            if bodies:
                out.data["bodies"] = {k: v["pos"] for k, v in bodies.items()}
                for name, v in bodies.items():
                    out.say(f"  {name} ends at {_vec(v['pos'])} m")
        if code == 0:
            out.say(f"done: {len(records)} steps in {sum(r['duration'] for r in records):.1f} s")
    return code


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _numbers(v: Any, n: int, where: str) -> None:
    if not isinstance(v, list) or len(v) != n or not all(_is_number(x) for x in v):
        raise ProgramError(f"{where} takes {n} numbers, got {v!r}")


def _fraction(v: Any, where: str) -> float:
    if not _is_number(v) or not 0 < v <= 1:
        raise ProgramError(f"{where} must be a fraction in (0, 1], got {v!r}")
    return float(v)


def _vec(v: Any) -> str:
    return "(" + ", ".join(f"{float(x):.4f}" for x in v) + ")"
