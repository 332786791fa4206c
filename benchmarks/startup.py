"""Start-up: how long ``armctl ik`` and ``armctl move`` take from a cold start, as a user runs them.

Each run is a new process of the installed ``armctl`` console script (``benchmarks/armctl_cli.py``:
outside the repository, an empty config), timed from before it is spawned to its exit:

- ``armctl ik --arm A X Y Z``: start, load the arm, solve, check and print (the whole command);
- ``armctl move --arm A X Y Z --json`` in simulation: the time to its printed report less the move's
  own ``duration`` (the control loop, from its first goal to its end): the start-up to the first goal
  plus the report's making, an upper bound on the time to the first goal;
- ``armctl move --arm A X Y Z --port P`` over ``armctl sim-bus`` (started once per arm, its servos at
  the nominal assembly): from the spawn to the first Goal Position write on the wire, by the bus's
  goal log (its host clock), handshake and planning included, as on a real bus. The moves alternate
  between two targets, so that each one moves the arm.

The goal (issue 15): under 0.5 s from a cold start to the answer or the first goal. "Cold" means a new
interpreter; the operating system's file cache is warm after the first run (the first run of each
cell is left out of the statistics, as a user who just installed has that cache warm too).

Usage (from the repository root, with README's install)::

    .venv/bin/python benchmarks/startup.py               # both arms, 15 runs per cell
    .venv/bin/python benchmarks/startup.py --runs 30 --json startup.json
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from benchmarks.jsonfile import write_json  # noqa: E402
from armctl.sim.launch import BusHandle, start_bus  # noqa: E402
from benchmarks.armctl_cli import popen_armctl, run_armctl  # noqa: E402
from benchmarks.bus import machine_info  # noqa: E402

GOAL_S = 0.5
TARGET = ("0.2", "0", "0.1")  # [m] reachable by both arms
OTHER = ("0.18", "0.05", "0.14")  # [m] the bus cell's second target
ARMS = ("so101", "koch")


def time_ik(arm: str, config: Path) -> float:
    """Seconds from spawning ``armctl ik`` to its exit (it must succeed)."""
    t0 = time.perf_counter()
    r = run_armctl("ik", "--arm", arm, *TARGET, config=config)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise RuntimeError(f"armctl ik --arm {arm} failed ({r.returncode}): {r.stderr.strip()}")
    return wall


def time_move(arm: str, config: Path) -> float:
    """Seconds of ``armctl move`` (simulation) up to its printed report, less the control loop's own
    duration: the start-up to the first goal plus the time from the loop's end to the report."""
    t0 = time.perf_counter()
    proc = popen_armctl("move", "--arm", arm, *TARGET, "--json", config=config)
    text, report, at = "", None, 0.0
    for line in proc.stdout:
        text += line
        try:
            report, at = json.loads(text), time.perf_counter()
            break
        except json.JSONDecodeError:
            continue
    _, err = proc.communicate(timeout=60)
    if proc.returncode != 0 or report is None:
        raise RuntimeError(f"armctl move --arm {arm} failed ({proc.returncode}): {err.strip()}")
    return at - t0 - float(report["duration"])


class BusMoves:
    """``armctl move --port`` over one ``armctl sim-bus``: seconds from the spawn to the first goal on the
    wire."""

    def __init__(self, bus: BusHandle) -> None:
        self.bus = bus
        self.runs = 0

    def __call__(self, arm: str, config: Path) -> float:
        target = (TARGET, OTHER)[self.runs % 2]
        self.runs += 1
        before = len(self.bus.goals())
        t0 = time.time()  # the goal log's clock (the host's wall clock, shared by the processes)
        r = run_armctl("move", "--arm", arm, *target, "--port", self.bus.port, config=config)
        if r.returncode != 0:
            raise RuntimeError(f"armctl move --arm {arm} --port failed ({r.returncode}): {r.stderr.strip()}")
        goals = self.bus.goals(before)
        if not goals:
            raise RuntimeError(f"armctl move --arm {arm} --port wrote no goal")
        return min(g["wall"] for g in goals) - t0


def cell(fn, arm: str, runs: int, config: Path) -> dict[str, float]:
    fn(arm, config)  # the first run warms the file cache; left out
    xs = sorted(fn(arm, config) for _ in range(runs))
    return {"median_s": statistics.median(xs), "p90_s": xs[min(len(xs) - 1, int(0.9 * len(xs)))],
            "min_s": xs[0], "max_s": xs[-1], "runs": runs}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--runs", type=int, default=15, help="runs per cell after the first (default 15)")
    p.add_argument("--arms", default=",".join(ARMS), help="comma list (default so101,koch)")
    p.add_argument("--json", metavar="FILE", help="also write the results to FILE")
    a = p.parse_args(argv)
    if a.runs < 1:
        p.error("--runs must be at least 1")
    info = machine_info()
    results: dict[str, dict[str, dict[str, float]]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        config = Path(tmp) / "config.toml"
        for arm in a.arms.split(","):
            results[arm] = {"ik": cell(time_ik, arm, a.runs, config), "move": cell(time_move, arm, a.runs, config)}
            with start_bus(arm) as bus:
                results[arm]["move_bus"] = cell(BusMoves(bus), arm, a.runs, config)
    print("armctl start-up benchmark (benchmarks/startup.py)")
    print(f"machine: {info['cpu']}, {info['cores']} cores, load average "
          f"{' / '.join(f'{x:.2f}' for x in info['load_average'])} at the start; Python {info['python']}; "
          f"commit {info['commit']}; {a.runs} runs per cell after a first one left out")
    print()
    print(f"{'arm':6}  {'command':34}  {'median':>8}  {'p90':>8}  {'min':>8}  {'max':>8}  goal <= {GOAL_S} s")
    what = {"ik": f"armctl ik {' '.join(TARGET)} (whole command)",
            "move": "armctl move: report - loop duration",
            "move_bus": "armctl move --port: to first goal"}
    for arm, cells in results.items():
        for key, c in cells.items():
            ok = "met" if c["median_s"] <= GOAL_S else "NOT met"
            print(f"{arm:6}  {what[key]:34}  {c['median_s'] * 1e3:6.0f} ms  {c['p90_s'] * 1e3:6.0f} ms  "
                  f"{c['min_s'] * 1e3:6.0f} ms  {c['max_s'] * 1e3:6.0f} ms  {ok} (median)")
    if a.json:
        write_json(a.json, {"machine": info, "goal_s": GOAL_S, "results": results})
    return 0


if __name__ == "__main__":
    sys.exit(main())
