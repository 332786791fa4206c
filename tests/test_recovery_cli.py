"""Faults a user can recover from, as a user meets them: ``armctl`` over ``armctl sim-bus``.

Smart reboot (Dynamixel), the plain answer where there is no reboot (Feetech),
``where`` with a latched error, ``armctl stop`` from a second terminal (and
SIGHUP), and moves that complete through 10 % bad replies. What the arm did is
judged from the bus's physics truth and its goal log, never from what armctl
says about itself.
"""

from __future__ import annotations

import json
import math
import re
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from benchmarks.armctl_cli import TipFK, run_armctl
from armctl.controller.config import load_arm
from armctl.sim.launch import BusHandle, start_bus
from test_faults_cli import FAR, Armctl, one_line, planned_peak_speed, wait_for_goals

ARMS = ["so101", "koch"]
TICK = 2 * math.pi / 4096  # [rad] one encoder tick of every servo here


@pytest.fixture
def none(tmp_path: Path) -> Path:
    return tmp_path / "none.toml"  # no user file: the nominal calibration, which the virtual bus matches


def _rest(bus: BusHandle) -> np.ndarray:
    """Physics angles once every joint has come to rest [rad]."""
    return np.array(bus.wait_until(lambda t: max(map(abs, t["qd"])) < 0.005, timeout=5.0)["q"])


# ------------------------------------------------------------------ reboot
def test_reboot_on_dynamixel_brings_each_servo_back_as_it_was_so_the_arm_does_not_drop(none: Path) -> None:
    """`armctl reboot --arm koch --port P` on a holding arm, and `armctl reboot 3 ...` after an overload on 3."""
    arm = "koch"
    ids = [j.id for j in load_arm(arm).joints]
    with start_bus(arm) as bus:
        assert run_armctl("torque", "on", "--arm", arm, "--port", bus.port, config=none).returncode == 0
        before = _rest(bus)
        mark = len(bus.goals())
        r = run_armctl("reboot", "--arm", arm, "--port", bus.port, config=none)
        assert r.returncode == 0, r.stderr
        time.sleep(0.3)
        after = bus.truth()
        first: dict[int, float] = {}
        for g in bus.goals(mark):
            first.setdefault(g["servo_id"], g["q"])
        assert all(after["torque_enabled"]), after["torque_enabled"]  # torque was on: on again
        assert not any(after["errors"])
        # goal = present after the restart: the first goal each servo got is where it was, and nothing dropped
        for i, sid in enumerate(ids):
            assert abs(first[sid] - before[i]) < math.radians(2.0), (sid, first[sid], before[i])
        assert np.max(np.abs(np.array(after["q"]) - before)) < math.radians(3.0), np.degrees(after["q"] - before)
        assert "rebooted 1, 2, 3, 4, 5, 6" in r.stdout and r.stdout.count(", torque on") == 6, r.stdout

        # an overload on the elbow: its firmware switched torque off; a reboot clears it and keeps it off
        bus.set_error(3, "overload")
        bus.wait_until(lambda t: not t["torque_enabled"][ids.index(3)])
        held = _rest(bus)
        r = run_armctl("reboot", "3", "--arm", arm, "--port", bus.port, config=none)
        assert r.returncode == 0, r.stderr
        t = bus.truth()
        assert t["errors"][ids.index(3)] == [] and not t["torque_enabled"][ids.index(3)]
        others = [i for i, sid in enumerate(ids) if sid != 3]
        assert all(t["torque_enabled"][i] for i in others)  # not rebooted, not touched
        assert np.max(np.abs(np.array(t["q"])[others] - held[others])) < math.radians(2.0)
        assert "rebooted 3" in r.stdout and "elbow_flex       ok, torque off" in r.stdout, r.stdout


def test_reboot_waits_for_the_servo_to_restart(none: Path) -> None:
    """`armctl reboot --torque-on --arm koch --port P`: the rebooted servos are silent while they restart
    (modelled as on a real Dynamixel); armctl waits for them, then holds every joint where it is."""
    arm = "koch"
    with start_bus(arm) as bus:
        assert run_armctl("torque", "on", "--arm", arm, "--port", bus.port, config=none).returncode == 0
        bus.set_error(2, "overload")
        before = _rest(bus)
        r = run_armctl("reboot", "--torque-on", "--arm", arm, "--port", bus.port, "--json", config=none)
        assert r.returncode == 0, r.stderr
        data = json.loads(r.stdout)
        assert data["rebooted"] == [1, 2, 3, 4, 5, 6] and all(s["torque_enabled"] for s in data["status"])
        truth = bus.truth()
    assert all(truth["torque_enabled"]) and not any(truth["errors"])
    assert np.max(np.abs(np.array(truth["q"]) - before)) < math.radians(5.0)


def test_reboot_on_feetech_says_only_a_power_cycle_clears_it(none: Path) -> None:
    """`armctl reboot --port P` on the SO-101 (Feetech: no reboot instruction)."""
    arm = "so101"
    with start_bus(arm) as bus:
        assert run_armctl("torque", "on", "--port", bus.port, config=none).returncode == 0
        r = run_armctl("reboot", "--port", bus.port, config=none)  # nothing latched: nothing to clear
        assert r.returncode == 0, r.stderr
        assert "nothing rebooted" in r.stdout and "rebooted 1" not in r.stdout, r.stdout
        bus.set_error(3, "overload")
        before = _rest(bus)
        mark = len(bus.goals())
        r = run_armctl("reboot", "--port", bus.port, config=none)
        truth = bus.truth()
        goals = bus.goals(mark)
    assert r.returncode == 3, r.stderr
    line = one_line(r.stderr)
    assert "servo 3 (elbow_flex): overload" in line and "power-cycle" in line, line
    assert "bus." not in line and "Python" not in line, line
    assert "rebooted" not in r.stdout and " ok" not in r.stdout, r.stdout
    assert truth["errors"][2] == ["overload"]  # still latched: nothing pretended otherwise
    others = [0, 1, 3, 4, 5]
    assert all(truth["torque_enabled"][i] for i in others)  # the arm was not dropped to "reboot" it
    assert np.max(np.abs(np.array(truth["q"])[others] - before[others])) < math.radians(1.0)
    assert goals == []  # nothing was commanded


# ------------------------------------------------------------------ where with a latched error
@pytest.mark.parametrize("arm", ARMS)
def test_where_with_a_latched_error_prints_the_pose_and_names_servo_error_and_remedy(arm: str, none: Path) -> None:
    """`armctl where --arm ARM --port P` while servo 3 reports overheating."""
    names = load_arm(arm).joint_names
    with start_bus(arm) as bus:
        bus.set_error(3, "overheating")
        q0 = _rest(bus)
        r = run_armctl("where", "--arm", arm, "--port", bus.port, config=none)
        q1 = bus.q()  # a limp arm may still creep: what where read lies between the two
        rj = run_armctl("where", "--arm", arm, "--port", bus.port, "--json", config=none)
    assert r.returncode == 3, r.stderr  # the pose is printed, and the fault is still there: exit 3
    line = one_line(r.stderr)
    assert "servo 3 (elbow_flex)" in line and "overheating" in line, line
    if arm == "koch":
        assert "armctl reboot 3" in line, line
    else:
        assert "power-cycle" in line and "armctl reboot" not in line, line
    assert "bus." not in line and "Python" not in line, line
    printed = {ln.split()[0]: float(ln.split()[1]) for ln in r.stdout.splitlines()[1:] if ln.split()[0] in names}
    assert set(printed) == set(names), r.stdout
    lo, hi = np.degrees(np.minimum(q0, q1)) - 0.2, np.degrees(np.maximum(q0, q1)) + 0.2
    for i, name in enumerate(names):
        assert lo[i] <= printed[name] <= hi[i], (name, printed[name], lo[i], hi[i])
    data = json.loads(rj.stdout)
    assert rj.returncode == 3 and data["exit_code"] == 3 and data["fault"] == {"servo_id": 3, "errors": ["overheating"]}
    assert set(data["joints"]) == set(names) and "tip" in data


def test_no_python_api_hints_in_messages() -> None:
    """Messages armctl prints name CLI commands (`armctl reboot 3`, `armctl torque on`), never Python calls
    such as `bus.reboot()`: no string literal in controller/ or drivers/ carries one."""
    root = Path(__file__).resolve().parents[1]
    hint = re.compile(r"""["'][^"']*((?<![\w.])bus\.[a-z_]+\(|in Python)""")
    hits = [
        f"{path.name}:{n}: {line.strip()}"
        for folder in ("controller", "drivers")
        for path in sorted((root / folder).glob("*.py"))
        for n, line in enumerate(path.read_text().splitlines(), 1)
        if not line.strip().startswith("#") and hint.search(line)
    ]
    assert hits == [], "\n".join(hits)


# ------------------------------------------------------------------ armctl stop, SIGHUP
def _stop_run(bus: BusHandle, arm: str, none: Path, stop, speed: str = "0.3"
              ) -> tuple[int, Armctl, list[tuple[float, dict]], float, float]:
    """A move in the background, stopped by ``stop(cli)`` at cruise speed; the physics sampled throughout.
    Returns the mover's exit code, the mover, the samples (monotonic time, truth), when the stop was sent
    and when the mover had ended."""
    samples: list[tuple[float, dict]] = []
    halt = threading.Event()

    def poll() -> None:
        while not halt.is_set():
            samples.append((time.monotonic(), bus.truth()))
            halt.wait(0.004)

    poller = threading.Thread(target=poll, daemon=True)
    samples.append((time.monotonic(), bus.truth()))  # where the move starts from
    cli = Armctl("move", *FAR[arm], "--arm", arm, "--port", bus.port, "--speed", speed, config=none)
    wait_for_goals(bus, 6 * 40, cli)
    poller.start()
    time.sleep(0.4)  # at cruise speed
    t_stop = time.monotonic()
    stop(cli)
    code = cli.wait()
    t_exit = time.monotonic()
    time.sleep(0.4)
    halt.set()
    poller.join(5.0)
    return code, cli, samples, t_stop, t_exit


def _assert_stopped_smoothly(arm: str, samples: list[tuple[float, dict]], t_stop: float, t_exit: float,
                             peak: float) -> None:
    """Stopped short of the target, without a jump, holding (torque on).

    A jump is a joint going faster than the move itself would have: a servo lags its goal, so a stop
    that comes while the arm still speeds up lets it gain a little more before the ramp down, but
    never past the plan's peak speed ``peak`` [rad/s] (a goal snapped ahead would drive the servo at
    its own top speed)."""
    last = samples[-1][1]
    assert all(last["torque_enabled"]), last["torque_enabled"]
    tip = TipFK(arm)(last["q"])
    assert np.linalg.norm(tip - np.array(FAR[arm], dtype=float)) > 0.01, "the move was not stopped short of its target"
    speed = [(t, float(np.max(np.abs(s["qd"])))) for t, s in samples]
    # `armctl stop` signals the mover some time after it is started: the last 0.6 s before the mover ended
    # hold the deceleration (stop_time 0.3 s) and the exit; before that the arm moved as planned
    t_decel = min(t_stop, t_exit - 0.6)
    cruise = max(v for t, v in speed if t < t_decel)
    stopping = [v for t, v in speed if t_decel <= t <= t_exit]
    settled = [v for t, v in speed if t > t_exit + 0.1]
    print(f"{arm}: stopped at {cruise:.2f} rad/s, at most {max(stopping):.2f} rad/s while stopping, "
          f"{max(settled):.3f} rad/s after")
    assert cruise > 0.05, "the arm was not moving when stopped"
    assert max(stopping) < 1.2 * peak + 0.05, f"a jump while stopping: {max(stopping):.2f} rad/s, the plan's peak {peak:.2f}"
    assert max(settled) < 0.05, f"still moving after the stop: {max(settled):.3f} rad/s"


@pytest.mark.parametrize("arm", ARMS)
def test_armctl_stop_from_another_terminal_stops_a_move_smoothly_and_holds(arm: str, none: Path) -> None:
    """`armctl move X Y Z --port P` in one terminal, `armctl stop --port P` in another."""
    with start_bus(arm) as bus:
        results = []

        def stop(cli: Armctl) -> None:
            results.append(run_armctl("stop", "--port", bus.port, config=none))

        code, cli, samples, t_stop, t_exit = _stop_run(bus, arm, none, stop, speed="0.12")  # `stop` takes a while to start
        peak = planned_peak_speed(arm, np.array(samples[0][1]["q"]), "0.12", none)
        _assert_stopped_smoothly(arm, samples, t_stop, t_exit, peak)
        again = run_armctl("stop", "--port", bus.port, config=none)  # nothing runs any more
    r = results[0]
    assert r.returncode == 0, r.stderr + " / the mover: " + cli.stderr
    assert f"pid {cli.proc.pid}" in r.stdout, r.stdout
    assert code == 1, cli.stderr
    assert "interrupted" in one_line(cli.stderr)
    assert again.returncode == 1 and "nothing to stop" in one_line(again.stderr)


@pytest.mark.parametrize("arm", ARMS)
def test_sighup_stops_a_move_like_ctrl_c(arm: str, none: Path) -> None:
    """`armctl move ... --port P` in a terminal that is closed (SIGHUP)."""
    with start_bus(arm) as bus:
        code, cli, samples, t_stop, t_exit = _stop_run(bus, arm, none, lambda cli: cli.proc.send_signal(signal.SIGHUP))
        _assert_stopped_smoothly(arm, samples, t_stop, t_exit, planned_peak_speed(arm, np.array(samples[0][1]["q"]), "0.3", none))
    assert code == 1, cli.stderr
    assert "interrupted" in one_line(cli.stderr)


def test_stop_with_nothing_running_says_so(none: Path) -> None:
    """`armctl stop --port P` with no armctl on P: exit 1, one line."""
    with start_bus("so101") as bus:
        r = run_armctl("stop", "--port", bus.port, config=none)
    assert r.returncode == 1
    assert "nothing to stop" in one_line(r.stderr) and bus.port in r.stderr


# ------------------------------------------------------------------ 10 % bad replies
MIXED = ("corrupt:p=0.03:seed=5", "truncate:p=0.03:seed=6", "late:p=0.02:seed=7", "drop:p=0.02:seed=8")


@pytest.mark.parametrize("faults", [("drop:p=0.1:seed=3",), MIXED],
                         ids=["drop10", "mixed10"])
@pytest.mark.parametrize("arm", ARMS)
def test_a_move_completes_through_ten_percent_bad_replies(arm: str, faults: tuple[str, ...], none: Path) -> None:
    """`armctl sim-bus --fault drop:p=0.1` (or mixed corrupt/truncate/late/drop, 10 % in all), then
    `armctl move X Y Z --port P`: exit 0, and the physics tip ends on target."""
    fk = TipFK(arm)
    with start_bus(arm, faults=faults) as bus:
        r = run_armctl("move", *FAR[arm], "--arm", arm, "--port", bus.port, "--speed", "0.3", "--json", config=none)
        applied = bus.counters()["faults_applied"]
        time.sleep(0.2)
        q = bus.q()
    assert r.returncode == 0, r.stderr
    data = json.loads(r.stdout)
    assert data["reached"] and data["retries"] > 0, data
    assert sum(applied.values()) >= 20, applied  # the faults happened
    err = float(np.linalg.norm(fk(q) - np.array(FAR[arm], dtype=float)))
    print(f"{arm} {faults}: {applied}, {data['retries']} retries, tip error {err * 1000:.2f} mm (physics)")
    assert err < 0.002
