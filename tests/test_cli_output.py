"""Output a script can trust (issue 10, section 3), run as a user runs armctl: the console script,
over ``armctl sim-bus`` where a bus is involved, judged from the bus's physics.

- ``--json`` prints exactly one JSON object, also when the move ends "not reached" or "interrupted";
- a reader that closes stdout early ends nothing: no traceback, the run's own exit code;
- ``armctl ik`` answers what ``move`` would do (its seed, its checks);
- "moving to ..." appears only for a plan that runs;
- an orientation asked is reached within ``--orientation-tolerance`` [deg] (default 1 deg).
"""

from __future__ import annotations

import json
import math
import signal
import subprocess
from pathlib import Path

import numpy as np
import pytest

from benchmarks.armctl_cli import TipFK, armctl_command, armctl_env, outside, run_armctl
from armctl.controller.target import Target
from armctl.controller.config import load_arm
from armctl.controller.kinematics import Chain
from armctl.sim.launch import start_bus


def one_json_object(stdout: str) -> dict:
    """The one JSON object on stdout (fails on two objects, or on anything else printed)."""
    lines = [ln for ln in stdout.splitlines() if ln.strip()]
    assert len(lines) == 1, f"expected one JSON object on one line, got {lines!r}"
    data = json.loads(lines[0])
    assert isinstance(data, dict)
    return data


def no_traceback(stderr: str) -> None:
    assert "Traceback" not in stderr and "BrokenPipeError" not in stderr and "Exception ignored" not in stderr, stderr


# ------------------------------------------------------------------ --json: one object
def test_json_move_not_reached_prints_one_object(tmp_path: Path) -> None:
    """``armctl move 0.2 0 0.15 --tolerance 0.00001 --json --port P``: ends "not reached" (exit 1)."""
    fk = TipFK("so101")
    with start_bus("so101") as bus:
        r = run_armctl("move", "0.2", "0", "0.15", "--tolerance", "0.00001", "--json", "--port", bus.port,
                       config=tmp_path / "user.toml")
        assert r.returncode == 1, (r.stdout, r.stderr)
        data = one_json_object(r.stdout)
        assert data["exit_code"] == 1 and data["reached"] is False and "not reached" in data["error"]
        # the arm did move there (only the 0.01 mm tolerance failed): the physics agrees with the object
        tip = fk(bus.q())
        assert np.linalg.norm(tip - [0.2, 0.0, 0.15]) < 0.002
        assert abs(np.linalg.norm(tip - [0.2, 0.0, 0.15]) - data["tip_error"]) < 0.001


def test_json_move_interrupted_prints_one_object(tmp_path: Path) -> None:
    """``armctl move 0.2 0.1 0.2 --speed 0.2 --json --port P``, then Ctrl-C (SIGINT) while the arm moves."""
    config = tmp_path / "user.toml"
    with start_bus("so101") as bus:
        proc = subprocess.Popen(armctl_command("move", "0.2", "0.1", "0.2", "--speed", "0.2", "--json", "--port", bus.port),
                                cwd=outside(config), env=armctl_env(config), text=True,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        try:
            # the arm settles when the bus starts: wait for torque on, then for the move itself
            start = np.array(bus.wait_until(lambda t: all(t["torque_enabled"]), timeout=60)["q"])
            bus.wait_until(lambda t: np.max(np.abs(np.array(t["q"]) - start)) > 0.05, timeout=60)
            proc.send_signal(signal.SIGINT)
            out, err = proc.communicate(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
        assert proc.returncode == 1, (out, err)
        data = one_json_object(out)
        assert data["interrupted"] is True and data["exit_code"] == 1 and "interrupted" in data["error"]
        assert all(bus.truth()["torque_enabled"])  # stopped smoothly, holding


# ------------------------------------------------------------------ a closed stdout
def closed_stdout(config: Path, *args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    """``armctl ARGS | true``: stdout's reader is gone before armctl writes a byte."""
    proc = subprocess.Popen(armctl_command(*args), cwd=outside(config), env=armctl_env(config), text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    assert proc.stdout is not None and proc.stderr is not None
    proc.stdout.close()  # the only reader: every write of armctl's now fails with EPIPE
    err = proc.stderr.read()
    proc.wait(timeout)
    return subprocess.CompletedProcess(proc.args, proc.returncode, "", err)


def test_where_into_a_closed_pipe_exits_quietly(tmp_path: Path) -> None:
    """``armctl where --port P | true``: no BrokenPipeError traceback, exit 0 (the run's code)."""
    with start_bus("koch") as bus:
        r = closed_stdout(tmp_path / "user.toml", "where", "--arm", "koch", "--port", bus.port)
        no_traceback(r.stderr)
        assert r.returncode == 0, r.stderr
        assert r.stderr == ""


def test_move_into_a_closed_pipe_still_moves_and_exits_with_its_code(tmp_path: Path) -> None:
    """``armctl move 0.2 0 0.15 --json --port P | head -c1``: the move completes, exit 0, no traceback."""
    fk = TipFK("so101")
    with start_bus("so101") as bus:
        r = closed_stdout(tmp_path / "user.toml", "move", "0.2", "0", "0.15", "--json", "--port", bus.port)
        no_traceback(r.stderr)
        assert r.returncode == 0, r.stderr
        assert np.linalg.norm(fk(bus.q()) - [0.2, 0.0, 0.15]) < 0.002


# ------------------------------------------------------------------ ik answers what move would do
def test_ik_below_the_floor_is_refused_like_move(tmp_path: Path) -> None:
    """``armctl ik 0.2 0 -0.05``: the goal puts the gripper through the floor: exit 1, as ``move`` does."""
    config = tmp_path / "user.toml"
    ik = run_armctl("ik", "0.2", "0", "-0.05", config=config)
    move = run_armctl("move", "0.2", "0", "-0.05", config=config)
    assert move.returncode == 1 and "floor" in move.stderr, move.stderr
    assert ik.returncode == 1, (ik.stdout, ik.stderr)
    line = ik.stderr.strip()
    assert len(ik.stderr.splitlines()) == 1 and "refusing" in line and "floor" in line, ik.stderr
    assert ik.stdout == ""


def test_ik_on_a_bus_starts_from_the_present_pose_as_move_does(tmp_path: Path) -> None:
    """``armctl ik 0.15 0.1 0.05 --port P --json`` on a bus resting at ``rest``: the joints ``move``
    then reaches in physics, not the solution seeded from ``home``."""
    config = tmp_path / "user.toml"
    names = load_arm("so101").joint_names
    with start_bus("so101") as bus:  # the bus starts at the rest keyframe
        mark = len(bus.goals())
        on_bus = run_armctl("ik", "0.15", "0.1", "0.05", "--port", bus.port, "--json", config=config)
        assert bus.goals(mark) == [] and not any(bus.truth()["torque_enabled"])  # ik only reads
        offline = run_armctl("ik", "0.15", "0.1", "0.05", "--json", config=config)
        assert on_bus.returncode == 0 and offline.returncode == 0, (on_bus.stderr, offline.stderr)
        a, b = one_json_object(on_bus.stdout), one_json_object(offline.stdout)
        assert a["seed"] == "present pose" and b["seed"] == "home keyframe"
        r = run_armctl("move", "0.15", "0.1", "0.05", "--port", bus.port, config=config)
        assert r.returncode == 0, r.stderr
        q = dict(zip(names, bus.q()))
    chain = list(a["joints"])
    q_move = np.array([q[j] for j in chain])
    q_ik = np.array([a["joints"][j] for j in chain])
    q_home = np.array([b["joints"][j] for j in chain])
    assert np.max(np.abs(q_home - q_ik)) > math.radians(20), "this target must tell the two seeds apart"
    assert np.max(np.abs(q_move - q_ik)) < math.radians(3), np.degrees(q_move - q_ik)


# ------------------------------------------------------------------ "moving to" once the plan runs
def test_no_moving_to_for_a_plan_refused_at_torque_on(tmp_path: Path) -> None:
    """``armctl move 0.2 0 0.15 --port P`` with a calibration whose gripper range excludes where the
    gripper rests: torque on refuses (exit 2), and nothing said "moving to"."""
    config = tmp_path / "user.toml"
    config.write_text('[calibration.gripper]\nlower = 0.8\nupper = 1.2\n')  # the gripper rests at 0
    with start_bus("so101") as bus:
        mark = len(bus.goals())
        r = run_armctl("move", "0.2", "0", "0.15", "--port", bus.port, config=config)
        assert r.returncode == 2, (r.stdout, r.stderr)
        assert "gripper" in r.stderr
        assert "moving to" not in r.stdout, r.stdout
        assert bus.goals(mark) == [] and not any(bus.truth()["torque_enabled"])


# ------------------------------------------------------------------ orientation tolerance
def tip_rotation(arm: str, joints: dict[str, float]) -> np.ndarray:
    """R_WE from the model (not from armctl's report) at the chain joints given [rad]."""
    cfg = load_arm(arm)
    chain = Chain.from_mjcf(cfg.mjcf, cfg.tip, cfg.base or None)
    return chain.fk(np.array([joints[j] for j in chain.joint_names]))[:3, :3]


def angle(R1: np.ndarray, R2: np.ndarray) -> float:
    return math.acos(max(-1.0, min(1.0, (float(np.trace(R1.T @ R2)) - 1.0) / 2.0)))


def test_rpy_within_the_default_orientation_tolerance(tmp_path: Path) -> None:
    """``armctl ik 0.25 0.1 0.05 --rpy 0 1.57 0``: the SO-101 reaches it to about 0.02 deg (within the
    default 1 deg), exit 0; the answer's orientation, by the model's FK, is that close."""
    r = run_armctl("ik", "0.25", "0.1", "0.05", "--rpy", "0", "1.57", "0", "--json", config=tmp_path / "user.toml")
    assert r.returncode == 0, r.stderr
    data = one_json_object(r.stdout)
    R_want = Target.parse((0.25, 0.1, 0.05), rpy=(0, 1.57, 0)).rotation
    off = angle(tip_rotation("so101", data["joints"]), R_want)
    assert math.radians(0.001) < off < math.radians(1.0), math.degrees(off)  # not exact, within the tolerance


def test_orientation_tolerance_option_and_setting(tmp_path: Path) -> None:
    """``armctl ik 0.25 0.1 0.05 --rpy 0 1.57 0 --orientation-tolerance 0.001``: 0.02 deg is too far
    (exit 1, naming the tolerance); so is ``orientation_tolerance_deg = 0.001`` in [settings]."""
    args = ["ik", "0.25", "0.1", "0.05", "--rpy", "0", "1.57", "0"]
    r = run_armctl(*args, "--orientation-tolerance", "0.001", config=tmp_path / "user.toml")
    assert r.returncode == 1, (r.stdout, r.stderr)
    assert "tolerance 0.001 deg" in r.stderr and len(r.stderr.splitlines()) == 1, r.stderr
    strict = tmp_path / "strict.toml"
    strict.write_text("[settings]\norientation_tolerance_deg = 0.001\n")
    r = run_armctl(*args, config=strict)
    assert r.returncode == 1 and "tolerance 0.001 deg" in r.stderr, r.stderr
    # the option wins over the setting
    r = run_armctl(*args, "--orientation-tolerance", "2", config=strict)
    assert r.returncode == 0, r.stderr


@pytest.mark.parametrize("value", ["0", "-1", "nan", "181"])
def test_bad_orientation_tolerance_is_refused(value: str, tmp_path: Path) -> None:
    """``armctl ik 0.25 0.1 0.05 --rpy 0 1.57 0 --orientation-tolerance 0``: exit 2, one line."""
    r = run_armctl("ik", "0.25", "0.1", "0.05", "--rpy", "0", "1.57", "0", "--orientation-tolerance", value,
                   config=tmp_path / "user.toml")
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert len(r.stderr.splitlines()) == 1 and "--orientation-tolerance" in r.stderr, r.stderr
    assert "unrecognized" not in r.stderr and "deg" in r.stderr, r.stderr  # the option exists; its value is refused


def test_move_with_rpy_reaches_it_on_the_bus(tmp_path: Path) -> None:
    """``armctl move 0.25 0.1 0.05 --rpy 0 1.57 0 --port P``: once refused as unreachable; the arm goes
    there: in physics the tip within the default 2 mm, its orientation within the default 1 deg."""
    fk = TipFK("so101")
    with start_bus("so101") as bus:
        r = run_armctl("move", "0.25", "0.1", "0.05", "--rpy", "0", "1.57", "0", "--port", bus.port,
                       config=tmp_path / "user.toml")
        assert r.returncode == 0, r.stderr
        q = dict(zip(fk.config.joint_names, bus.q()))
        assert np.linalg.norm(fk(bus.q()) - [0.25, 0.1, 0.05]) < 0.002
        R_want = Target.parse((0.25, 0.1, 0.05), rpy=(0, 1.57, 0)).rotation
        assert angle(tip_rotation("so101", q), R_want) < math.radians(1.0)  # the default tolerance, in physics
