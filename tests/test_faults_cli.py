"""``armctl`` under faults on the virtual bus, as a user sees it: exit codes, one-line messages, the arm.

Every command runs in its own process (the ``armctl`` console script) against
``armctl sim-bus``; what the arm did is judged from the bus's physics truth
and its goal log, never from what armctl says about itself.
Exit codes: 0 done, 1 not reached / interrupted, 2 usage, 3 hardware or communication.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from benchmarks.armctl_cli import TipFK, armctl_command, armctl_env, outside, run_armctl
from clihelp import REPO
from armctl.controller.config import load_arm
from armctl.sim.launch import BusHandle, start_bus

ARMS = ["so101", "koch"]
FAR = {"so101": ("0.25", "0.1", "0.1"), "koch": ("0.15", "0.05", "0.05")}  # 2-3 s at --speed 0.3
STALL = {"sts3215": 2.94, "xl430-w250": 1.4}  # [N·m]
SILENT_BOUND = 0.150  # [s] from a servo falling silent to armctl naming it


def one_line(text: str) -> str:
    lines = text.splitlines()
    assert len(lines) == 1 and lines[0].strip(), f"expected exactly one line on stderr, got {lines!r}"
    assert "Traceback" not in text
    return lines[0]


class Armctl:
    """``armctl ARGS`` running in the background; stderr lines stamped on the monotonic clock as they arrive."""

    def __init__(self, *args: str, config: Path) -> None:
        self.proc = subprocess.Popen(armctl_command(*args), cwd=outside(config), env=armctl_env(config),
                                     text=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE, bufsize=1)
        self.err: list[tuple[float, str]] = []
        self.out: list[str] = []
        self._threads = [threading.Thread(target=self._read_err, daemon=True),
                         threading.Thread(target=self._read_out, daemon=True)]
        for t in self._threads:
            t.start()

    def _read_err(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            self.err.append((time.monotonic(), line))

    def _read_out(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.out.append(line)

    def wait(self, timeout: float = 60.0) -> int:
        try:
            code = self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            raise
        for t in self._threads:
            t.join(5.0)
        return code

    @property
    def stderr(self) -> str:
        return "".join(line for _, line in self.err)

    @property
    def stdout(self) -> str:
        return "".join(self.out)


def planned_peak_speed(arm: str, q_start: np.ndarray, speed: str, none: Path) -> float:
    """The fastest joint speed [rad/s] of the move armctl plans from q_start (its whole trajectory)."""
    from armctl.controller.arm import Arm
    from armctl.controller.target import Target

    none.touch()  # an empty user file: the nominal calibration, as armctl gets it (clihelp.armctl_env)
    a = Arm.load(arm, none)
    traj = a.plan(Target.parse([float(v) for v in FAR[arm]]), q_start, speed=float(speed)).trajectory
    t = np.linspace(0.0, traj.duration, 400)
    q = np.array([traj.sample(x) for x in t])
    return float(np.max(np.abs(np.diff(q, axis=0)) / np.diff(t)[:, None]))


def wait_for_goals(bus: BusHandle, count: int, proc: Armctl, timeout: float = 30.0) -> None:
    """Until ``count`` goals are on the wire (the move is streaming)."""
    end = time.monotonic() + timeout
    while len(bus.goals()) < count:
        assert proc.proc.poll() is None, f"armctl ended before the move streamed: {proc.stderr}"
        assert time.monotonic() < end, "the move never streamed"
        time.sleep(0.005)


def user_file(path: Path, arm: str, exit_policy: str | None = None) -> Path:
    if exit_policy:
        path.write_text(f'arm = "{arm}"\n[settings]\nexit_policy = "{exit_policy}"\n')
    return path


@pytest.fixture
def none(tmp_path: Path) -> Path:
    return tmp_path / "none.toml"  # no user file: the nominal calibration, which the virtual bus matches


# ------------------------------------------------------------------ 1 % bad replies
@pytest.mark.parametrize("arm", ARMS)
def test_one_percent_dropped_or_corrupt_replies_the_move_completes_and_reports_retries(arm: str, none: Path) -> None:
    faults = ("drop:p=0.005:seed=1", "corrupt:p=0.005:seed=2")
    fk = TipFK(arm)
    with start_bus(arm, faults=faults) as bus:
        r = run_armctl("move", *FAR[arm], "--arm", arm, "--port", bus.port, "--speed", "0.3", "--json", config=none)
        applied = bus.counters()["faults_applied"]
        assert r.returncode == 0, r.stderr
        data = json.loads(r.stdout)
        assert data["reached"] and data["exit_code"] == 0
        assert sum(applied.values()) >= 5, applied  # faults happened (handshake included)
        assert data["retries"] >= 1, data
        print(f"{arm}: armctl move with {sum(applied.values())} faults injected ({applied}): "
              f"reached, {data['retries']} retries reported")
        time.sleep(0.2)
        assert np.linalg.norm(fk(bus.q()) - np.array(FAR[arm], dtype=float)) < 0.002
        # the plain output says it too
        back = run_armctl("home", "--arm", arm, "--port", bus.port, config=none)
        assert back.returncode == 0, back.stderr
        r = run_armctl("move", *FAR[arm], "--arm", arm, "--port", bus.port, "--speed", "0.3", config=none)
        assert r.returncode == 0, r.stderr
        assert " retries)" in r.stdout


# ------------------------------------------------------------------ a servo falls silent
@pytest.mark.parametrize("arm,policy", [("so101", None), ("koch", "torque-off")])
def test_silent_servo_mid_move_exits_3_naming_it_within_150_ms(arm: str, policy: str | None, tmp_path: Path) -> None:
    config = user_file(tmp_path / "user.toml", arm, policy)
    with start_bus(arm) as bus:
        cli = Armctl("move", *FAR[arm], "--arm", arm, "--port", bus.port, "--speed", "0.3", config=config)
        wait_for_goals(bus, 6 * 60, cli)
        onset = time.monotonic()  # the fault acts from its installation on; this is before it
        bus.inject("silent:id=3")
        code = cli.wait()
        truth = bus.truth()
        last = {g["servo_id"]: g["q"] for g in bus.goals()}
        time.sleep(0.4)
        later = bus.truth()
    assert code == 3, cli.stderr
    line = one_line(cli.stderr)
    assert "servo 3" in line, line
    latency = cli.err[0][0] - onset
    print(f"{arm}: silent servo named by armctl {latency * 1000:.0f} ms after it fell silent")
    assert latency < SILENT_BOUND, f"armctl named the silent servo {latency * 1000:.0f} ms after it fell silent"
    ids = [j.id for j in load_arm(arm).joints]
    for i, sid in enumerate(ids):
        if sid == 3:
            continue
        if policy == "torque-off":  # the exit policy ran on every servo that still answers
            assert not truth["torque_enabled"][i], (sid, truth["torque_enabled"])
        else:  # hold: torque on, each joint at its last goal
            assert later["torque_enabled"][i]
            assert abs(later["q"][i] - last[sid]) < math.radians(2.0), (sid, later["q"][i], last[sid])


# ------------------------------------------------------------------ hardware errors
@pytest.mark.parametrize("arm", ARMS)
def test_hardware_error_mid_move_exits_3_naming_servo_and_error(arm: str, none: Path) -> None:
    with start_bus(arm) as bus:
        cli = Armctl("move", *FAR[arm], "--arm", arm, "--port", bus.port, "--speed", "0.3", config=none)
        wait_for_goals(bus, 6 * 50, cli)
        bus.inject("hwerror:id=3:error=overheating")
        code = cli.wait()
        n = len(bus.goals())
        time.sleep(0.3)
        assert len(bus.goals()) == n  # motion stopped: nothing streams any more
    assert code == 3, cli.stderr
    line = one_line(cli.stderr)
    assert "servo 3 (elbow_flex)" in line and "overheating" in line, line


@pytest.mark.parametrize("arm", ARMS)
def test_overload_from_an_impossible_load_then_reboot_brings_torque_back_without_a_jump(arm: str, none: Path) -> None:
    config = load_arm(arm)
    pan = config.joint("shoulder_pan")  # a load beyond stall drives it into its end stop, alone
    i = config.joint_names.index("shoulder_pan")
    common = ("--arm", arm)
    with start_bus(arm, real_time_factor=4.0) as bus:  # the overload protection trips after 2 s of simulated time
        assert run_armctl("torque", "on", *common, "--port", bus.port, config=none).returncode == 0
        bus.set_load("shoulder_pan", 2.0 * STALL[pan.servo])
        bus.wait_until(lambda t: "overload" in t["errors"][i], timeout=10.0)
        bus.set_load("shoulder_pan", 0.0)
        mark = len(bus.goals())
        r = run_armctl("move", *FAR[arm], *common, "--port", bus.port, config=none)
        assert r.returncode == 3, (r.stdout, r.stderr)
        line = one_line(r.stderr)
        assert f"servo {pan.id} (shoulder_pan)" in line and "overload" in line, line
        assert bus.goals(mark) == []  # refused before anything moved
        if config.vendor == "feetech":  # no reboot instruction: armctl says to power-cycle
            r = run_armctl("reboot", *common, "--port", bus.port, config=none)
            assert r.returncode == 3 and "power-cycle" in one_line(r.stderr), r.stderr
            bus.power_cycle([pan.id])
        # the limp joint comes to rest
        before = np.array(bus.wait_until(lambda t: max(map(abs, t["qd"])) < 0.005, timeout=5.0)["q"])
        mark = len(bus.goals())
        r = run_armctl("reboot", "--torque-on", *common, "--port", bus.port, config=none)
        assert r.returncode == 0, r.stderr
        time.sleep(0.3)
        after = bus.truth()
        first = {}
        for g in bus.goals(mark):
            first.setdefault(g["servo_id"], g["q"])
    assert all(after["torque_enabled"]) and not any(after["errors"])
    assert abs(first[pan.id] - before[i]) < math.radians(1.0)  # torque on at goal = present
    assert np.max(np.abs(np.array(after["q"]) - before)) < math.radians(3.0), (after["q"], before.tolist())


# ------------------------------------------------------------------ the port vanishes
@pytest.mark.parametrize("arm", ARMS)
def test_port_vanishing_mid_move_is_one_clean_line_and_a_new_bus_works(arm: str, none: Path) -> None:
    bus = start_bus(arm)
    try:
        cli = Armctl("move", *FAR[arm], "--arm", arm, "--port", bus.port, "--speed", "0.3", config=none)
        wait_for_goals(bus, 6 * 40, cli)
        bus.kill()
        code = cli.wait()
    finally:
        bus.stop()
    assert code == 3, cli.stderr
    line = one_line(cli.stderr)
    assert "serial port" in line and "unplugged" in line, line
    assert "attempt" not in line and "(5," not in line, line  # not retried, no OS tuple dressing
    with start_bus(arm) as again:
        r = run_armctl("where", "--arm", arm, "--port", again.port, config=none)
        assert r.returncode == 0, r.stderr


# ------------------------------------------------------------------ handshake problems
def _no_torque_no_goals(bus: BusHandle) -> None:
    assert not any(bus.truth()["torque_enabled"])
    assert bus.goals() == []


def test_duplicate_ids_never_enable_torque(none: Path) -> None:
    with start_bus("so101", factory_new=["elbow_flex"]) as bus:  # a new servo (id 1) in place of id 3
        r = run_armctl("move", *FAR["so101"], "--port", bus.port, config=none)
        assert r.returncode == 3, r.stderr
        line = one_line(r.stderr)
        assert "id 1 (shoulder_pan" in line and "2 servos answer" in line and "id 3 (elbow_flex" in line, line
        _no_torque_no_goals(bus)


def test_wrong_model_never_enables_torque(tmp_path: Path, none: Path) -> None:
    koch = load_arm("koch")
    text = koch.path.read_text().replace(f'mjcf = "{koch.mjcf.name}"', f'mjcf = "{koch.mjcf.as_posix()}"')
    head, sep, tail = text.partition('name = "elbow_flex"')
    toml = tmp_path / "arm.toml"
    toml.write_text(head + sep + tail.replace('servo = "xl330-m288"', 'servo = "xl430-w250"', 1))
    with start_bus("koch") as bus:
        r = run_armctl("torque", "on", "--arm", str(toml), "--port", bus.port, config=none)
        assert r.returncode == 3, r.stderr
        line = one_line(r.stderr)
        assert "id 3 (elbow_flex, xl430-w250)" in line and "model number 1200 (xl330-m288)" in line, line
        _no_torque_no_goals(bus)


def test_wrong_baud_is_named_and_scan_finds_the_right_one(none: Path) -> None:
    with start_bus("so101", baud=500_000) as bus:
        r = run_armctl("move", *FAR["so101"], "--port", bus.port, config=none)
        assert r.returncode == 3, r.stderr
        assert "no reply" in one_line(r.stderr) and "baud rate (1000000)" in r.stderr
        _no_torque_no_goals(bus)
        s = run_armctl("scan", "--port", bus.port, "--vendor", "feetech", "--ids", "0-8", "--json", config=none)
        assert s.returncode == 0, s.stderr
        found = json.loads(s.stdout)["servos"]
        assert sorted((x["id"], x["baud"]) for x in found) == [(i, 500_000) for i in range(1, 7)]
        _no_torque_no_goals(bus)


def test_permission_denied_names_the_dialout_group() -> None:
    """A user without access to the port (here: nobody, on a pty that is root's, mode 0600)."""
    if os.geteuid() != 0:
        pytest.skip("needs root to drop to another user")
    # Everything armctl imports is loaded as root first: the interpreter's own files may not be
    # readable by nobody. Then the process becomes nobody and runs the command.
    code = (
        "import contextlib, io, os, sys, importlib.readers\n"
        "import controller.cli, drivers.feetech, drivers.dynamixel\n"
        "with contextlib.redirect_stdout(io.StringIO()):\n"
        "    controller.cli.main(['ik', '0.2', '0', '0.15'])\n"
        "os.setgid(65534); os.setuid(65534)\n"
        "sys.exit(controller.cli.main(sys.argv[1:]))\n"
    )
    # an empty user file anyone may read, outside pytest's own temporary folders (those are root's alone):
    # $ARMCTL_CONFIG must name a file that exists
    user_file = Path(tempfile.gettempdir()) / f"armctl-empty-user-file-{os.getpid()}.toml"
    user_file.touch(mode=0o644)
    try:
        with start_bus("so101") as bus:
            env = dict(os.environ, ARMCTL_CONFIG=str(user_file), PYTHONPATH=str(REPO))
            r = subprocess.run([sys.executable, "-c", code, "where", "--port", bus.port], cwd=str(REPO), env=env,
                               capture_output=True, text=True, timeout=60)
            assert r.returncode == 3, r.stderr
            line = one_line(r.stderr)
            assert f"permission denied on {bus.port}" in line and "dialout" in line, line
            _no_torque_no_goals(bus)
    finally:
        user_file.unlink(missing_ok=True)


# ------------------------------------------------------------------ Ctrl-C
@pytest.mark.parametrize("arm", ARMS)
def test_ctrl_c_mid_move_decelerates_holds_and_frees_the_port(arm: str, none: Path) -> None:
    with start_bus(arm) as bus:
        samples: list[tuple[float, np.ndarray]] = []
        stop = threading.Event()

        def poll() -> None:
            while not stop.is_set():
                t = bus.truth()
                samples.append((time.monotonic(), np.array(t["qd"])))
                stop.wait(0.004)

        poller = threading.Thread(target=poll, daemon=True)
        peak = planned_peak_speed(arm, bus.q(), "0.3", none)  # the fastest the move itself goes
        cli = Armctl("move", *FAR[arm], "--arm", arm, "--port", bus.port, "--speed", "0.3", config=none)
        wait_for_goals(bus, 6 * 40, cli)
        poller.start()
        time.sleep(0.4)  # moving at cruise speed
        t_int = time.monotonic()
        cli.proc.send_signal(signal.SIGINT)
        code = cli.wait()
        t_exit = time.monotonic()
        r = run_armctl("where", "--arm", arm, "--port", bus.port, config=none)  # the port is free at once
        time.sleep(0.3)
        stop.set()
        poller.join(5.0)
        truth = bus.truth()
    assert code == 1, cli.stderr
    assert "interrupted" in one_line(cli.stderr) and "stopped smoothly" in cli.stderr
    assert r.returncode == 0, r.stderr
    assert all(truth["torque_enabled"])  # exit policy hold
    speed = [(t, float(np.max(np.abs(qd)))) for t, qd in samples]
    cruise = max(v for t, v in speed if t < t_int)
    stopping = [v for t, v in speed if t_int <= t <= t_exit]
    settled = [v for t, v in speed if t > t_exit + 0.1]
    print(f"{arm}: Ctrl-C at {cruise:.2f} rad/s, at most {max(stopping):.2f} rad/s while stopping, "
          f"{max(settled):.3f} rad/s after")
    assert cruise > 0.2, "the arm was not moving when interrupted"
    # a servo lags its goal: a stop that comes while the arm still speeds up lets it gain a little more before
    # the ramp down, but never past the plan's own peak (a goal snapped ahead would drive it at top speed)
    assert max(stopping) < 1.2 * peak + 0.05, f"velocity spike while stopping: {max(stopping):.2f} rad/s, plan peak {peak:.2f}"
    assert max(settled) < 0.05, f"still moving after the stop: {max(settled):.3f} rad/s"
