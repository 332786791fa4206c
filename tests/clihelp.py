"""Helpers for the CLI tests: a virtual hand on a limp arm, calibrating by hand, geometry.

Running ``armctl`` as a user does (``run_armctl``, ``popen_armctl``,
``armctl_command``, ``armctl_env``, ``outside``) and ``TipFK`` live in
:mod:`benchmarks.armctl_cli`, which the benchmarks share.

``Hand(bus, arm)`` holds a limp virtual arm the way a person would during
``armctl calibrate``: the bus's own hand (:mod:`sim.hand`) through its
control channel, watched from the physics truth.
"""

from __future__ import annotations

import subprocess
import threading
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from armctl.controller.config import load_arm

REPO = Path(__file__).resolve().parents[1]


def distance_to_segment(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """Distance [m] from point p to the segment a-b."""
    ab = b - a
    t = float(np.clip(np.dot(p - a, ab) / max(float(np.dot(ab, ab)), 1e-12), 0.0, 1.0))
    return float(np.linalg.norm(p - (a + t * ab)))


class Hand(threading.Thread):
    """A person's hand on a limp virtual arm: the bus's own hand (:mod:`sim.hand`, the one ``armctl
    sim-bus --hand`` gives a user) driven over the control channel, holding it at a pose [rad] (arm.toml
    order); this thread only watches the physics.

    ``move_to(q, duration)`` ramps the pose it holds (smoothly, over
    ``duration`` [s]); ``settled(tol)`` tells when the physics is within
    ``tol`` [rad] of it and still. ``low`` / ``high`` record the extremes of
    every joint's physics angle since ``reset_extremes()``. ``stop()`` lets go.
    """

    def __init__(self, bus: object, arm: str) -> None:
        super().__init__(name="test-hand", daemon=True)
        self.bus = bus
        self.config = load_arm(arm)
        self.names = list(self.config.joint_names)
        t = bus.truth()  # type: ignore[attr-defined]
        self.q = np.array(t["q"])
        self.qd = np.zeros(len(self.names))
        self._to = self.q.copy()
        self._end = time.monotonic()
        self.low = self.q.copy()
        self.high = self.q.copy()
        self._halt = threading.Event()
        self.error: BaseException | None = None

    def target(self) -> np.ndarray:
        """The pose the hand holds now [rad]."""
        return np.array(self.bus.request("hand_state")["target"])  # type: ignore[attr-defined]

    def move_to(self, q: Sequence[float], duration: float = 1.0) -> None:
        goal = np.asarray(q, dtype=float).copy()
        self.bus.request("hand_hold", q=goal.tolist(), duration=float(duration))  # type: ignore[attr-defined]
        self._to, self._end = goal, time.monotonic() + duration

    def settled(self, tol: float = 0.003) -> bool:
        done = time.monotonic() >= self._end
        return done and float(np.max(np.abs(self.q - self._to))) < tol and float(np.max(np.abs(self.qd))) < 0.02

    def wait_settled(self, tol: float = 0.003, timeout: float = 8.0) -> None:
        end = time.monotonic() + timeout
        while not self.settled(tol):
            if self.error is not None:
                raise self.error
            if time.monotonic() > end:
                raise TimeoutError(f"the hand did not settle: q {self.q}, holding {self._to}")
            time.sleep(0.01)

    def reset_extremes(self) -> None:
        self.low, self.high = self.q.copy(), self.q.copy()

    def run(self) -> None:
        try:
            while not self._halt.is_set():
                t = self.bus.truth()  # type: ignore[attr-defined]
                self.q, self.qd = np.array(t["q"]), np.array(t["qd"])
                self.low, self.high = np.minimum(self.low, self.q), np.maximum(self.high, self.q)
                time.sleep(0.008)
        except BaseException as e:  # noqa: BLE001 - reported by wait_settled
            self.error = e

    @staticmethod
    def type(bus: object, command: str, timeout: float = 60.0) -> str:
        """Type a hand command where ``armctl sim-bus --hand`` runs (its stdin) as a user does; returns its
        one-line answer ("hand: ..."), which comes once the arm is there."""
        proc = bus.proc  # type: ignore[attr-defined]
        lines: list[str] = bus.lines  # type: ignore[attr-defined]
        n = len(lines)
        proc.stdin.write(command + "\n")
        proc.stdin.flush()
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            replies = [ln for ln in lines[n:] if ln.startswith("hand:")]
            if replies:
                return replies[0]
            time.sleep(0.02)
        raise TimeoutError(f"no answer to the hand command {command!r}; the bus said {lines[n:]}")

    def stop(self) -> None:
        self._halt.set()
        self.join(timeout=2.0)
        try:
            self.bus.request("hand", command="let go")  # type: ignore[attr-defined]
        except (OSError, RuntimeError):
            pass  # the bus is gone already


def calibrate_by_hand(command: Sequence[str], bus: object, *, cwd: Path, env: dict[str, str],
                      timeout: float = 120.0) -> tuple[int, list[str], list[str], str]:
    """Run ``armctl calibrate ...`` as a person does beside ``armctl sim-bus --hand``: at each prompt,
    type what the hand would do into the bus's terminal (README's table: ``zero``, ``JOINT 15``,
    ``sweep``), wait for its answer, then press Enter. Returns (exit code, calibrate's stdout lines,
    the hand's answers, calibrate's stderr)."""
    import queue

    proc = subprocess.Popen(list(command), cwd=str(cwd), env=env, text=True, bufsize=1, stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    assert proc.stdin is not None and proc.stdout is not None and proc.stderr is not None
    lines: queue.Queue[str | None] = queue.Queue()

    def read() -> None:
        for ln in proc.stdout:  # type: ignore[union-attr]
            lines.put(ln.rstrip("\n"))
        lines.put(None)

    threading.Thread(target=read, daemon=True).start()
    seen: list[str] = []
    replies: list[str] = []
    try:
        while (line := lines.get(timeout=timeout)) is not None:
            seen.append(line)
            if "press Enter" not in line:
                continue
            if "Hold it there" in line:
                command_typed = "zero"
            elif line.startswith("Move "):
                command_typed = f"{line.split()[1]} 15"  # 15 degrees in its positive direction, from the zero pose
            elif "both of its ends" in line:
                command_typed = "sweep"
            else:
                raise AssertionError(f"unexpected prompt {line!r}")
            replies.append(Hand.type(bus, command_typed, timeout=timeout))
            proc.stdin.write("\n")
            proc.stdin.flush()
        rc = proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    return rc, seen, replies, proc.stderr.read()
