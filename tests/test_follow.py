"""Streaming targets (issue 13, section 6): ``armctl follow`` reading one JSON target a line on stdin,
run as a user runs it (the console script) in the default simulation and over ``armctl sim-bus`` for
both arms (SO-101: Feetech STS3215; Koch: Dynamixel), judged from the bus's physics (joint angles
through the arm's forward kinematics) and from the goals on the wire; and ``Session.stream`` /
``servo_to`` from Python on the same bus.

- the last target is where the tip ends (within 1 mm, physics), exit 0;
- a target out of reach in the middle is held at the closest reachable point and reported (stderr,
  --json), and the next reachable one is followed;
- no joint's goal on the wire ever steps further than its velocity limit allows in the time
  between two goals;
- a line that is not a target: one line naming it, exit 2, the arm stopped and holding.
"""

from __future__ import annotations

import json
import math
import queue
import re
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from benchmarks.armctl_cli import TipFK, popen_armctl, run_armctl
from armctl.controller import connect
from armctl.controller.config import load_arm
from armctl.controller.userconfig import RATE_HZ_DEFAULT
from armctl.drivers.tables import servo_model
from armctl.controller.loop_cycle import STALL_STEPS
from armctl.sim.launch import BusHandle, start_bus

# two reachable targets a few cm apart, and one out of reach (straight up, beyond the arm's length) [m]
TARGETS = {
    "so101": ((0.2, 0.0, 0.15), (0.2, 0.05, 0.15), (0.22, -0.03, 0.12)),
    "koch": ((0.13, 0.0, 0.07), (0.13, 0.03, 0.07), (0.15, -0.02, 0.09)),
}
UNREACHABLE = {"so101": (0.1, 0.0, 0.9), "koch": (0.1, 0.0, 0.7)}


def line(xyz: tuple[float, float, float]) -> str:
    return json.dumps({"xyz": list(xyz)}) + "\n"


def one_json_object(stdout: str) -> dict:
    lines = [ln for ln in stdout.splitlines() if ln.strip()]
    assert len(lines) == 1, f"expected one JSON object on one line, got {lines!r}"
    return json.loads(lines[0])


def assert_no_goal_jumps(bus: BusHandle, arm: str) -> int:
    """No joint's goal on the wire ever jumps: consecutive goals differ by at most its velocity limit times
    ``loop_cycle.STALL_STEPS`` control periods (the most the loop's plan clock advances in one tick: a late tick
    commands where the arm should be by then), and over any 0.2 s its goals move at most the velocity limit
    times that time (plus a period: the bus stamps a goal when it reads it, and reads a late write and an
    on-time one in the same millisecond); each plus the rounding to whole encoder ticks. A jump onto a goal
    tens of degrees away fails both. Returns how many goals were checked."""
    config = load_arm(arm)
    vmax = config.max_velocity
    tick = [2 * math.pi / servo_model(j.servo).ticks_per_turn for j in config.joints]  # a goal is whole ticks
    period = 1.0 / RATE_HZ_DEFAULT
    goals = bus.goals()
    checked = 0
    for j in range(len(vmax)):
        mine = [g for g in goals if g["joint"] == j]
        t = np.array([g["t"] for g in mine])
        q = np.array([g["q"] for g in mine])
        if len(q) < 2:
            continue
        step = np.abs(np.diff(q))
        k = int(np.argmax(step))
        assert step[k] <= vmax[j] * STALL_STEPS * period + tick[j], (
            f"joint {j}: goal stepped {math.degrees(step[k]):.2f} deg at t = {t[k]:.3f} s "
            f"(limit {math.degrees(vmax[j]):.0f} deg/s)")
        later = np.searchsorted(t, t + 0.2)  # the first goal 0.2 s or more after each
        for a, b in zip(range(len(t)), later):
            if b < len(t):
                moved = abs(q[b] - q[a])
                assert moved <= vmax[j] * (t[b] - t[a] + period) + tick[j], (
                    f"joint {j}: goal moved {math.degrees(moved):.1f} deg in {t[b] - t[a]:.3f} s from t = {t[a]:.3f} s "
                    f"(limit {math.degrees(vmax[j]):.0f} deg/s)")
        checked += len(q)
    assert checked > 50, f"only {checked} goals on the wire"
    return checked


def test_two_lines_in_the_default_simulation_end_on_the_last() -> None:
    """``printf '{"xyz":[0.2,0,0.15]}\\n{"xyz":[0.2,0.05,0.15]}\\n' | armctl follow --json``: exit 0, the tip
    at the last target (the simulation is in the process: its own report)."""
    r = run_armctl("follow", "--json", config=Path(tempfile.mkdtemp()) / "c.toml",
                   stdin='{"xyz":[0.2,0,0.15]}\n{"xyz":[0.2,0.05,0.15]}\n')
    assert r.returncode == 0, r.stderr
    data = one_json_object(r.stdout)
    assert data["reached"] is True and data["targets"] == 2 and data["held"] == []
    assert data["target"] == [0.2, 0.05, 0.15]
    assert np.linalg.norm(np.array(data["tip"]) - (0.2, 0.05, 0.15)) < 1e-3
    assert data["tip_error"] < 1e-3

    r = run_armctl("follow", "--json", config=Path(tempfile.mkdtemp()) / "c.toml", stdin="\n")  # no target at all
    assert r.returncode == 0, r.stderr
    data = one_json_object(r.stdout)
    assert data["targets"] == 0 and data["target"] is None and data["tip_error"] is None


@pytest.mark.parametrize("arm", ["so101", "koch"])
def test_follow_over_the_bus_ends_on_the_last_target_without_a_jump(arm: str, tmp_path: Path) -> None:
    """On ``armctl sim-bus --arm ARM``: ``printf 'T1\\nT2\\n' | armctl follow --port P --arm ARM``: exit 0, the
    tip within 1 mm of T2 (physics), every goal on the wire within the joint's velocity limit."""
    fk = TipFK(arm)
    first, last, _ = TARGETS[arm]
    with start_bus(arm) as bus:
        r = run_armctl("follow", "--port", bus.port, "--arm", arm, config=tmp_path / "c.toml",
                       stdin=line(first) + line(last))
        assert r.returncode == 0, r.stderr
        assert r.stderr.strip() == ""
        time.sleep(0.2)
        tip = fk(bus.q())
        assert np.linalg.norm(tip - last) < 1e-3, f"tip {tip} m, last target {last} m"
        assert re.search(r"error \d+\.\d\d mm from the last", r.stdout), r.stdout
        assert_no_goal_jumps(bus, arm)


class Follow:
    """``armctl follow --port P --arm ARM --json`` running, its stdin written line by line as a stream
    would, its stderr lines collected as they come."""

    def __init__(self, bus: BusHandle, arm: str, config: Path) -> None:
        self.proc = popen_armctl("follow", "--port", bus.port, "--arm", arm, "--json", config=config)
        self.errors: queue.Queue[str] = queue.Queue()
        threading.Thread(target=self._read_stderr, daemon=True).start()

    def _read_stderr(self) -> None:
        assert self.proc.stderr is not None
        for ln in self.proc.stderr:
            self.errors.put(ln.rstrip("\n"))

    def send(self, text: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(text)
        self.proc.stdin.flush()

    def end(self, timeout: float = 30.0) -> tuple[int, str]:
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self.proc.stdin.close()
        code = self.proc.wait(timeout=timeout)
        return code, self.proc.stdout.read()

    def next_error(self, timeout: float = 10.0) -> str:
        """The next line armctl writes on stderr; fails with armctl's output if it ends first."""
        end = time.monotonic() + timeout
        while True:
            try:
                return self.errors.get(timeout=0.05)
            except queue.Empty:
                if self.proc.poll() is not None and self.errors.empty():
                    pytest.fail(f"armctl follow exited {self.proc.returncode}: {self.proc.stdout.read()}")  # type: ignore[union-attr]
                assert time.monotonic() < end, "nothing on stderr"

    def wait_tip(self, bus: BusHandle, fk: TipFK, target: tuple[float, float, float], timeout: float = 20.0) -> None:
        """Until the physics tip is within 2 mm of ``target``; fails with armctl's output if it has ended."""
        end = time.monotonic() + timeout
        while np.linalg.norm(fk(bus.q()) - target) >= 2e-3:
            if self.proc.poll() is not None:
                pytest.fail(f"armctl follow exited {self.proc.returncode}: {self.proc.stdout.read()}"  # type: ignore[union-attr]
                            f" {list(self.errors.queue)}")
            assert time.monotonic() < end, f"the tip did not reach {target}: {fk(bus.q())}"
            time.sleep(0.02)

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()


def wait_still(bus: BusHandle, timeout: float = 10.0) -> np.ndarray:
    """The physics joint angles once every joint has been still for 0.3 s [rad]."""
    end = time.monotonic() + timeout
    still_since = None
    while time.monotonic() < end:
        t = bus.truth()
        if np.max(np.abs(t["qd"])) < 0.01:
            still_since = still_since or time.monotonic()
            if time.monotonic() - still_since > 0.3:
                return np.array(t["q"])
        else:
            still_since = None
        time.sleep(0.02)
    raise TimeoutError(f"the arm did not come to rest: {bus.truth()}")


@pytest.mark.parametrize("arm", ["so101"])  # the koch follows on the bus in the tests above and below
def test_a_target_out_of_reach_is_held_at_the_closest_point_and_the_next_is_followed(arm: str, tmp_path: Path) -> None:
    """On ``armctl sim-bus --arm ARM``, ``armctl follow --port P --arm ARM --json`` fed T1, then (once the arm
    is there) a target out of reach, then T3: the far one is reported on stderr at once with the closest
    reachable point, the arm comes to rest there (physics) and then follows T3; exit 0 at T3 within 1 mm,
    the far one listed in the JSON; no goal jump on the wire throughout."""
    fk = TipFK(arm)
    first, _, third = TARGETS[arm]
    far = np.array(UNREACHABLE[arm])
    with start_bus(arm) as bus:
        f = Follow(bus, arm, tmp_path / "c.toml")
        try:
            f.send(line(first))
            f.wait_tip(bus, fk, first)
            f.send(line(tuple(far)))
            warning = f.next_error()
            assert warning.startswith("armctl: warning: line 2: target (") and "out of reach" in warning, warning
            m = re.search(r"closest reachable point \(([-\d.]+), ([-\d.]+), ([-\d.]+)\) m, ([\d.]+) mm away", warning)
            assert m, warning
            closest, distance = np.array([float(m[i]) for i in (1, 2, 3)]), float(m[4]) * 1e-3
            tip = fk(wait_still(bus))
            assert np.linalg.norm(tip - closest) < 3e-3, f"held at {tip}, reported {closest}"
            assert abs(np.linalg.norm(tip - far) - distance) < 3e-3
            assert np.linalg.norm(tip - first) > 0.05  # it did head for the far target
            f.send(line(third))
            code, out = f.end()
        finally:
            f.kill()
        assert code == 0, list(f.errors.queue)
        data = one_json_object(out)
        assert [h["line"] for h in data["held"]] == [2] and data["held"][0]["reason"] == "unreachable"
        assert data["reached"] is True and data["targets"] == 3
        time.sleep(0.2)
        tip = fk(bus.q())
        assert np.linalg.norm(tip - third) < 1e-3, f"tip {tip} m, last target {third} m"
        assert_no_goal_jumps(bus, arm)


def test_a_bad_line_names_its_number_exits_2_and_the_arm_holds(tmp_path: Path) -> None:
    """On ``armctl sim-bus --arm so101``: ``printf '{"xyz":[0.2,0,0.15]}\\n{"xyz": [0.2, 0.05}\\n' | armctl follow
    --port P``: one line on stderr naming line 2, exit 2; the arm stops smoothly (no goal jump) and holds:
    torque on and still where it stopped after armctl has exited."""
    with start_bus("so101") as bus:
        r = run_armctl("follow", "--port", bus.port, config=tmp_path / "c.toml",
                       stdin='{"xyz":[0.2,0,0.15]}\n{"xyz": [0.2, 0.05}\n')
        assert r.returncode == 2, r.stderr
        lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
        assert len(lines) == 1 and lines[0].startswith("armctl: line 2: not JSON"), lines
        q_end = wait_still(bus)
        time.sleep(0.5)
        t = bus.truth()
        assert all(t["torque_enabled"])
        assert np.max(np.abs(np.array(t["q"]) - q_end)) < 0.005
        assert_no_goal_jumps(bus, "so101")

    r = run_armctl("follow", config=tmp_path / "c.toml", stdin="[0.2, 0, 0.15]\n{\"xyz\": [0.2, 0, 0.15], \"speed\": 1}\n")
    assert r.returncode == 2
    assert r.stderr.strip().startswith("armctl: line 2: unknown key 'speed'"), r.stderr


@pytest.mark.parametrize("arm", ["koch"])  # the so101 streams on the bus in the tests above
def test_session_stream_and_servo_to_follow_on_the_bus(arm: str, tmp_path: Path) -> None:
    """``with connect(ARM, port=P) as a: a.servo_to(T1); a.stream(iter([T2, T3]))``: each ends at its
    (last) target within 1 mm (physics); a bad item raises ValueError naming it, the arm holding."""
    fk = TipFK(arm)
    first, second, third = TARGETS[arm]
    config = tmp_path / "c.toml"
    config.touch()
    with start_bus(arm) as bus:
        with connect(arm, port=bus.port, config=config) as a:
            r = a.servo_to(first)
            assert r.reached and np.linalg.norm(fk(bus.q()) - first) < 1e-3
            r = a.stream(iter([{"xyz": list(second)}, list(third)]))
            assert r.reached and r.targets == 2 and r.held == ()
            assert np.linalg.norm(fk(bus.q()) - third) < 1e-3
            with pytest.raises(ValueError, match=r"^target 2: "):
                a.stream([first, {"xyz": [0.1, 0.2]}])
            q = wait_still(bus)
            assert all(bus.truth()["torque_enabled"])
        assert_no_goal_jumps(bus, arm)
        assert np.max(np.abs(bus.q() - q)) < 0.005


def test_sigterm_stops_the_arm_smoothly_and_it_holds(tmp_path: Path) -> None:
    """On ``armctl sim-bus --arm so101``: ``armctl follow --port P --json`` fed a target far across the
    workspace, then SIGTERM (as ``armctl stop`` sends) while the arm is on its way: exit 1 "interrupted",
    one JSON object; the goals on the wire decelerate (no jump) and the arm holds where it stopped."""
    fk = TipFK("so101")
    with start_bus("so101") as bus:
        f = Follow(bus, "so101", tmp_path / "c.toml")
        try:
            f.send(line((0.2, 0.0, 0.15)))
            f.wait_tip(bus, fk, (0.2, 0.0, 0.15))
            f.send(line((0.12, 0.15, 0.08)))
            bus.wait_until(lambda t: np.max(np.abs(t["qd"])) > 0.5, timeout=5)  # under way
            f.proc.terminate()
            code = f.proc.wait(timeout=20)
            out = f.proc.stdout.read()  # type: ignore[union-attr]
        finally:
            f.kill()
        assert code == 1, list(f.errors.queue)
        data = one_json_object(out)
        assert data["interrupted"] is True and data["error"].startswith("interrupted: the arm was stopped smoothly")
        q_end = wait_still(bus)
        assert np.linalg.norm(fk(q_end) - (0.12, 0.15, 0.08)) > 0.01  # it stopped on the way, not at the target
        time.sleep(0.5)
        t = bus.truth()
        assert all(t["torque_enabled"]) and np.max(np.abs(np.array(t["q"]) - q_end)) < 0.005
        assert_no_goal_jumps(bus, "so101")
