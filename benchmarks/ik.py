"""IK benchmark: armctl against TRAC-IK, mink, dm_control, ikpy and placo on the same targets.

The TRAC-IK protocol (see benchmarks/protocol.py): N configurations sampled
uniformly within the joint limits with a fixed seed, FK gives the target, every
solver starts from the same seed (``--start``: the mid-range, the model's
``home`` keyframe, or both, each a cell of its own), and a solve counts when
every error component is below 1e-5 (MuJoCo FK of the returned q, the same test
for every solver) within a 5 ms budget. Modes: pose (6-D), position (3-D) and
axis (position + the tool axis' direction).

Arms: the shipped ones (models/), three MuJoCo Menagerie arms when found, and
with ``--random K`` the seeded random serial arms ``random_0`` .. ``random_{K-1}``
(``armctl.models.random_arm``: 5-7 hinges and slides, random axes; tip site
``tip``, tool axis z), written to the run's temporary folder. ``--all`` is the
shipped and Menagerie arms; it takes the random ones only with ``--random``.

Usage::

    python benchmarks/ik.py --arm so101 --n 10000
    python benchmarks/ik.py --all --json results.json
    python benchmarks/ik.py --all --random 10 --start both --n 2000
    python benchmarks/ik.py --mjcf path/to/arm.xml --tip tool_site --axis 0 0 1

Run from the repository root (or anywhere: the script puts the repository
first on ``sys.path``). Peers that are not installed print as "n/a".
"""

from __future__ import annotations

import argparse
import datetime as _dt
import math
import multiprocessing
import os
import platform
import subprocess
import sys
import tempfile
import time
import tomllib
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Sequence

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # run as a script: import this checkout's packages
    sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402

from benchmarks.jsonfile import write_json  # noqa: E402
from benchmarks import peers  # noqa: E402
from benchmarks.protocol import (  # noqa: E402
    BUDGET_S, MODES, STARTS, TOLERANCE, CellResult, Checker, Mode, Problem, Start, TargetSet, make_problem,
    run_cell, sample_targets)

#: External arms: label -> (file in the shared arms folder, tip, tool axis in the tip frame).
MENAGERIE: dict[str, tuple[str, str, tuple[float, float, float]]] = {
    "so101_menagerie": ("so101_menagerie.xml", "gripperframe", (1.0, 0.0, 0.0)),  # x = wrist-roll axis
    "panda_menagerie": ("panda_menagerie.xml", "hand", (0.0, 0.0, 1.0)),
    "ur5e_menagerie": ("ur5e_menagerie.xml", "attachment_site", (0.0, 0.0, 1.0)),
}
#: Solvers whose cells run the full N (up to ``--cell-seconds``); the others stop at ``--peer-seconds``.
FULL_N = ("armctl", "trac_ik")
#: Label of random arm ``k`` (``random_arm(k)``); its tip site and tool axis (in the tip frame).
RANDOM_PREFIX = "random_"
RANDOM_TIP = "tip"
RANDOM_AXIS = (0.0, 0.0, 1.0)


# ---------------------------------------------------------------------------
# arms
# ---------------------------------------------------------------------------

def shared_arms_dir() -> Path | None:
    """Folder of the external arm models: ``$ARMCTL_SHARED_ARMS`` or ``../shared/arms`` beside the checkout."""
    env = os.environ.get("ARMCTL_SHARED_ARMS")
    for cand in ([Path(env)] if env else []) + [REPO.parent / "shared" / "arms"]:
        if cand.is_dir():
            return cand
    return None


def project_arms() -> list[str]:
    """Arms shipped in models/ (empty if the package is missing)."""
    try:
        from armctl import models
    except ImportError:
        return []
    return list(models.available())


def default_axis(label: str) -> tuple[float, float, float]:
    """Tool axis when an arm does not name one: x on the SO-101 (wrist roll), z otherwise."""
    return (1.0, 0.0, 0.0) if "so101" in label else (0.0, 0.0, 1.0)


def project_problem(name: str, modes: tuple[Mode, ...] | None = None,
                    axis: Sequence[float] | None = None) -> Problem:
    """A shipped arm from its arm.toml ([arm] mjcf, tip, base, tool_axis)."""
    from armctl import models

    folder = models.arm_dir(name)
    with open(folder / "arm.toml", "rb") as f:
        arm = tomllib.load(f)["arm"]
    tool = axis if axis is not None else arm.get("tool_axis") or default_axis(name)
    return make_problem(name, folder / arm["mjcf"], arm["tip"], arm.get("base") or None,
                        np.array(tool, dtype=float), modes)


def menagerie_problem(name: str, modes: tuple[Mode, ...] | None = None,
                      axis: Sequence[float] | None = None) -> Problem | None:
    """An external arm, or None when the shared arms folder is absent."""
    folder = shared_arms_dir()
    if folder is None or not (folder / MENAGERIE[name][0]).is_file():
        return None
    file, tip, tool = MENAGERIE[name]
    return make_problem(name, folder / file, tip, None, np.array(axis if axis is not None else tool), modes)


def random_problem(seed: int, workdir: Path, modes: tuple[Mode, ...] | None = None,
                   axis: Sequence[float] | None = None) -> Problem:
    """Random arm ``seed`` (``armctl.models.random_arm``), its MJCF written to ``workdir``."""
    from armctl.models.random_arm import random_arm

    label = f"{RANDOM_PREFIX}{seed}"
    path = workdir / f"{label}.xml"
    path.write_text(random_arm(seed), encoding="utf-8")
    return make_problem(label, path, RANDOM_TIP, None, np.array(axis if axis is not None else RANDOM_AXIS), modes)


# ---------------------------------------------------------------------------
# batch mode
# ---------------------------------------------------------------------------

@dataclass
class BatchResult:
    """Throughput of many targets solved at once (armctl only)."""

    arm: str
    mode: str
    method: str
    targets: int
    solved: int
    seconds: float
    start: str = "mid"

    @property
    def per_second(self) -> float:
        """Solves attempted per second of wall time."""
        return self.targets / self.seconds if self.seconds > 0 else float("nan")


_POOL_STATE: dict[str, Any] = {}


def _pool_solve(indices: Sequence[int]) -> list[np.ndarray | None]:
    """Worker side of the process pool: solve a chunk with the inherited adapter."""
    solver = _POOL_STATE["solver"]
    targets: TargetSet = _POOL_STATE["targets"]
    q0 = _POOL_STATE["q0"]
    out: list[np.ndarray | None] = []
    for i in indices:
        try:
            out.append(solver.solve(targets.targets[i], q0.copy()).q)
        except Exception:
            out.append(None)
    return out


def run_batch(problem: Problem, targets: TargetSet, mode: Mode, workers: int = 2,
              budget_s: float = BUDGET_S, start: Start = "mid") -> BatchResult | None:
    """Solve all targets with armctl's per-target ``solve`` (the cells' adapter, budget included) from the
    ``start`` configuration in a fork-based pool of ``workers`` processes, and measure solves per second.
    Success is judged as in the cells. (The vectorised ``ik.solve_many`` has no per-target time budget:
    benchmarks/ik_many.py measures it beside ``solve``.)
    """
    solver = peers.make_solver("armctl", problem, Path(tempfile.gettempdir()), budget_s)
    if isinstance(solver, peers.Unavailable):
        return None
    solver.prepare(mode)
    checker = Checker(problem)
    q0 = problem.start(start)
    if q0 is None:
        return None
    _POOL_STATE.update(solver=solver, targets=targets, q0=q0)
    n = len(targets.targets)
    chunk = max(1, n // (workers * 8))
    chunks = [list(range(i, min(n, i + chunk))) for i in range(0, n, chunk)]
    ctx = multiprocessing.get_context("fork")
    with ctx.Pool(workers) as pool:
        pool.map(_pool_solve, [[0]] * workers)  # first calls (imports, caches) out of the timing
        t0 = time.perf_counter()
        parts = pool.map(_pool_solve, chunks)
        seconds = time.perf_counter() - t0
    _POOL_STATE.clear()
    qs = [q for part in parts for q in part]
    method = f"process pool x{workers}"
    solved = sum(checker.judge(q, t, mode) == "ok" for q, t in zip(qs, targets.targets))
    return BatchResult(problem.label, mode, method, len(qs), solved, seconds, start)


# ---------------------------------------------------------------------------
# report
# ---------------------------------------------------------------------------

def armctl_attempts() -> str:
    """How armctl's solves run here: "compiled (numba X)" with the extra armctl[fast], else "interpreted"."""
    from armctl.controller import ik

    if ik.compiled_attempts() is None:
        return "interpreted"
    import numba

    return f"compiled (numba {numba.__version__})"


def machine_info() -> dict[str, Any]:
    """CPU, cores, load, Python, library versions, date and the checkout's commit."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        commit = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"], capture_output=True,
                                text=True, timeout=5).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        commit = "unknown"
    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    return {
        "cpu": cpu, "cores": os.cpu_count(), "load_average": load,
        "python": platform.python_version(), "platform": platform.platform(),
        "versions": peers.versions(), "commit": commit, "armctl_attempts": armctl_attempts(),
        "date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
    }


def _num(x: float | None, fmt: str = "{:.3f}") -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else fmt.format(x)


def start_label(problem: Problem, start: Start) -> str:
    """How a table names the start: ``start mid`` or ``start home (q = ...)``."""
    if start == "mid":
        return "start mid (middle of the ranges)"
    q = problem.start(start)
    return f"start {start} (keyframe, q = " + ("none" if q is None else " ".join(f"{v:.4g}" for v in q)) + ")"


def cell_table(problem: Problem, mode: Mode, cells: list[CellResult], n: int, seed: int,
               budget_s: float, tol: float, start: Start = "mid") -> str:
    """Plain-text table of one arm, mode and start."""
    ch = problem.chain
    head = (f"{problem.label} · {mode} · {start_label(problem, start)} · {ch.n} joints, tip {ch.tip_kind} "
            f"{problem.tip}"
            + (f", axis {tuple(float(v) for v in problem.axis_E)}" if mode == "axis" else "")
            + f" · N={n}, seed {seed}, budget {budget_s * 1e3:g} ms, tol {tol:g}")
    rows = [f"{'solver':<11} {'targets':>7} {'solve %':>8} {'mean':>8} {'median':>8} {'p95':>8} {'iters':>6}  notes"]
    for c in cells:
        if c.na:
            rows.append(f"{c.solver:<11} {'n/a':>7} {'':>8} {'':>8} {'':>8} {'':>8} {'':>6}  {c.na}")
            continue
        notes = []
        if c.capped:
            notes.append(f"time cap: {c.attempted} of {c.requested} targets")
        if c.failures:
            notes.append("fail: " + ", ".join(f"{v} {k}" for k, v in sorted(c.failures.items())))
        if c.failure_stops:
            notes.append("solver stopped by: " + ", ".join(f"{k} {v}" for k, v in sorted(c.failure_stops.items())))
        rows.append(f"{c.solver:<11} {c.attempted:>7} {_num(c.rate, '{:.2f}'):>8} {_num(c.mean_ms):>8} "
                    f"{_num(c.median_ms):>8} {_num(c.p95_ms):>8} {_num(c.mean_iterations, '{:.1f}'):>6}  "
                    + "; ".join(notes))
    return head + "\n" + "\n".join(rows) + "\n(times per target in ms, over every attempted target)\n"


def markdown_table(cells: list[CellResult], solvers: Sequence[str]) -> str:
    """One Markdown table of every arm, mode and start: "rate % · mean / median ms" per solver (for
    README's results)."""
    head = "| arm | mode | start | " + " | ".join(solvers) + " |\n| --- | --- | --- |" + " --- |" * len(solvers)
    by = {(c.arm, c.mode, c.start, c.solver): c for c in cells}
    keys = list(dict.fromkeys((c.arm, c.mode, c.start) for c in cells))
    rows = []
    for arm, mode, start in keys:
        parts = []
        for s in solvers:
            c = by.get((arm, mode, start, s))
            if c is None or c.na or not c.attempted:
                parts.append("n/a")
            else:
                cap = f" ({c.attempted})" if c.capped else ""
                parts.append(f"{c.rate:.2f}% · {c.mean_ms:.3f} / {c.median_ms:.3f}{cap}")
        rows.append(f"| {arm} | {mode} | {start} | " + " | ".join(parts) + " |")
    return head + "\n" + "\n".join(rows) + "\n"


#: The goals (issue 15), one source for the numbers the checks and their texts use.
GOAL_RATE = 99.9  # [%] armctl's solve rate, every arm, mode and start
GOAL_TRAC_IK_RATIO = 0.5  # armctl's mean time at most this times TRAC-IK's
GOAL_MINK_SPEEDUP = 10.0  # armctl at least this many times faster than mink, at an equal or better rate
GOAL_MEDIAN_MS = 0.1  # [ms] position and axis medians


def goals(cells: list[CellResult]) -> list[dict[str, Any]]:
    """Check the goals against the measured cells, one row per goal, arm, mode and start.

    Each row: ``goal``, ``arm``, ``mode``, ``start``, ``value`` (text), ``x`` (the measured number in
    the goal's unit), ``worse`` (``"low"`` or ``"high"``: which way ``x`` falls short) and ``met``
    ("yes", or "NO: " and what falls short).
    """
    out: list[dict[str, Any]] = []
    by = {(c.arm, c.mode, c.start, c.solver): c for c in cells if not c.na and c.attempted}
    keys = sorted({(c.arm, c.mode, c.start) for c in cells},
                  key=lambda k: (k[0], MODES.index(k[1]), STARTS.index(k[2])))  # type: ignore[arg-type]

    def why(c: CellResult) -> str:
        text = ", ".join(f"{v} {k}" for k, v in sorted(c.failures.items())) or "-"
        if c.failure_stops:
            text += "; armctl stopped by " + ", ".join(f"{k} in {v}" for k, v in sorted(c.failure_stops.items()))
        return text

    for arm, mode, start in keys:
        a = by.get((arm, mode, start, "armctl"))
        if a is None:
            continue
        row = {"arm": arm, "mode": mode, "start": start}
        met = a.rate >= GOAL_RATE
        out.append(dict(row, goal=f"armctl solve rate >= {GOAL_RATE:g}%", value=f"{a.rate:.2f}% of {a.attempted}",
                        x=a.rate, worse="low",
                        met="yes" if met else f"NO: {a.attempted - a.solved} failed ({why(a)})"))
        t = by.get((arm, mode, start, "trac_ik"))
        if t is not None:
            ratio = a.mean_ms / t.mean_ms if t.mean_ms > 0 else float("inf")
            met = ratio <= GOAL_TRAC_IK_RATIO
            out.append(dict(row, goal=f"armctl mean <= {GOAL_TRAC_IK_RATIO:g}x TRAC-IK's",
                            value=f"{a.mean_ms:.3f} vs {t.mean_ms:.3f} ms = {ratio:.2f}x", x=ratio, worse="high",
                            met="yes" if met else f"NO: armctl {ratio:.2f}x TRAC-IK's mean"))
        k = by.get((arm, mode, start, "mink"))
        if k is not None:
            ratio = k.mean_ms / a.mean_ms if a.mean_ms > 0 else float("inf")
            ok_rate = a.rate >= k.rate
            limits = []
            if ratio < GOAL_MINK_SPEEDUP:
                limits.append(f"only {ratio:.1f}x faster")
            if not ok_rate:
                limits.append(f"solve rate {a.rate:.2f}% < mink's {k.rate:.2f}%")
            out.append(dict(row, goal=f">= {GOAL_MINK_SPEEDUP:g}x faster than mink, rate >= mink's",
                            value=f"{ratio:.1f}x, {a.rate:.2f}% vs {k.rate:.2f}%", x=ratio if ok_rate else 0.0,
                            worse="low", met="yes" if not limits else "NO: " + "; ".join(limits)))
        if mode in ("position", "axis"):
            met = a.median_ms <= GOAL_MEDIAN_MS
            out.append(dict(row, goal=f"{mode} median <= {GOAL_MEDIAN_MS:g} ms", value=f"{a.median_ms:.3f} ms",
                            x=a.median_ms, worse="high",
                            met="yes" if met else f"NO: median {a.median_ms / GOAL_MEDIAN_MS:.2f}x the goal"))
    return out


def goals_table(rows: list[dict[str, Any]]) -> str:
    """Plain-text table of :func:`goals`."""
    lines = [f"{'goal':<42} {'arm':<16} {'mode':<9} {'start':<6} {'value':<30} goal met?"]
    lines += [f"{r['goal']:<42} {r['arm']:<16} {r['mode']:<9} {r['start']:<6} {r['value']:<30} {r['met']}"
              for r in rows]
    return "\n".join(lines) + "\n"


def goals_summary(rows: list[dict[str, Any]], worst: int = 6) -> list[str]:
    """One line per goal: "met" on all its cells, or "NOT met" with how many cells fall short and the
    worst of them (arm/mode/start: value)."""
    out = []
    for goal in dict.fromkeys(r["goal"] for r in rows):
        mine = [r for r in rows if r["goal"] == goal]
        short = [r for r in mine if r["met"] != "yes"]
        xs = [r["x"] for r in mine]
        # four significant digits: a rate of 99.95 % must not print as 100
        span = f"{min(xs):.4g}-{max(xs):.4g}" if xs else "-"
        starts = ", ".join(sorted({r["start"] for r in mine}))
        if not short:
            out.append(f"{goal}: met on all {len(mine)} cells (starts {starts}; range {span})")
            continue
        short.sort(key=lambda r: r["x"], reverse=short[0]["worse"] == "high")  # worst first
        shown = "; ".join(f"{r['arm']}/{r['mode']}/{r['start']} {r['value']}" for r in short[:worst])
        more = f"; and {len(short) - worst} more" if len(short) > worst else ""
        out.append(f"{goal}: NOT met on {len(short)} of {len(mine)} cells (range {span}); "
                   f"worst: {shown}{more}")
    return out


# ---------------------------------------------------------------------------
# main
# ---------------------------------------------------------------------------

def build_parser() -> argparse.ArgumentParser:
    """The command-line interface."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--arm", action="append", default=[],
                   help="arm label (project arm, one of " + ", ".join(MENAGERIE)
                   + f", or {RANDOM_PREFIX}K for random arm K); repeatable")
    p.add_argument("--all", action="store_true",
                   help="every project arm and every external arm found (random arms only with --random)")
    p.add_argument("--random", type=int, default=0, metavar="K",
                   help=f"also the random serial arms {RANDOM_PREFIX}0 .. {RANDOM_PREFIX}K-1 (tip site "
                   f"{RANDOM_TIP!r}, tool axis z)")
    p.add_argument("--start", choices=("mid", "home", "both"), default="mid",
                   help="where every solver starts: the middle of the joint ranges (default), the model's "
                   "home keyframe, or both (a cell each)")
    p.add_argument("--mjcf", type=Path, help="benchmark this MJCF/URDF file (with --tip)")
    p.add_argument("--tip", help="tip site or body of --mjcf")
    p.add_argument("--base", default=None, help="base body of --mjcf (default: world)")
    p.add_argument("--axis", type=float, nargs=3, metavar=("X", "Y", "Z"),
                   help="tool axis in the tip frame for axis mode (default: arm.toml tool_axis, x on SO-101, else z)")
    p.add_argument("--n", type=int, default=10_000, help="targets per arm and mode (default 10000)")
    p.add_argument("--seed", type=int, default=0, help="RNG seed of the sampled configurations")
    p.add_argument("--modes", default=None, help="comma list of pose,position,axis (default: those that make sense)")
    p.add_argument("--solvers", default=",".join(peers.SOLVERS), help="comma list (default: all)")
    p.add_argument("--budget-ms", type=float, default=BUDGET_S * 1e3, help="time budget per target [ms]")
    p.add_argument("--tol", type=float, default=TOLERANCE, help="per-component tolerance [m, rad]")
    p.add_argument("--peer-seconds", type=float, default=6.0,
                   help="wall-time cap per arm/mode for mink, dm_control, ikpy, placo [s] (0 = none)")
    p.add_argument("--cell-seconds", type=float, default=120.0,
                   help="wall-time cap per arm/mode for armctl and TRAC-IK [s] (0 = none)")
    p.add_argument("--no-batch", action="store_true", help="skip the batch-throughput runs")
    p.add_argument("--workers", type=int, default=2, help="processes of the batch pool")
    p.add_argument("--json", type=Path, help="also write every result to this JSON file")
    p.add_argument("--markdown", action="store_true",
                   help="also print one Markdown table of all cells (rate %% · mean / median ms; capped: (targets))")
    return p


def select_problems(args: argparse.Namespace, workdir: Path) -> tuple[list[Problem], list[str]]:
    """Problems named on the command line (random arms written to ``workdir``), and notes on the ones skipped."""
    modes = tuple(m.strip() for m in args.modes.split(",")) if args.modes else None
    if modes is not None:
        bad = [m for m in modes if m not in MODES]
        if bad:
            raise SystemExit(f"unknown mode(s) {', '.join(bad)}; choose from {', '.join(MODES)}")
    if args.random < 0:
        raise SystemExit(f"--random takes a count >= 0, got {args.random}")
    labels = list(args.arm)
    if args.all:
        labels += [a for a in project_arms() + list(MENAGERIE) if a not in labels]
    labels += [a for a in (f"{RANDOM_PREFIX}{k}" for k in range(args.random)) if a not in labels]
    problems, skipped = [], []
    known = project_arms()
    for label in labels:
        number = label[len(RANDOM_PREFIX):]
        if label.startswith(RANDOM_PREFIX) and number.isdigit():
            pr = random_problem(int(number), workdir, modes, args.axis)
        elif label in MENAGERIE:
            pr = menagerie_problem(label, modes, args.axis)
            if pr is None:
                skipped.append(f"{label}: external arm models not found "
                               "(set ARMCTL_SHARED_ARMS or place them in ../shared/arms)")
                continue
        elif label in known:
            pr = project_problem(label, modes, args.axis)
        else:
            raise SystemExit(f"unknown arm {label!r}; known: {', '.join(known + list(MENAGERIE))}, "
                             f"{RANDOM_PREFIX}K")
        problems.append(pr)
    if args.mjcf:
        if not args.tip:
            raise SystemExit("--mjcf needs --tip (site or body name)")
        axis = args.axis if args.axis is not None else default_axis(args.mjcf.stem)
        problems.append(make_problem(args.mjcf.stem, args.mjcf, args.tip, args.base, np.array(axis), modes))
    if not problems and not skipped:
        raise SystemExit("nothing to benchmark: give --arm, --all, --random K or --mjcf/--tip")
    return problems, skipped


def main(argv: Sequence[str] | None = None) -> int:
    """Run the benchmark; prints tables and returns 0."""
    args = build_parser().parse_args(argv)
    names = [s.strip() for s in args.solvers.split(",") if s.strip()]
    unknown = [s for s in names if s not in peers.SOLVERS]
    if unknown:
        raise SystemExit(f"unknown solver(s) {', '.join(unknown)}; choose from {', '.join(peers.SOLVERS)}")
    starts: tuple[Start, ...] = STARTS if args.start == "both" else (args.start,)
    budget = args.budget_ms * 1e-3
    with tempfile.TemporaryDirectory(prefix="armctl-bench-") as tmp:
        problems, skipped = select_problems(args, Path(tmp))
        info = machine_info()
        print(f"machine: {info['cpu']}, {info['cores']} cores, load {info['load_average']}, "
              f"Python {info['python']}, {info['date']}, commit {info['commit']}")
        print("versions: " + ", ".join(f"{k} {v}" for k, v in info["versions"].items()))
        print(f"armctl attempts: {info['armctl_attempts']}")
        print(f"protocol: N={args.n} uniform samples in the joint limits (seed {args.seed}), "
              f"start{'s' if len(starts) > 1 else ''} {' and '.join(starts)} (mid = middle of the ranges, "
              f"home = the model's home keyframe, clipped into the limits), "
              f"success = every error component < {args.tol:g} (MuJoCo FK) within {args.budget_ms:g} ms; "
              f"caps: armctl/TRAC-IK {args.cell_seconds:g} s, other peers {args.peer_seconds:g} s per cell\n")
        for pr in problems:
            for start in starts:
                if pr.no_start(start):
                    note = f"{pr.label}: no {start} cells ({pr.no_start(start)})"
                    skipped.append(note)
        for s in skipped:
            print(f"skipped {s}\n")
        cells: list[CellResult] = []
        batches: list[BatchResult] = []
        t_run = time.perf_counter()
        for pr in problems:
            solvers = [peers.make_solver(nm, pr, Path(tmp), budget, args.tol) for nm in names]
            checker = Checker(pr, args.tol)
            targets = sample_targets(pr, args.n, args.seed)  # the same targets in every mode and start
            for mode in MODES:
                if mode not in pr.modes:
                    if mode in pr.skipped:
                        print(f"{pr.label} · {mode}: n/a ({pr.skipped[mode]})\n")
                    continue
                for start in starts:
                    if pr.no_start(start):
                        continue
                    cells += run_start(pr, solvers, checker, targets, mode, start, args, batches)
    goal_rows = goals(cells)
    if goal_rows:
        print("goals\n" + goals_table(goal_rows))
        print("goals, in short\n" + "\n".join(goals_summary(goal_rows)) + "\n")
    if args.markdown and cells:
        print(markdown_table(cells, names))
    elapsed = time.perf_counter() - t_run
    print(f"total wall time {elapsed:.0f} s")
    if args.json:
        doc = {
            "machine": info,
            "settings": {"n": args.n, "seed": args.seed, "budget_ms": args.budget_ms, "tol": args.tol,
                         "peer_seconds": args.peer_seconds, "cell_seconds": args.cell_seconds,
                         "solvers": names, "random": args.random, "starts": list(starts)},
            "arms": [{"label": p.label, "mjcf": p.mjcf.name, "tip": p.tip, "base": p.base,
                      "joints": list(p.chain.joint_names), "axis": p.axis_E.tolist(), "modes": list(p.modes),
                      "skipped_modes": p.skipped, "home": None if p.home is None else p.home.tolist()}
                     for p in problems],
            "cells": [dict(asdict(c), rate=c.rate) for c in cells],
            "batch": [dict(asdict(b), per_second=b.per_second) for b in batches],
            "goals": goal_rows,
            "goals_summary": goals_summary(goal_rows),
            "skipped": skipped,
            "wall_seconds": elapsed,
        }
        write_json(args.json, doc)
        print(f"wrote {args.json}")
    return 0


def run_start(pr: Problem, solvers: list[Any], checker: Checker, targets: TargetSet, mode: Mode, start: Start,
              args: argparse.Namespace, batches: list[BatchResult]) -> list[CellResult]:
    """Every solver on one arm, mode and start (and the batch run): prints the cell table, returns the cells."""
    budget = args.budget_ms * 1e-3
    cells = []
    for s in solvers:
        cap = args.cell_seconds if s.name in FULL_N else args.peer_seconds
        cells.append(run_cell(s, checker, targets, mode, budget_s=budget, max_seconds=cap or None, start=start))
    print(cell_table(pr, mode, cells, args.n, args.seed, budget, args.tol, start), flush=True)
    if not args.no_batch and any(s.name == "armctl" for s in solvers):
        b = run_batch(pr, targets, mode, args.workers, budget, start)
        if b is not None:
            batches.append(b)
            serial = next((1e3 / c.mean_ms for c in cells if c.solver == "armctl" and c.attempted), float("nan"))
            print(f"batch ({b.method}, start {start}): {b.targets} targets in {b.seconds:.2f} s = "
                  f"{b.per_second:,.0f} solves/s (one at a time above: {serial:,.0f}/s), "
                  f"{100.0 * b.solved / b.targets:.2f}% solved\n", flush=True)
    return cells


if __name__ == "__main__":
    raise SystemExit(main())
