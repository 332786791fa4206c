"""The command ``armctl run FILE.toml [--dry-run]``: a program (``controller.program``) planned whole, then run.

With one arm, the command's (``--arm``, ``--port``); with an ``[arms]`` table, each arm on its own port
(or its own simulation), ``--arm`` and ``--port`` then refused (the program names them). Every step
runs as its command does, through a ``Session`` per arm; a ``together`` step's moves run at once
(``controller.multiarm``).
"""

from __future__ import annotations

import argparse
import contextlib
import time
from collections.abc import Mapping
from typing import Any

from armctl.controller import program as prog
from armctl.controller.multiarm import together
from armctl.models.errors import ConfigError


def run(sessions: Mapping[str, Any], planned: list[prog.PlannedStep], default_speed: float = 1.0, on_step: Any = None,
        records: list[dict[str, Any]] | None = None) -> list[dict[str, Any]]:  # fmt: skip
    """Carry out the planned steps on open ``Session``s (by arm name; "" for the one arm); one record per
    step done (into ``records``)."""
    records = [] if records is None else records
    for p in planned:
        step, t0 = p.step, time.monotonic()
        if on_step is not None:
            on_step(p)
        rec: dict[str, Any] = {"step": step.number, "what": step.describe()}
        if step.arm:
            rec["arm"] = step.arm
        if step.kind == "together":
            with together(*(sessions[part.arm] for part in step.parts)) as block:
                for part in step.parts:
                    _do(sessions[part.arm], part, default_speed)
            rec["arms"] = {part.arm: {"tip_error": r.tip_error, "duration": r.duration}
                           for part, r in zip(step.parts, block.results)}
        elif step.kind == "wait":
            time.sleep(float(step.spec["wait"]))
        else:
            rec.update(_do(sessions[step.arm], step, default_speed))
        rec["duration"] = time.monotonic() - t0
        records.append(rec)
    return records


def _do(session: Any, step: prog.Step, default_speed: float) -> dict[str, Any]:
    """One arm's step on its session: what the record says of it (nothing inside a together block)."""
    s = step.spec
    speed = s.get("speed", default_speed)
    if step.kind == "move":
        r = session.move_to(s["move"], rpy=s.get("rpy"), quat=s.get("quat"), axis=s.get("axis"),
                            linear=bool(s.get("linear", False)), speed=speed)  # fmt: skip
    elif step.kind == "joints":
        r = session.move_joints(s["joints"], degrees=bool(s.get("deg", False)), speed=speed)
    elif step.kind == "go":
        r = session.go(s["go"], speed=speed)
    else:
        g = session.grip(s["grip"], force=s.get("force"))
        return {"width": g.width, "holding": g.holding}
    return {} if r is None else {"tip_error": r.tip_error}


def cmd_run(args: argparse.Namespace, out: Any) -> int:
    """``armctl run FILE.toml [--dry-run]``."""
    from armctl.controller import cli_common
    from armctl.controller.arm import Arm
    from armctl.controller.session import NotReachedError, Session

    program = prog.load(args.file)
    if program.arms:
        given = [o for o, v in (("--port", args.port), ("--arm", getattr(args, "arm_given", None))) if v]
        if given:
            raise ConfigError(f"{program.path} names its arms and their ports in [arms]: {' and '.join(given)} "
                              "do not apply")
        arms = {a.name: Arm.load(a.arm, a.config) for a in program.arms}
        ports = {a.name: a.port for a in program.arms}
    else:
        arms, ports = {"": cli_common.arm_from(args)}, {"": args.port}
        one = arms[""]
        if program.arm is not None and program.arm != one.config.name:
            raise ConfigError(f"{program.path} is written for the {program.arm}, not the {one.config.name}: "
                              f"run it with --arm {program.arm}")  # fmt: skip
    rates = {name: cli_common.rate_from(args, arm) for name, arm in arms.items()}
    label = ", ".join(f"{name} {arm.config.name}" if name else arm.config.name for name, arm in arms.items())
    with contextlib.ExitStack() as stack:
        buses = {name: stack.enter_context(cli_common.open_bus(arm, ports[name], out)) for name, arm in arms.items()}
        q0 = {}
        for name, bus in buses.items():
            q0[name] = bus.read_positions()
            cli_common.refuse_uncalibrated(arms[name], bus, q0[name])
        planned = prog.plan(arms, program, q0)
        total = sum(p.duration for p in planned)
        if program.arms:
            out.data["arms"] = {name: arm.config.name for name, arm in arms.items()}
        else:
            out.data["arm"] = label
        out.data.update(program=str(program.path), steps=len(planned), planned_time=total)
        out.say(f"{label}: {program.path.name}: {len(planned)} steps planned and checked "
                f"(IK, limits, collisions, holding torque), about {total:.1f} s")  # fmt: skip
        for p in planned:
            who = f"{p.step.arm}: " if p.step.arm else ""
            out.say(f"  {p.step.number:3d}. {who + p.step.describe():60s} {p.duration:5.2f} s")
        if args.dry_run:
            out.data["dry_run"] = True
            out.say("dry run: nothing moved")
            return 0
        sessions = {name: Session(arm, buses[name], rate_hz=rates[name], tolerance=args.tolerance)
                    for name, arm in arms.items()}
        records: list[dict[str, Any]] = []
        out.data["results"] = records
        code = 0
        try:
            run(sessions, planned, program.speed, lambda p: out.progress(f"step {p.step.number}: {p.step.describe()}"),
                records)  # fmt: skip
        except NotReachedError as e:  # the move ran and ended short: the program stops there, the arm held
            step = planned[len(records)].step
            out.end_progress()
            out.data["failed_step"] = step.number
            out.say(f"step {step.number} ({step.describe()}): {str(e).splitlines()[0]}; the program stops, the arm holds")
            code = 1
        out.end_progress()
        bodies = {}
        for bus in buses.values():
            world = getattr(bus, "world", None)
            if world is not None and hasattr(world, "free_bodies"):
                bodies.update(world.free_bodies())
        if bodies:
            out.data["bodies"] = {k: v["pos"] for k, v in bodies.items()}
            for name, v in bodies.items():
                out.say(f"  {name} ends at {prog._vec(v['pos'])} m")
        if code == 0:
            out.say(f"done: {len(records)} steps in {sum(r['duration'] for r in records):.1f} s")
    return code
