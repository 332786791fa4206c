"""Follow benchmark: ``armctl follow`` over ``armctl sim-bus``, judged on the wire and the physics.

For each arm (so101: Feetech STS3215; koch: Dynamixel), one ``armctl sim-bus`` and one ``armctl
follow --port PTY --arm ARM --json`` (the console script, run as benchmarks/armctl_cli.py ``popen_armctl``
runs it) fed on its stdin as a camera pipeline would:

- **latency**: with the arm at rest, one target line 2 cm from where it holds; the time from
  writing the line to the first Goal Position on the wire that differs from the goals held (the
  bus's own log, ``goals()``: its ``wall`` clock, the same host clock as this script's) [ms],
  median / p95 / max over ``--n`` lines, alternating between two targets;
- **tracking**: a circle (radius ``--radius``, one turn in ``--turn`` s, in the y-z plane in front
  of the arm) streamed at ``--hz`` lines a second for ``--turns`` turns; the physics tip (the
  bus's joint angles through FK, polled every 10 ms over its control channel) against the target
  most recently written (the lag included) and against the circle (the path alone) [mm], median /
  p95, the first half turn left out (the arm getting onto the circle).

With ``--in-process`` the circle is streamed from Python instead (``Session.stream`` on the
in-process simulation, ``connect(ARM, port=None)``): no wire, no second process, the tip from the
simulation's physics each time the generator yields; no latency then (there is no wire).

Usage (from the repository root, with the install README describes)::

    .venv/bin/python benchmarks/follow.py                  # both arms, 20 lines, a 30 Hz circle
    .venv/bin/python benchmarks/follow.py --arms so101 --n 50 --hz 60 --json follow.json
    .venv/bin/python benchmarks/follow.py --in-process

The numbers depend on the machine and its other load; never asserted in CI.
"""

from __future__ import annotations

import argparse
import json
import math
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
from benchmarks.armctl_cli import TipFK, popen_armctl  # noqa: E402
from armctl.sim.launch import BusHandle, start_bus  # noqa: E402

# where each arm follows: the latency's two targets sit +-1 cm in y about the centre, the circle around it [m]
CENTRE = {"so101": (0.2, 0.0, 0.15), "koch": (0.13, 0.0, 0.08)}


def _line(p: np.ndarray) -> str:
    return json.dumps({"xyz": [round(float(v), 5) for v in p]}) + "\n"


def _still(bus: BusHandle, timeout: float = 10.0) -> None:
    end = time.monotonic() + timeout
    since = None
    while time.monotonic() < end:
        if np.max(np.abs(bus.truth()["qd"])) < 0.01:
            since = since or time.monotonic()
            if time.monotonic() - since > 0.3:
                return
        else:
            since = None
        time.sleep(0.02)
    raise TimeoutError("the arm did not come to rest")


def stats(values: Any) -> dict[str, float]:
    """Median, p95, max and mean of ``values`` and their count (NaN where there are none)."""
    a = np.asarray(values, dtype=float)
    if not a.size:
        return {"median": math.nan, "p95": math.nan, "max": math.nan, "mean": math.nan, "n": 0}
    return {"median": float(np.median(a)), "p95": float(np.percentile(a, 95)), "max": float(np.max(a)),
            "mean": float(np.mean(a)), "n": int(a.size)}


def latency(bus: BusHandle, send: Any, centre: np.ndarray, n: int, out: list[float]) -> None:
    """[ms] from writing a line to the first goal on the wire that moves, n times, onto ``out``."""
    for k in range(n):
        _still(bus)
        held = bus.request("goals", since=2**62)["next"]  # the count so far, without the log
        target = centre + np.array([0.0, 0.01 if k % 2 == 0 else -0.01, 0.0])
        sent = time.time()
        send(_line(target))
        last: dict[int, int] = {}
        found = None
        end = time.monotonic() + 5.0
        since = max(0, held - 64)  # a few ticks of the goals held, to compare with
        while found is None and time.monotonic() < end:
            res = bus.request("goals", since=since)
            for g in res["goals"]:
                j = g["joint"]
                if g["wall"] >= sent and j in last and g["raw"] != last[j]:
                    found = g["wall"]
                    break
                last[j] = g["raw"]
            since = res["next"]
            time.sleep(0.02)  # the log has the times; polling faster only takes the bus's time
        if found is None:
            raise TimeoutError("no goal moved within 5 s of a target line")
        out.append((found - sent) * 1000.0)


def tracking(bus: BusHandle, send: Any, fk: TipFK, centre: np.ndarray, samples: list[tuple[float, np.ndarray, np.ndarray]],
             *, radius: float, turn: float, hz: float, turns: float) -> float:
    """Stream the circle; onto ``samples``: (monotonic [s], physics tip, the last target written) [m].
    Returns the monotonic time [s] the circle started."""
    def point(t: float) -> np.ndarray:
        a = 2 * math.pi * t / turn
        return centre + radius * np.array([0.0, math.sin(a), math.cos(a) - 1.0])  # starts at the centre's top

    send(_line(point(0.0)))
    _still(bus)
    last = {"p": point(0.0)}
    stop = threading.Event()

    def watch() -> None:
        while not stop.is_set():
            tip = fk(bus.truth()["q"])
            samples.append((time.monotonic(), tip, last["p"].copy()))
            time.sleep(0.01)  # ~60 samples a second: faster polls take the bus's time from the servos' replies

    watcher = threading.Thread(target=watch, daemon=True)
    t0 = time.monotonic()
    watcher.start()
    k = 0
    try:
        while (t := k / hz) < turns * turn:
            wait = t0 + t - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            p = point(t)
            send(_line(p))
            last["p"] = p
            k += 1
    finally:
        stop.set()
        watcher.join()
    return t0


def tracking_errors(samples: list[tuple[float, np.ndarray, np.ndarray]], t0: float, centre: np.ndarray, *,
                    radius: float, turn: float) -> tuple[list[float], list[float]]:
    """[mm] the tip from the last target written, and from the circle, past the first half turn."""
    to_target, to_path = [], []
    mid = centre + np.array([0.0, 0.0, -radius])  # the circle's middle; its plane is x = centre's
    for when, tip, target in samples:
        if when - t0 < 0.5 * turn:
            continue
        to_target.append(float(np.linalg.norm(tip - target)) * 1000.0)
        d = tip - mid
        to_path.append(math.hypot(d[0], math.hypot(d[1], d[2]) - radius) * 1000.0)
    return to_target, to_path


def run_in_process(arm: str, args: argparse.Namespace) -> dict[str, Any]:
    """The circle through ``Session.stream`` on the in-process simulation."""
    from armctl.controller import connect

    fk = TipFK(arm)
    centre = np.array(CENTRE[arm])
    samples: list[tuple[float, np.ndarray, np.ndarray]] = []
    radius, turn = args.radius, args.turn

    def point(t: float) -> np.ndarray:
        a = 2 * math.pi * t / turn
        return centre + radius * np.array([0.0, math.sin(a), math.cos(a) - 1.0])

    with tempfile.TemporaryDirectory() as tmp:
        config = Path(tmp) / "c.toml"
        config.touch()
        with connect(arm, port=None, config=config) as session:
            session.servo_to(centre)
            world = session.bus.world  # type: ignore[attr-defined]  # the simulation's physics

            def circle() -> Any:
                t0 = time.monotonic()
                k = 0
                last = centre
                while (t := k / args.hz) < args.turns * turn:
                    wait = t0 + t - time.monotonic()
                    if wait > 0:
                        time.sleep(wait)
                    samples.append((time.monotonic(), fk(np.asarray(world.snapshot().q)), last))
                    last = point(t)
                    yield last.tolist()
                    k += 1

            t_start = time.monotonic()
            result = session.stream(circle())
    to_target, to_path = tracking_errors(samples, t_start, centre, radius=radius, turn=turn)
    return {"arm": arm, "exit_code": 0, "error": None, "overruns": result.overruns, "cycles": result.cycles,
            "latency_ms": stats([]), "tracking_to_target_mm": stats(to_target), "tracking_to_circle_mm": stats(to_path)}


def run_arm(arm: str, args: argparse.Namespace) -> dict[str, Any]:
    fk = TipFK(arm)
    centre = np.array(CENTRE[arm])
    with tempfile.TemporaryDirectory() as tmp, start_bus(arm) as bus:
        proc = popen_armctl("follow", "--port", bus.port, "--arm", arm, "--json", config=Path(tmp) / "c.toml")
        assert proc.stdin is not None and proc.stdout is not None

        def send(text: str) -> None:
            try:
                proc.stdin.write(text)  # type: ignore[union-attr]
                proc.stdin.flush()  # type: ignore[union-attr]
            except BrokenPipeError:
                proc.wait(timeout=10)
                raise RuntimeError(f"armctl follow exited {proc.returncode}: {proc.stdout.read().strip()} "  # type: ignore[union-attr]
                                   f"{proc.stderr.read().strip()}") from None  # type: ignore[union-attr]

        lat: list[float] = []
        samples: list[tuple[float, np.ndarray, np.ndarray]] = []
        t0, error, report = math.inf, None, {}
        try:
            send(_line(centre))
            end = time.monotonic() + 60.0
            while not bus.request("goals", since=2**62)["next"]:  # armctl starts (imports, the bus handshake)
                if proc.poll() is not None or time.monotonic() > end:
                    raise RuntimeError(f"armctl follow did not start: {proc.stdout.read()} {proc.stderr.read()}")
                time.sleep(0.2)
            latency(bus, send, centre, args.n, lat)
            t0 = tracking(bus, send, fk, centre, samples, radius=args.radius, turn=args.turn, hz=args.hz,
                          turns=args.turns)
            proc.stdin.close()
            proc.wait(timeout=60)
            report = json.loads(proc.stdout.read().strip().splitlines()[-1])
        except RuntimeError as e:  # armctl ended early (a bus time-out on a loaded host): what was measured stands
            error = str(e)
        finally:
            if proc.poll() is None:
                proc.kill()
    to_target, to_path = tracking_errors(samples, t0, centre, radius=args.radius, turn=args.turn)
    return {"arm": arm, "exit_code": proc.returncode, "error": error, "overruns": report.get("overruns"),
            "cycles": report.get("cycles"), "latency_ms": stats(lat), "tracking_to_target_mm": stats(to_target),
            "tracking_to_circle_mm": stats(to_path)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--arms", nargs="+", default=["so101", "koch"])
    ap.add_argument("--n", type=int, default=20, help="target lines for the latency (default 20)")
    ap.add_argument("--hz", type=float, default=30.0, help="the circle's lines a second (default 30)")
    ap.add_argument("--radius", type=float, default=0.03, help="the circle's radius [m] (default 0.03)")
    ap.add_argument("--turn", type=float, default=4.0, help="seconds a turn (default 4)")
    ap.add_argument("--turns", type=float, default=2.0, help="turns (default 2)")
    ap.add_argument("--in-process", action="store_true", help="the circle from Python on the in-process simulation")
    ap.add_argument("--json", metavar="FILE", help="also write the results here")
    args = ap.parse_args(argv)
    results = [(run_in_process if args.in_process else run_arm)(arm, args) for arm in args.arms]
    print("| arm | exit | latency median / p95 / max [ms] | to the target median / p95 [mm] | to the circle median / p95 [mm] "
          "| overruns / cycles | samples |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for r in results:
        lat, tt, tp = r["latency_ms"], r["tracking_to_target_mm"], r["tracking_to_circle_mm"]
        print(f"| {r['arm']} | {r['exit_code']} | {lat['median']:.1f} / {lat['p95']:.1f} / {lat['max']:.1f} | "
              f"{tt['median']:.1f} / {tt['p95']:.1f} | {tp['median']:.2f} / {tp['p95']:.2f} | {r['overruns']} / {r['cycles']} |"
              f" n = {lat['n']} lines, {tt['n']} tip samples")
    for r in results:
        if r["error"]:
            print(f"{r['arm']}: {r['error']}")
    if args.json:
        write_json(args.json, results)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
