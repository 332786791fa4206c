"""Many targets at once: ``ik.solve_many`` against ``ik.solve`` called target by target, in one run.

Targets: N configurations drawn uniformly within the joint limits (fixed seed), FK gives the target
(the TRAC-IK protocol of benchmarks/protocol.py); both start from the mid-range seed; a solve counts
when the solution's FK (``Chain.fk``, not the solver's report) is within 1e-5 m (and 1e-5 rad) of the
target. ``solve`` gets TRAC-IK's 5 ms budget per target; ``solve_many`` has no clock (its restarts
bound it). Throughput is targets per second of wall time, the median of ``--repeat`` runs.

Usage (from the repository root)::

    .venv/bin/python benchmarks/ik_many.py                 # so101, koch, and the Menagerie UR5e/Panda if present
    .venv/bin/python benchmarks/ik_many.py --n 20000 --markdown
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402

from benchmarks.jsonfile import write_json  # noqa: E402
from armctl import models  # noqa: E402
from armctl.controller.ik import solve, solve_many  # noqa: E402
from armctl.controller.kinematics import Chain  # noqa: E402
from benchmarks.bus import machine_info  # noqa: E402

TOL = 1e-5
SHARED = {"ur5e": ("ur5e_menagerie.xml", "attachment_site", (0.0, 0.0, 1.0)),
          "panda": ("panda_menagerie.xml", "hand", (0.0, 0.0, 1.0))}  # fmt: skip


def arms() -> dict[str, tuple[Chain, np.ndarray]]:
    import tomllib

    out = {}
    for name in ("so101", "koch"):
        folder = models.arm_dir(name)
        a = tomllib.loads((folder / "arm.toml").read_text())["arm"]
        out[name] = (Chain.from_mjcf(folder / a["mjcf"], a["tip"], a.get("base") or None),
                     np.array(a.get("tool_axis", [0.0, 0.0, 1.0])))  # fmt: skip
    shared = Path(os.environ.get("ARMCTL_SHARED_ARMS", REPO.parent / "shared" / "arms"))
    for name, (file, tip, tool) in SHARED.items():
        if (shared / file).is_file():
            out[name] = (Chain.from_mjcf(shared / file, tip), np.array(tool))
    return out


def reached(chain: Chain, q: np.ndarray, X: np.ndarray, mode: str, tool: np.ndarray) -> bool:
    F = chain.fk(q)
    if np.linalg.norm(F[:3, 3] - X[:3, 3]) > TOL:
        return False
    if mode == "pose":
        return float(np.arccos(np.clip((np.trace(X[:3, :3].T @ F[:3, :3]) - 1) / 2, -1, 1))) <= TOL
    if mode == "axis":
        return float(np.arccos(np.clip((F[:3, :3] @ tool) @ (X[:3, :3] @ tool), -1, 1))) <= TOL
    return True


def cell(chain: Chain, tool: np.ndarray, mode: str, n: int, n_one: int, repeat: int) -> dict:
    X = np.array([chain.fk(q) for q in chain.random(np.random.default_rng(0), n)])
    targets = X if mode == "pose" else X[:, :3, 3]
    axis = X[:, :3, :3] @ tool if mode == "axis" else None
    kw = dict(mode=mode, axis=axis, tool_axis=tool, position_tolerance=TOL, orientation_tolerance=TOL)
    solve_many(chain, targets[:8], **{**kw, "axis": None if axis is None else axis[:8]})  # kernels and table built
    times, r = [], None
    for _ in range(repeat):
        t = time.perf_counter()
        r = solve_many(chain, targets, **kw)
        times.append(time.perf_counter() - t)
    ok_many = np.mean([reached(chain, q, x, mode, tool) for q, x in zip(r.q, X)])
    t = time.perf_counter()
    ok_one = 0
    for i in range(n_one):
        res = solve(chain, targets[i], mode=mode, axis=None if axis is None else axis[i], tool_axis=tool,
                    position_tolerance=TOL, orientation_tolerance=TOL, timeout=0.005)  # fmt: skip
        ok_one += reached(chain, res.q, X[i], mode, tool)
    one_s = time.perf_counter() - t
    many_s = statistics.median(times)
    return {"mode": mode, "n": n, "many_per_s": n / many_s, "many_rate": float(ok_many),
            "one_per_s": n_one / one_s, "one_rate": ok_one / n_one, "ratio": (n / many_s) / (n_one / one_s)}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=10000, help="targets per arm and mode (default 10000)")
    ap.add_argument("--n-one", type=int, default=1000, help="of them, solved one by one with solve (default 1000)")
    ap.add_argument("--repeat", type=int, default=3, help="runs of solve_many per cell; the median is quoted")
    ap.add_argument("--markdown", action="store_true")
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args(argv)
    rows = []
    for name, (chain, tool) in arms().items():
        for mode in ("position", "axis", "pose"):  # targets are FK of sampled q: a 5-joint arm's poses too
            row = {"arm": name, "dof": chain.n, **cell(chain, tool, mode, args.n, min(args.n_one, args.n), args.repeat)}
            rows.append(row)
            print(f"{name} {mode}: solve_many {row['many_per_s']:,.0f}/s at {row['many_rate']:.2%}, solve "
                  f"{row['one_per_s']:,.0f}/s at {row['one_rate']:.2%} ({row['ratio']:.1f}x)", file=sys.stderr)
    if args.markdown:
        print("| arm | DOF | mode | solve_many [targets/s] | solved | solve, 5 ms [targets/s] | solved | ratio |")
        print("| --- | --- | --- | --- | --- | --- | --- | --- |")
        for r in rows:
            print(f"| {r['arm']} | {r['dof']} | {r['mode']} | {r['many_per_s']:,.0f} | {r['many_rate']:.2%} | "
                  f"{r['one_per_s']:,.0f} | {r['one_rate']:.2%} | {r['ratio']:.1f}x |")
    if args.json:
        write_json(args.json, {"machine": machine_info(), "rows": rows})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
