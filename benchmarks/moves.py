"""Moves benchmark: ``armctl move`` to random targets over ``armctl sim-bus``, judged on the physics.

For each arm (so101: Feetech STS3215; koch: Dynamixel XL430/XL330) and each
variant of the bus (plain, ``--wire-timing``, each ``--fault SPEC``), N seeded
random targets in the box x 0.12..0.25, y -0.1..0.1, z 0.05..0.2 m are moved to
in two ways:

- **fresh**: a new ``armctl sim-bus`` per target (the arm starts at ``rest``);
- **chained**: one bus, the targets one after another from where the last ended.

Every move runs the console script as a user does, ``armctl move X Y Z --arm
ARM --port PTY --json`` (benchmarks/armctl_cli.py ``run_armctl``: from a folder outside
the repository, its own ``$ARMCTL_CONFIG``), and the bus is started as ``armctl
sim-bus --control SOCK`` (sim/launch.py ``start_bus``). A target armctl
refuses (exit 1 with "out of reach" / "refusing") is not reachable and not
counted. For the rest, per cell:

- exit codes (0 reached, 1 not reached, 3 a fault on the bus, ...);
- the final tip error **from the physics**: the bus's joint angles
  (``truth()["q"]``) through FK, against the target -- not what armctl prints
  -- as median, p95 and max [mm], and the share within ``--tolerance`` (1 mm);
- move time (the planned trajectory's duration: this script plans the same
  move with ``controller.arm.Arm.plan`` from the bus's truth just before armctl
  runs) and settle time (armctl's reported duration less the move time), and
  the wall time of the whole ``armctl move`` process, medians [s].

Usage (from the repository root, with the install README describes)::

    .venv/bin/python benchmarks/moves.py                     # 100 targets per arm and cell
    .venv/bin/python benchmarks/moves.py --n 30 --wire-timing --fault drop:p=0.1 --markdown
    .venv/bin/python benchmarks/moves.py --arms koch --ways chained --n 20 --json moves.json

Goal (issue 10): at least 99% of the reachable targets within 1.0 mm on both
arms, fresh and chained; with ``--fault drop:p=0.1`` every move completes.
The numbers depend on the machine and its other load (a loaded machine makes
the loop late and the bus slow to answer).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # run as a script: this checkout's benchmarks package
    sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402

from benchmarks.jsonfile import write_json  # noqa: E402
from benchmarks.bus import machine_info  # noqa: E402
from benchmarks.armctl_cli import TipFK, run_armctl  # noqa: E402
from armctl.controller.arm import Arm, RefusedError, UnreachableError  # noqa: E402
from armctl.controller.target import Target  # noqa: E402
from armctl.models.errors import ArmError  # noqa: E402
from armctl.sim.launch import BusHandle, start_bus  # noqa: E402

ARMS = ("so101", "koch")
WAYS = ("fresh", "chained")
BOX_LOW = (0.12, -0.10, 0.05)  # [m] x, y, z of the target box
BOX_HIGH = (0.25, 0.10, 0.20)
GOAL_SHARE = 0.99
REFUSALS = ("out of reach", "refusing")


@dataclass(frozen=True)
class Variant:
    """How the bus is started: a name for the table, ``--fault`` specs, ``--wire-timing``."""

    name: str
    faults: tuple[str, ...] = ()
    wire_timing: bool = False


@dataclass
class Move:
    """One ``armctl move``: target [m], exit code, physics error [m], times [s], its error line."""

    target: list[float]
    exit_code: int
    refused: bool
    error: float | None = None  # from the physics [m]
    move_time: float | None = None
    duration: float | None = None  # armctl's report (move + settle)
    wall: float = 0.0
    message: str = ""


@dataclass
class Cell:
    arm: str
    way: str
    variant: str
    moves: list[Move] = field(default_factory=list)

    @property
    def reachable(self) -> list[Move]:
        return [m for m in self.moves if not m.refused]

    def summary(self, tolerance: float) -> dict[str, Any]:
        moves = self.reachable
        errors = np.array([m.error for m in moves if m.error is not None]) * 1000.0
        codes = Counter(m.exit_code for m in moves)
        within = int(np.sum(errors <= tolerance * 1000.0)) if errors.size else 0
        completed = [m for m in moves if m.exit_code in (0, 1) and m.error is not None]
        within_completed = sum(1 for m in completed if m.error <= tolerance)
        settle = [m.duration - m.move_time for m in moves if m.duration is not None and m.move_time is not None]
        return {
            "arm": self.arm,
            "way": self.way,
            "variant": self.variant,
            "targets": len(self.moves),
            "refused": len(self.moves) - len(moves),
            "reachable": len(moves),
            "exit_codes": dict(sorted(codes.items())),
            "within": within,
            "share_within": within / len(moves) if moves else math.nan,
            "completed": len(completed),
            "within_completed": within_completed,
            "error_median_mm": _stat(errors, 50),
            "error_p95_mm": _stat(errors, 95),
            "error_max_mm": float(errors.max()) if errors.size else math.nan,
            "move_time_median_s": _stat(np.array([m.move_time for m in moves if m.move_time is not None]), 50),
            "settle_time_median_s": _stat(np.array(settle), 50),
            "settle_time_p95_s": _stat(np.array(settle), 95),
            "wall_median_s": _stat(np.array([m.wall for m in moves]), 50),
        }


def _stat(values: np.ndarray, q: float) -> float:
    return float(np.percentile(values, q)) if values.size else math.nan


def targets(n: int, seed: int) -> np.ndarray:
    """n targets [m], shape (n, 3), uniform in the box (seeded)."""
    rng = np.random.default_rng(seed)
    return rng.uniform(BOX_LOW, BOX_HIGH, size=(n, 3))


@contextmanager
def _bus(arm: str, variant: Variant) -> Iterator[BusHandle]:
    h = start_bus(arm, faults=variant.faults, wire_timing=variant.wire_timing)
    try:
        yield h
    finally:
        h.stop()


class Runner:
    """Runs the moves of a cell; one per arm (its planner and FK are built once)."""

    def __init__(self, arm: str, config: Path, tolerance: float) -> None:
        self.arm = arm
        self.config = config
        self.tolerance = tolerance
        self.planner = Arm.load(arm, config)
        self.fk = TipFK(arm)

    def move_time(self, h: BusHandle, p: np.ndarray) -> float | None:
        """The planned trajectory's duration [s] from the bus's present truth (None if it does not plan)."""
        try:
            return float(self.planner.plan(Target.parse(p), h.q()).trajectory.duration)
        except (UnreachableError, RefusedError, ArmError, ValueError):
            return None

    def move(self, h: BusHandle, p: np.ndarray) -> Move:
        planned = self.move_time(h, p)
        t0 = time.monotonic()
        r = run_armctl("move", *(f"{v:.6f}" for v in p), "--arm", self.arm, "--port", h.port, "--json",
                       "--tolerance", str(self.tolerance), config=self.config)
        wall = time.monotonic() - t0
        try:
            data = json.loads(r.stdout)
        except json.JSONDecodeError:
            data = {}
        lines = r.stderr.strip().splitlines()
        message = str(data.get("error") or (lines[-1] if lines else ""))
        refused = r.returncode == 1 and any(word in message for word in REFUSALS)
        m = Move([float(v) for v in p], r.returncode, refused, wall=wall, message=message)
        if not refused:
            m.error = float(np.linalg.norm(self.fk(h.q()) - p))  # the physics, not armctl's word
            m.duration = data.get("duration")
            m.move_time = planned
        return m


def run_cell(runner: Runner, way: str, variant: Variant, points: np.ndarray, *, verbose: bool) -> Cell:
    cell = Cell(runner.arm, way, variant.name)
    if way == "fresh":
        for p in points:
            with _bus(runner.arm, variant) as h:
                cell.moves.append(runner.move(h, p))
            _progress(cell, verbose)
    else:
        with _bus(runner.arm, variant) as h:
            for p in points:
                cell.moves.append(runner.move(h, p))
                _progress(cell, verbose)
    return cell


def _progress(cell: Cell, verbose: bool) -> None:
    m = cell.moves[-1]
    if verbose:
        err = "refused" if m.refused else f"{m.error * 1000:6.2f} mm" if m.error is not None else "-"
        print(f"  {cell.arm} {cell.way} {cell.variant} #{len(cell.moves)}: exit {m.exit_code}, {err}"
              + (f"  ({m.message})" if m.exit_code and not m.refused else ""), file=sys.stderr, flush=True)


def _fmt(x: float, digits: int = 2) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{digits}f}"


def table(summaries: Sequence[dict[str, Any]], tolerance: float) -> str:
    """The cells as one Markdown table."""
    head = ("| arm | way | bus | reachable (refused) | exit codes | within "
            f"{tolerance * 1000:g} mm | of those completed (exit 0/1) | error median / p95 / max [mm] | move / settle (p95) / wall [s] |")
    lines = [head, "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for s in summaries:
        codes = ", ".join(f"{k}: {v}" for k, v in s["exit_codes"].items()) or "-"
        lines.append(
            f"| {s['arm']} | {s['way']} | {s['variant']} | {s['reachable']} ({s['refused']}) | {codes} | "
            f"{s['within']}/{s['reachable']} ({100 * s['share_within']:.1f}%) | {s['within_completed']}/{s['completed']} | "
            f"{_fmt(s['error_median_mm'])} / {_fmt(s['error_p95_mm'])} / {_fmt(s['error_max_mm'])} | "
            f"{_fmt(s['move_time_median_s'])} / {_fmt(s['settle_time_median_s'])} "
            f"({_fmt(s['settle_time_p95_s'])}) / {_fmt(s['wall_median_s'])} |"
        )
    return "\n".join(lines)


def goals(summaries: Sequence[dict[str, Any]], variants: Sequence[Variant]) -> list[str]:
    """The issue's goals, one line each: met or not, with the numbers."""
    out = []
    for s in summaries:
        v = next(v for v in variants if v.name == s["variant"])
        ok = s["share_within"] >= GOAL_SHARE
        line = f"{s['arm']} {s['way']} {s['variant']}: {100 * s['share_within']:.1f}% within tolerance"
        if v.faults:
            ok = ok and s["completed"] == s["reachable"]
            line += f", {s['completed']}/{s['reachable']} moves completed (exit 0 or 1)"
        out.append(f"{'met    ' if ok else 'NOT MET'}  {line}")
    return out


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--arms", default=",".join(ARMS), help="comma-separated arms (default so101,koch)")
    ap.add_argument("--ways", default=",".join(WAYS), help="fresh, chained or both (default both)")
    ap.add_argument("--n", type=int, default=100, help="targets per arm and cell (default 100)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the targets (default 0)")
    ap.add_argument("--tolerance", type=float, default=0.001, help="tip error counted as reached [m] (default 0.001)")
    ap.add_argument("--no-plain", action="store_true", help="skip the plain bus (only the variants below)")
    ap.add_argument("--wire-timing", action="store_true", help="also a cell on a bus started with --wire-timing")
    ap.add_argument("--fault", action="append", default=[], metavar="SPEC",
                    help="also a cell on a bus started with --fault SPEC (repeatable; one cell each; SPEC+SPEC: several faults on one bus)")
    ap.add_argument("--json", metavar="FILE", help="write the machine, every move and the summaries here")
    ap.add_argument("--markdown", action="store_true", help="print the table as Markdown only (for the README)")
    ap.add_argument("--quiet", action="store_true", help="no line per move on stderr")
    args = ap.parse_args(argv)
    arms = [a for a in args.arms.split(",") if a]
    ways = [w for w in args.ways.split(",") if w]
    if bad := [w for w in ways if w not in WAYS]:
        ap.error(f"--ways: unknown {', '.join(bad)} (fresh, chained)")
    if args.n < 1:
        ap.error("--n must be at least 1")
    variants = [] if args.no_plain else [Variant("plain")]
    if args.wire_timing:
        variants.append(Variant("wire-timing", wire_timing=True))
    variants += [Variant(f"fault {spec}", faults=tuple(spec.split("+"))) for spec in args.fault]
    if not variants:
        ap.error("nothing to run: --no-plain without --wire-timing or --fault")

    machine = machine_info()
    points = targets(args.n, args.seed)
    summaries, cells = [], []
    started = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="moves-bench-") as work:
        config = Path(work) / "armctl.toml"
        config.write_text("")  # an empty user config: defaults, and nothing read from the user's home
        for arm in arms:
            runner = Runner(arm, config, args.tolerance)
            for variant in variants:
                for way in ways:
                    cell = run_cell(runner, way, variant, points, verbose=not args.quiet)
                    cells.append(cell)
                    summaries.append(cell.summary(args.tolerance))
    elapsed = time.monotonic() - started
    header = (f"machine: {machine['cpu']}, {machine['cores']} cores, load {tuple(round(x, 2) for x in machine['load_average'])} "
              f"at the start, Python {machine['python']}, {machine['date']}, commit {machine['commit']}\n"
              f"protocol: N={args.n} targets per arm and cell (seed {args.seed}) in x {BOX_LOW[0]}..{BOX_HIGH[0]}, "
              f"y {BOX_LOW[1]}..{BOX_HIGH[1]}, z {BOX_LOW[2]}..{BOX_HIGH[2]} m; `armctl move --json` over "
              f"`armctl sim-bus`; error from the bus's physics; {elapsed / 60:.1f} min")
    if not args.markdown:
        print(header)
    print(table(summaries, args.tolerance))
    if not args.markdown:
        print("\ngoals (>= 99% within tolerance; with a fault, every move completes):")
        print("\n".join(goals(summaries, variants)))
    if args.json:
        write_json(args.json, {
            "machine": machine, "n": args.n, "seed": args.seed, "tolerance": args.tolerance, "summaries": summaries,
            "cells": [{"arm": c.arm, "way": c.way, "variant": c.variant, "moves": [asdict(m) for m in c.moves]}
                      for c in cells]}, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
