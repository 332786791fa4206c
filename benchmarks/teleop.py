"""Teleop benchmark: ``armctl teleop`` over two ``armctl sim-bus``, the follower judged on both buses' physics.

For each pairing (``koch-so101``: a Koch leader drives an SO-101 follower by the leader's tip through
the follower's IK; ``so101-so101``: the same model, joint mirroring), one ``armctl sim-bus`` per arm,
the follower taken home (``armctl go home``), then ``armctl teleop --leader LP --leader-arm A --port FP
--arm B --duration S --json`` (the console script, run as benchmarks/armctl_cli.py ``popen_armctl``
runs it). The leader bus's hand (``hand_hold`` on its control channel, as tests/test_teleop.py holds
it) moves the limp leader's tip round a circle (radius ``--radius``, one turn in ``--period`` s, in the
y-z plane in front of both bases, both arms reach it): a short ``hand_hold`` to the next point of the
circle ``--hand-hz`` times a second, the joints from the leader's IK. Both buses' physics joint angles
are polled every ``--poll-ms`` (10 ms; ``truth()``), each tip by FK in its own base frame:

- **tip distance**: the follower's tip from the leader's at the same instant [mm], median / p95 / max
  while the leader moves, the first half turn left out (the follower getting onto the circle);
- **lag**: the time shift [ms] (0..500 ms in 5 ms steps) that minimises the mean distance between the
  follower's tip and the leader's tip that much earlier, and the distance left at that shift (mean /
  p95 [mm]): the path error without the lag;
- **held still**: with the leader held at the circle's last point, the distance after ``--hold`` s
  [mm], median / max over 1 s (tests/test_teleop.py's goal is under 5 mm);
- teleop's exit code and its ``--json`` report: the median reading-to-goal lag inside armctl, the
  leader readings and the loop's overruns.

A teleop that ends early (exit 3: on a loaded host, a bus time-out) leaves what was measured before
it, less its last second (the follower's stop after the fault).

Usage (from the repository root, with the install README describes)::

    .venv/bin/python benchmarks/teleop.py                      # both pairings, 8 s of circle each
    .venv/bin/python benchmarks/teleop.py --pairs koch-so101 --radius 0.02 --period 3 --json teleop.json

The numbers depend on the machine and its other load; never asserted in CI.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # run as a script: this checkout's benchmarks package
    sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402

from benchmarks.jsonfile import write_json  # noqa: E402
from benchmarks.armctl_cli import TipFK, popen_armctl, run_armctl  # noqa: E402
from benchmarks.bus import machine_info  # noqa: E402
from benchmarks.follow import stats  # noqa: E402
from armctl.controller.arm import Arm  # noqa: E402
from armctl.controller.target import Target  # noqa: E402
from armctl.sim.launch import BusHandle, start_bus  # noqa: E402

PAIRS = {"koch-so101": ("koch", "so101"), "so101-so101": ("so101", "so101")}
# the circle's centre in each base frame [m]: inside both arms' reach (tests/test_teleop.py's LEADER_TIPS are near)
CENTRE = (0.19, 0.0, 0.11)
SHIFTS_MS = np.arange(0.0, 501.0, 5.0)
WINDOW = 1.0  # [s] the held-still distance's window
STOPPING = 1.0  # [s] before an early exit of teleop left out: the follower's stop after a fault, not teleop


def circle_poses(arm_name: str, *, radius: float, period: float, hand_hz: float) -> np.ndarray:
    """The leader's joints (arm.toml order [rad]) at each hand tick of one turn, shape (n, joints): IK
    of the tip alone, warm-started round the circle from home, the gripper as at home."""
    arm = Arm.load(arm_name)
    home = arm.config.keyframe("home")
    seed, poses, n = arm.chain_q(home), [], max(8, round(period * hand_hz))
    for k in range(n):
        a = 2 * math.pi * k / n
        p = np.array(CENTRE) + radius * np.array([0.0, math.sin(a), math.cos(a)])  # starts at the top
        result, _ = arm.solve(Target(p), seed, warm=k > 0)
        if not result.success:
            raise ValueError(f"{arm_name} cannot reach {p.round(4).tolist()} m: a smaller --radius")
        seed = result.q
        poses.append(arm.bus_q(result.q, home))
    return np.array(poses)


class Poller:
    """Both buses' truth every ``interval`` s in a thread: (monotonic time [s], tip [m]) rows for each arm, the
    time the middle of its request."""

    def __init__(self, leader: BusHandle, follower: BusHandle, fk_leader: TipFK, fk_follower: TipFK,
                 interval: float) -> None:
        self.interval = interval
        self.buses = ((leader, fk_leader), (follower, fk_follower))
        self.rows: tuple[list[tuple[float, np.ndarray]], list[tuple[float, np.ndarray]]] = ([], [])
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        next_at = time.monotonic()
        while not self.stop.is_set():
            for (bus, fk), rows in zip(self.buses, self.rows):
                before = time.monotonic()
                q = bus.truth()["q"]
                rows.append((0.5 * (before + time.monotonic()), fk(q)))
            next_at = max(next_at + self.interval, time.monotonic() - self.interval)
            time.sleep(max(0.0, next_at - time.monotonic()))

    def between(self, which: int, t0: float, t1: float) -> tuple[np.ndarray, np.ndarray]:
        """One arm's rows in [t0, t1): times [s], shape (n,), and tips [m], shape (n, 3)."""
        rows = [r for r in self.rows[which] if t0 <= r[0] < t1]
        return np.array([r[0] for r in rows]), np.array([r[1] for r in rows]).reshape(-1, 3)


def distances(t_l: np.ndarray, p_l: np.ndarray, t_f: np.ndarray, p_f: np.ndarray) -> np.ndarray:
    """[mm] each follower tip ``p_f`` (at times ``t_f``) from the leader's at the same instant (interpolated)."""
    if len(t_l) < 2 or not len(t_f):
        return np.zeros(0)
    lead = np.stack([np.interp(t_f, t_l, p_l[:, i]) for i in range(3)], axis=1)
    return np.linalg.norm(p_f - lead, axis=1) * 1000.0


def to_circle(p: np.ndarray, radius: float) -> np.ndarray:
    """[mm] tips ``p`` (shape (n, 3) [m]) from the circle: how closely the hand takes the leader round it."""
    d = p - np.array(CENTRE)
    return np.hypot(d[:, 0], np.hypot(d[:, 1], d[:, 2]) - radius) * 1000.0


def lag_fit(t_l: np.ndarray, p_l: np.ndarray, t_f: np.ndarray, p_f: np.ndarray) -> dict[str, float]:
    """The shift [ms] minimising the mean distance of the follower's tip from the leader's that much
    earlier (linear interpolation of the leader's), and that distance's mean / p95 [mm]."""
    best: tuple[float, float, np.ndarray] | None = None
    for s in SHIFTS_MS if len(t_l) > 1 else ():
        t = t_f - s / 1000.0
        inside = (t >= t_l[0]) & (t <= t_l[-1])
        if inside.sum() < 10:
            continue
        lead = np.stack([np.interp(t[inside], t_l, p_l[:, i]) for i in range(3)], axis=1)
        d = np.linalg.norm(p_f[inside] - lead, axis=1) * 1000.0
        if best is None or d.mean() < best[1]:
            best = (float(s), float(d.mean()), d)
    if best is None:
        return {"lag_ms": math.nan, "mean": math.nan, "p95": math.nan}
    return {"lag_ms": best[0], "mean": best[1], "p95": float(np.percentile(best[2], 95))}


def run_pair(pair: str, args: argparse.Namespace, log: Any) -> dict[str, Any]:
    leader_arm, follower_arm = PAIRS[pair]
    poses = circle_poses(leader_arm, radius=args.radius, period=args.period, hand_hz=args.hand_hz)
    fk_leader, fk_follower = TipFK(leader_arm), TipFK(follower_arm)
    tick = 1.0 / args.hand_hz
    teleop_s = args.settle + args.duration + args.hold + WINDOW + 2.0  # the margin: the last polls, then the stop
    error, report = None, {}
    result: dict[str, Any] = {"pair": pair, "leader": leader_arm, "follower": follower_arm,
                              "mirrored": leader_arm == follower_arm}
    with tempfile.TemporaryDirectory() as tmp, start_bus(leader_arm, keyframe="home") as leader, \
            start_bus(follower_arm, keyframe="home") as follower:
        cfg = Path(tmp) / "c.toml"
        leader.request("hand_hold", q=poses[0].tolist(), duration=1.5)
        r = run_armctl("go", "home", "--port", follower.port, "--arm", follower_arm, config=cfg)
        if r.returncode != 0:
            return {**result, "exit_code": None, "error": f"armctl go home exited {r.returncode}: {r.stderr.strip()}"}
        written = follower.request("goals", since=2**62)["next"]
        proc = popen_armctl("teleop", "--leader", leader.port, "--leader-arm", leader_arm, "--port", follower.port,
                            "--arm", follower_arm, "--duration", f"{teleop_s:g}", "--json", config=cfg)
        poller = Poller(leader, follower, fk_leader, fk_follower, args.poll_ms / 1000.0)
        t_move = t_end = t_still = t_exit = math.inf

        def wait(seconds: float, where: str) -> None:  # sleep, watching for teleop's early end
            nonlocal t_exit
            end = time.monotonic() + seconds
            while True:
                if proc.poll() is not None:
                    t_exit = time.monotonic()
                    raise RuntimeError(f"armctl teleop exited {proc.returncode} {where}")
                if (left := end - time.monotonic()) <= 0:
                    return
                time.sleep(min(0.05, left))

        try:
            end = time.monotonic() + 60.0
            while follower.request("goals", since=2**62)["next"] <= written:  # armctl starts: imports, handshakes
                if proc.poll() is not None or time.monotonic() > end:
                    raise RuntimeError(f"armctl teleop did not start: {proc.communicate()}")
                time.sleep(0.1)
            log(f"{pair}: teleop started; {args.settle:g} s to settle, then {args.duration:g} s of circle")
            poller.thread.start()
            wait(args.settle, "while the follower settled")
            t_move = time.monotonic()
            k = 0
            while (t := k * tick) < args.duration:
                wait(t_move + t - time.monotonic(), f"{t:.1f} s into the circle")
                k += 1
                leader.request("hand_hold", q=poses[k % len(poses)].tolist(), duration=tick)
            t_end = time.monotonic()
            log(f"{pair}: leader held still for {args.hold:g} + {WINDOW:g} s")
            wait(args.hold, "while the leader rested")
            t_still = time.monotonic()
            wait(WINDOW, "in the held-still window")
        except RuntimeError as e:  # armctl ended early (a bus time-out on a loaded host): what was measured stands
            error = str(e)
        except BaseException:  # Ctrl-C: no waiting for the report
            proc.kill()
            raise
        finally:
            poller.stop.set()
            if poller.thread.is_alive():
                poller.thread.join()
            try:
                out, err = proc.communicate(timeout=teleop_s + 30.0)
                report = json.loads(out.strip().splitlines()[-1]) if out.strip() else {}
                if proc.returncode != 0:
                    error = (f"{error or f'armctl teleop exited {proc.returncode}'}: "
                             f"{report.get('error') or err.strip()[-500:]}")
            except (subprocess.TimeoutExpired, json.JSONDecodeError, IndexError) as e:
                error = error or f"armctl teleop's report: {e!r}"
            if proc.poll() is None:
                proc.kill()
    start, stop = t_move + 0.5 * args.period, min(t_end, t_exit - STOPPING)
    t_l, p_l = poller.between(0, t_move - 1.0, t_still + WINDOW)
    t_f, p_f = poller.between(1, start, stop)
    t_s, p_s = poller.between(1, t_still, min(t_still + WINDOW, t_exit - STOPPING))
    result.update(
        exit_code=proc.returncode, error=error, mirrored=report.get("mirrored", result["mirrored"]),
        tip_distance_mm=stats(distances(t_l, p_l, t_f, p_f)),
        lag=lag_fit(t_l, p_l, t_f, p_f),
        held_still_mm=stats(distances(t_l, p_l, t_s, p_s)),
        leader_to_circle_mm=stats(to_circle(poller.between(0, start, stop)[1], args.radius)),
        polls_per_s=len(t_f) / (stop - start) if math.isfinite(stop) and stop > start else math.nan,
        teleop={k: report.get(k) for k in ("readings", "followed", "held", "lag_median", "overruns", "retries",
                                           "duration", "tip_distance")})
    return result


def _table(results: list[dict[str, Any]]) -> None:
    print("| leader -> follower | exit | tip distance median / p95 / max [mm] | lag [ms] | at the lag mean / p95 [mm] "
          "| held still median / max [mm] | teleop's lag median [ms] | leader readings / loop overruns | polls/s |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for r in results:
        if "tip_distance_mm" not in r:
            print(f"| {r['leader']} -> {r['follower']} | — | not run: {r['error']} |")
            continue
        d, lag, h, t = r["tip_distance_mm"], r["lag"], r["held_still_mm"], r["teleop"]
        teleop_lag = t["lag_median"] * 1000.0 if isinstance(t["lag_median"], float) else None
        how = "mirrored" if r["mirrored"] else "by the tip"
        print(f"| {r['leader']} -> {r['follower']} ({how}) | {r['exit_code']} | {_f(d['median'])} / {_f(d['p95'])} / "
              f"{_f(d['max'])} | {_f(lag['lag_ms'], '.0f')} | {_f(lag['mean'])} / {_f(lag['p95'])} | "
              f"{_f(h['median'])} / {_f(h['max'])} | {_f(teleop_lag)} | {t['readings']} / {t['overruns']} | "
              f"{_f(r['polls_per_s'], '.0f')} |")


def _f(x: Any, fmt: str = ".1f") -> str:
    return "—" if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, fmt)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", nargs="+", choices=sorted(PAIRS), default=list(PAIRS))
    ap.add_argument("--duration", type=float, default=8.0, help="seconds the leader moves round the circle (default 8)")
    ap.add_argument("--radius", type=float, default=0.03, help="the circle's radius [m] (default 0.03)")
    ap.add_argument("--period", type=float, default=4.0, help="seconds a turn (default 4)")
    ap.add_argument("--hand-hz", type=float, default=50.0, help="the hand's hand_hold requests a second (default 50)")
    ap.add_argument("--poll-ms", type=float, default=10.0, help="[ms] between polls of both buses' truth (default 10)")
    ap.add_argument("--settle", type=float, default=3.0, help="seconds from teleop's start to the circle's (default 3)")
    ap.add_argument("--hold", type=float, default=2.0,
                    help="seconds the leader rests before the held-still window (default 2)")
    ap.add_argument("--json", metavar="FILE", help="also write the results here")
    ap.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    args = ap.parse_args(argv)
    positive = (args.duration, args.radius, args.period, args.hand_hz, args.poll_ms)
    if not all(x > 0 for x in positive) or not (args.settle >= 0 and args.hold >= 0):
        ap.error("--duration, --radius, --period, --hand-hz, --poll-ms must be positive; --settle, --hold not negative")
    machine = machine_info()
    load = tuple(round(x, 2) for x in machine["load_average"])
    print(f"machine: {machine['cpu']}, {machine['cores']} cores, load {load} at the start, Python {machine['python']}, "
          f"{machine['date']}, commit {machine['commit']}", flush=True)
    speed = 2 * math.pi * args.radius / args.period * 1000.0
    print(f"protocol: a circle of radius {args.radius * 1000:g} mm about {CENTRE} m, {args.period:g} s a turn "
          f"({speed:.0f} mm/s), {args.duration:g} s of it after {args.settle:g} s to settle; hand_hold at "
          f"{args.hand_hz:g} Hz; both buses' truth every {args.poll_ms:g} ms; then held still {args.hold:g} s",
          flush=True)

    def log(s: str) -> None:
        if not args.quiet:
            print(f"  .. {s}", file=sys.stderr, flush=True)

    try:
        results = [run_pair(p, args, log) for p in args.pairs]
    except ValueError as e:  # a circle out of the leader's reach
        print(f"teleop benchmark: {e}", file=sys.stderr)
        return 2
    machine["load_average_end"] = list(os.getloadavg())
    print(f"load at the end {tuple(round(x, 2) for x in machine['load_average_end'])}\n")
    _table(results)
    for r in results:
        if "leader_to_circle_mm" in r:
            c = r["leader_to_circle_mm"]
            print(f"{r['pair']}: the leader's tip from the circle median / p95 {_f(c['median'])} / {_f(c['p95'])} mm")
        if r["error"]:
            print(f"{r['pair']}: {r['error']}")
    if args.json:
        doc = {"machine": machine, "args": vars(args), "results": results}
        write_json(args.json, doc)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
