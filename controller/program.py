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

Two arms (or more): an ``[arms]`` table names each arm with its port (none: its own simulation)
and, optionally, its calibration file; each step then says which arm it is for, and a
``together`` step holds moves of several arms that start and end at the same time
(``controller.multiarm.together``)::

    [arms]
    left = {arm = "so101", port = "/dev/ttyACM0"}
    right = {arm = "so101", port = "/dev/ttyACM1", config = "~/.config/armctl/so101-right.toml"}

    [[step]]
    arm = "left"
    grip = "open"
    [[step]]
    together = [{arm = "left", move = [0.2, 0.05, 0.15]}, {arm = "right", go = "home"}]

Before anything moves the whole program is planned step by step, each step from the previous
step's goal, with the checks each command makes (IK, the calibrated limits, collisions along the
path and at the goal, holding torque; a grip's width and force): a step that cannot be done refuses
the program, naming its number, and nothing moves. ``--dry-run`` prints that plan and its time.
Then the steps run as the commands do (each move planned again from where the arm really is;
``controller.cli_run``).
"""

from __future__ import annotations

import math
import re
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from armctl.models.errors import ArmError, ConfigError

if TYPE_CHECKING:
    from armctl.controller.arm import Arm

KINDS = ("move", "joints", "go", "grip", "wait", "together")
MOVES = ("move", "joints", "go")  # the kinds a together step holds
_KEYS = {
    "move": {"move", "rpy", "quat", "axis", "linear", "speed", "arm"},
    "joints": {"joints", "deg", "speed", "arm"},
    "go": {"go", "speed", "arm"},
    "grip": {"grip", "force", "arm"},
    "wait": {"wait"},
    "together": {"together"},
}
_ARM_KEYS = {"arm", "port", "config"}
GRIP_TIME_S = 1.5  # [s] a grip takes about this long (the jaw ramps and settles): for the plan's time only


class ProgramError(ConfigError):
    """A program file that cannot be read as a program (exit 2)."""


@dataclass(frozen=True)
class Step:
    number: int  # from 1, as in the file
    kind: str
    spec: dict[str, Any]
    arm: str = ""  # the arm's name in [arms] ("": the program's one arm)
    parts: tuple["Step", ...] = ()  # a together step's moves, one per arm

    def describe(self) -> str:
        s = self.spec
        if self.kind == "together":
            return "together: " + ", ".join(f"{p.arm} {p.describe()}" for p in self.parts)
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
class ArmEntry:
    """One arm of an ``[arms]`` table: its name in the program, the arm (name or arm.toml), its port
    (None: its own simulation) and calibration file (None: the arm's default)."""

    name: str
    arm: str
    port: str | None = None
    config: str | None = None


@dataclass(frozen=True)
class Program:
    path: Path
    arm: str | None
    speed: float
    repeat: int
    steps: tuple[Step, ...]
    arms: tuple[ArmEntry, ...] = ()  # from [arms]; empty: the command's one arm


@dataclass(frozen=True)
class PlannedStep:
    step: Step
    duration: float  # [s]
    goals: Mapping[str, np.ndarray]  # per arm (its name; "" for the one arm): bus order [rad or m] after it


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
    unknown = set(data) - {"arm", "speed", "repeat", "step", "arms"}
    if unknown:
        raise ProgramError(f"{path}: unknown top-level key {sorted(unknown)[0]!r} (known: arm, speed, repeat, [arms], [[step]])")
    speed = _fraction(data.get("speed", 1.0), f"{path}: speed")
    repeat = data.get("repeat", 1)
    if not isinstance(repeat, int) or isinstance(repeat, bool) or not 1 <= repeat <= 1000:
        raise ProgramError(f"{path}: repeat must be a whole number 1..1000, got {repeat!r}")
    arms = _arms(data.get("arms"), path)
    if arms and "arm" in data:
        raise ProgramError(f"{path}: give either arm = NAME or an [arms] table, not both")
    names = [a.name for a in arms]
    raw = data.get("step", [])
    if not isinstance(raw, list) or not raw:
        raise ProgramError(f"{path}: no steps: add [[step]] tables (one of {', '.join(KINDS)} each)")
    steps = []
    for k, s in enumerate(raw, start=1):
        where = f"{path}: step {k}"
        step = _step(s, k, where, names, KINDS)
        if step.kind == "together":
            parts = step.spec["together"]
            if not isinstance(parts, list) or len(parts) < 2:
                raise ProgramError(f"{where}: together takes a list of two or more moves ({{arm = NAME, move = ...}})")
            if not names:
                raise ProgramError(f"{where}: together needs an [arms] table naming two or more arms")
            moves = tuple(_step(p, k, f"{where}: together move {j}", names, MOVES, arm_required=True)
                          for j, p in enumerate(parts, start=1))
            arm_names = [m.arm for m in moves]
            if len(set(arm_names)) != len(arm_names):
                raise ProgramError(f"{where}: together moves each arm once, got {', '.join(arm_names)}")
            step = Step(k, "together", {}, "", moves)
        steps.append(step)
    arm = data.get("arm")
    if arm is not None and not isinstance(arm, str):
        raise ProgramError(f"{path}: arm must be an arm's name")
    return Program(path, arm, speed, repeat, tuple(steps), arms)


def _arms(table: Any, path: Path) -> tuple[ArmEntry, ...]:
    if table is None:
        return ()
    if not isinstance(table, dict) or not table:
        raise ProgramError(f"{path}: [arms] names each arm: left = {{arm = \"so101\", port = \"/dev/ttyACM0\"}}")
    out = []
    for name, entry in table.items():
        where = f"{path}: arms.{name}"
        if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_-]*", name):
            raise ProgramError(f"{where}: an arm's name is a word (letters, digits, _ and -)")
        if not isinstance(entry, dict) or not isinstance(entry.get("arm"), str):
            raise ProgramError(f"{where}: needs arm = NAME (an arm's name or arm.toml path)")
        extra = set(entry) - _ARM_KEYS
        if extra:
            raise ProgramError(f"{where}: does not take {sorted(extra)[0]!r} (it takes arm, port, config)")
        for key in ("port", "config"):
            if key in entry and not isinstance(entry[key], str):
                raise ProgramError(f"{where}: {key} must be a string")
        out.append(ArmEntry(name, entry["arm"], entry.get("port"), entry.get("config")))
    ports = [a.port for a in out if a.port is not None]
    if len(set(ports)) != len(ports):
        raise ProgramError(f"{path}: [arms]: two arms on one port; give each arm its own bus")
    return tuple(out)


def _step(s: Any, number: int, where: str, arms: list[str], kinds: tuple[str, ...], *, arm_required: bool = False) -> Step:
    """One step's table, validated: Step (a together step's parts are parsed by the caller)."""
    if not isinstance(s, dict):
        raise ProgramError(f"{where}: must be a table")
    found = [kind for kind in kinds if kind in s]
    if len(found) != 1:
        raise ProgramError(f"{where}: needs exactly one of {', '.join(kinds)}, got {', '.join(found) or 'none'}")
    kind = found[0]
    extra = set(s) - _KEYS[kind]
    if extra:
        takes = sorted(_KEYS[kind] - {kind, "arm"})
        raise ProgramError(f"{where}: {kind} does not take {sorted(extra)[0]!r}" + (f" (it takes {', '.join(takes)})" if takes else ""))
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
    arm = s.get("arm", "")
    if kind not in ("wait", "together"):
        if arms and not arm and (arm_required or len(arms) > 1):
            raise ProgramError(f"{where}: which arm? add arm = one of {', '.join(arms)}")
        if arm and arm not in arms:
            raise ProgramError(f"{where}: arm {arm!r} is not in [arms]" + (f" ({', '.join(arms)})" if arms else ""))
        arm = arm or (arms[0] if arms else "")
    spec = {k: v for k, v in s.items() if k != "arm"}
    return Step(number, kind, spec, arm)


def plan(arms: Mapping[str, "Arm"], program: Program, q_start: Mapping[str, np.ndarray]) -> list[PlannedStep]:
    """Every step planned from the previous one's goal (per arm), with the commands' checks;
    RefusedError naming the step that cannot be done. ``arms`` / ``q_start``: by the names of the
    program's [arms] ("" for a program of one arm)."""
    from armctl.controller.arm import RefusedError

    q = {name: np.asarray(v, dtype=float) for name, v in q_start.items()}
    out: list[PlannedStep] = []
    for _ in range(program.repeat):
        for step in program.steps:
            try:
                if step.kind == "together":
                    durations = []
                    for part in step.parts:
                        d, q[part.arm] = _plan_step(arms[part.arm], part, q[part.arm], program.speed)
                        durations.append(d)
                    duration = max(durations)
                elif step.kind == "wait":
                    duration = float(step.spec["wait"])
                else:
                    duration, q[step.arm] = _plan_step(arms[step.arm], step, q[step.arm], program.speed)
            except (ArmError, ValueError) as e:
                why = str(e).splitlines()[0].removesuffix("; nothing was moved")
                msg = f"{program.path.name}: step {step.number} ({step.describe()}): {why}; nothing was moved"
                raise RefusedError(msg, [msg]) from e
            out.append(PlannedStep(step, duration, dict(q)))
    return out


def _plan_step(arm: "Arm", step: Step, q: np.ndarray, default_speed: float) -> tuple[float, np.ndarray]:
    """(duration [s], the arm's goal after it) for a move, joints, go or grip step, with its command's checks."""
    from armctl.controller import gripper, poses
    from armctl.controller.target import Target

    s = step.spec
    speed = float(s.get("speed", default_speed))
    if step.kind == "move":
        target = Target.parse(s["move"], rpy=s.get("rpy"), quat=s.get("quat"), axis=s.get("axis"),
                              orientation_tolerance=arm.user.settings.orientation_tolerance)  # fmt: skip
        p = arm.plan(target, q, linear=bool(s.get("linear", False)), speed=speed)
        return p.trajectory.duration, np.asarray(p.goal, dtype=float)
    if step.kind in ("joints", "go"):
        goal = (poses.joint_goal(arm, [float(v) for v in s["joints"]], degrees=bool(s.get("deg", False)))
                if step.kind == "joints" else poses.resolve(arm, s["go"]).q)  # fmt: skip
        return arm.plan_joints(goal, q, speed=speed).duration, np.asarray(goal, dtype=float)
    geometry = gripper.arm_geometry(arm)
    action, width = gripper.parse_action(s["grip"])
    gripper.grip_fraction(arm.config, geometry, s.get("force"))
    angle = {"open": geometry.open, "close": geometry.closed}.get(action)
    angle = geometry.angle(width) if angle is None else angle  # a width out of range raises here
    q = q.copy()
    k = list(arm.joint_names).index(geometry.joint)
    q[k] = float(np.clip(angle, arm.lower[k], arm.upper[k]))
    return GRIP_TIME_S, q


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
