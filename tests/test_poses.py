"""Poses and the moves a user expects (issue 13, section 2), run as a user runs armctl: the console
script over ``armctl sim-bus`` (SO-101: Feetech STS3215; Koch: Dynamixel), judged from the bus's
physics (joint angles through the arm's forward kinematics), "no motion" from its goal log.

- ``armctl pose save NAME`` keeps the present joint angles (gripper included) in the user's file,
  beside the calibration; ``armctl go NAME`` returns there; ``pose list`` / ``pose delete``;
- ``armctl move --joints Q1 ... Qn [--deg]`` reaches those joint angles;
- ``armctl move --relative DX DY DZ [--tool]`` moves the tip by that much, along the base or the
  tool frame's axes;
- bad names, counts and limits: one line, exit 2, nothing sent; an unsafe goal: refused, nothing sent.
"""

from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from benchmarks.armctl_cli import TipFK, run_armctl
from armctl.controller.config import load_arm
from armctl.controller.userconfig import Calibration, load_user_config, write_calibration
from armctl.controller.kinematics import Chain
from armctl.sim.launch import start_bus

TARGETS = {"so101": (0.22, 0.05, 0.12), "koch": (0.13, 0.03, 0.07)}
# somewhere else, in joint space [deg] (gripper last): far from TARGETS, clear of the floor
ELSEWHERE_DEG = {"so101": (20, -20, 10, 30, 15, 10), "koch": (20, -20, 10, 30, 15, 10)}


def one_json_object(stdout: str) -> dict:
    lines = [ln for ln in stdout.splitlines() if ln.strip()]
    assert len(lines) == 1, f"expected one JSON object on one line, got {lines!r}"
    data = json.loads(lines[0])
    assert isinstance(data, dict)
    return data


def one_line(text: str) -> str:
    lines = [ln for ln in text.splitlines() if ln.strip()]
    assert len(lines) == 1, f"expected one line, got {lines!r}"
    return lines[0]


@pytest.mark.parametrize("arm", ["so101", "koch"])
def test_pose_save_then_go_returns_within_1_mm(arm: str, tmp_path: Path) -> None:
    """On ``armctl sim-bus --arm ARM``: ``armctl move X Y Z --port P``, ``armctl pose save p1 --port P --json``,
    ``armctl move --joints 20 -20 10 30 15 10 --deg --port P --json`` (elsewhere), ``armctl go p1 --port P
    --json``: the tip ends within 1 mm of where it was when p1 was saved (physics)."""
    fk = TipFK(arm)
    config = tmp_path / f"{arm}.toml"
    with start_bus(arm) as bus:
        r = run_armctl("move", *map(str, TARGETS[arm]), "--port", bus.port, "--arm", arm, config=config)
        assert r.returncode == 0, r.stderr

        r = run_armctl("pose", "save", "p1", "--port", bus.port, "--arm", arm, "--json", config=config)
        q_saved_true = bus.q()
        assert r.returncode == 0, r.stderr
        saved = one_json_object(r.stdout)
        assert saved["pose"] == "p1" and saved["replaced"] is False and saved["path"] == str(config)
        # in the user's file, every servo joint (the gripper too), as the physics had them
        stored = tomllib.loads(config.read_text())["poses"]["p1"]
        assert list(stored) == list(fk.config.joint_names)
        assert np.max(np.abs(np.array(list(stored.values())) - q_saved_true)) < math.radians(0.5)
        tip_saved = fk(q_saved_true)

        r = run_armctl("move", "--joints", *map(str, ELSEWHERE_DEG[arm]), "--deg", "--port", bus.port, "--arm", arm,
                       "--json", config=config)
        assert r.returncode == 0, r.stderr
        assert one_json_object(r.stdout)["reached"] is True
        q = bus.q()
        assert np.max(np.abs(q - np.radians(ELSEWHERE_DEG[arm]))) < math.radians(1.0), np.degrees(q)
        assert np.linalg.norm(fk(q) - tip_saved) > 0.03  # really elsewhere

        r = run_armctl("go", "p1", "--port", bus.port, "--arm", arm, "--json", config=config)
        assert r.returncode == 0, r.stderr
        went = one_json_object(r.stdout)
        assert went["kind"] == "pose" and went["reached"] is True
        q_end = bus.q()
        assert np.linalg.norm(fk(q_end) - tip_saved) < 0.001, f"{np.linalg.norm(fk(q_end) - tip_saved) * 1000:.2f} mm"
        g = fk.config.joint_names.index("gripper")
        assert abs(q_end[g] - q_saved_true[g]) < math.radians(1.0)  # the gripper went back too


@pytest.mark.parametrize("arm", ["so101", "koch"])
def test_move_relative_in_the_base_and_the_tool_frame(arm: str, tmp_path: Path) -> None:
    """On ``armctl sim-bus --arm ARM``: ``armctl move X --port P Y Z``, ``armctl move --relative 0 0.02 -0.02
    --port P``, ``armctl move --relative 0.015 0 0 --tool --port P --json``: each ends (physics) where the
    offset from the tip before it puts it, along the world axes, then the tip frame's."""
    config = load_arm(arm)
    chain = Chain.from_mjcf(config.mjcf, config.tip, config.base or None)
    names = list(config.joint_names)
    index = np.array([names.index(j) for j in chain.joint_names])

    def X(q: np.ndarray) -> np.ndarray:
        return chain.fk(q[index])

    user = tmp_path / f"{arm}.toml"
    with start_bus(arm) as bus:
        x, y, z = map(str, TARGETS[arm])
        r = run_armctl("move", x, "--port", bus.port, y, z, "--arm", arm, config=user)  # X Y Z around an option
        assert r.returncode == 0, r.stderr
        start = X(bus.q())
        assert np.linalg.norm(start[:3, 3] - TARGETS[arm]) < 0.002
        r = run_armctl("move", "--relative", "0", "0.02", "-0.02", "--port", bus.port, "--arm", arm, config=user)
        assert r.returncode == 0, r.stderr
        after = X(bus.q())
        assert np.linalg.norm(after[:3, 3] - (start[:3, 3] + [0.0, 0.02, -0.02])) < 0.001

        d_E = np.array([0.015, 0.0, 0.0])
        r = run_armctl("move", "--relative", *map(str, d_E), "--tool", "--port", bus.port, "--arm", arm, "--json",
                       config=user)
        assert r.returncode == 0, r.stderr
        data = one_json_object(r.stdout)
        assert data["frame"] == "tool" and data["reached"] is True
        want = after[:3, 3] + after[:3, :3] @ d_E  # p_WT = p_WE + R_WE d_E, from the physics before the move
        end = X(bus.q())[:3, 3]
        assert np.linalg.norm(end - want) < 0.001, f"{np.linalg.norm(end - want) * 1000:.2f} mm"
        assert np.linalg.norm(end - (after[:3, 3] + d_E)) > 0.003  # the tool frame is not the base's here


def test_bad_names_counts_and_limits_exit_2_and_nothing_moves(tmp_path: Path) -> None:
    """On ``armctl sim-bus --arm so101``: ``armctl go nowhere``, ``armctl pose save home``, ``armctl pose save
    2nd``, ``armctl move --joints 0 0 0``, ``armctl move --joints 0 0 0 0 0 120 --deg``, ``armctl pose delete
    nowhere``, ``armctl go far`` (a saved pose outside the limits), with ``--port P``: one line each, exit 2,
    no goal on the wire."""
    config = tmp_path / "so101.toml"
    names = " ".join(load_arm("so101").joint_names)
    with start_bus("so101") as bus:
        cases = [
            (["go", "nowhere"], ["no pose or keyframe 'nowhere'", "saved poses: none", "keyframes: home, rest"]),
            (["pose", "save", "home"], ["'home'", "keyframe"]),
            (["pose", "save", "2nd"], ["'2nd'", "simple identifier"]),
            (["move", "--joints", "0", "0", "0"], ["6 values", names, "got 3"]),
            (["move", "--joints", "0", "0", "0", "0", "0", "120", "--deg"],
             ["gripper = +120.0 deg", "outside its limits -10.0 to +100.0 deg"]),
        ]
        for args, says in cases:
            r = run_armctl(*args, "--port", bus.port, config=config)
            line = one_line(r.stderr)
            assert r.returncode == 2, (args, r.stdout, line)
            assert all(s in line for s in says), (args, line)
        r = run_armctl("pose", "delete", "nowhere", config=config)
        assert r.returncode == 2 and "no saved pose 'nowhere'" in one_line(r.stderr)
        # a pose saved before the calibration narrowed a limit: named, not clipped, not moved to
        stale = tmp_path / "stale.toml"
        stale.write_text('arm = "so101"\n[poses.far]\n' + "".join(f"{j} = {3.0 if j == 'gripper' else 0.0}\n"
                                                               for j in names.split()))
        r = run_armctl("go", "far", "--port", bus.port, config=stale)
        line = one_line(r.stderr)
        assert r.returncode == 2 and "pose far" in line and "gripper = +171.9 deg is outside its limits" in line, line
        assert bus.goals() == []
        assert "poses" not in tomllib.loads(config.read_text() or "")


def test_unsafe_goals_are_refused_before_torque_on(tmp_path: Path) -> None:
    """On ``armctl sim-bus --arm so101``: ``armctl move --joints 0 1.7 0 1.6 0 0 --port P`` (into the floor)
    and ``armctl go down --port P`` (the same, saved in the user's file): refused naming the collision,
    exit 1, no goal on the wire, torque still off."""
    config = tmp_path / "so101.toml"
    names = load_arm("so101").joint_names
    down = dict(zip(names, (0.0, 1.7, 0.0, 1.6, 0.0, 0.0)))
    config.write_text('arm = "so101"\n[poses.down]\n' + "".join(f"{k} = {v}\n" for k, v in down.items()))
    with start_bus("so101") as bus:
        for args in (["move", "--joints", *map(str, down.values())], ["go", "down"]):
            r = run_armctl(*args, "--port", bus.port, config=config)
            assert r.returncode == 1, (args, r.stderr)
            assert "refusing to move" in one_line(r.stderr) and "floor" in r.stderr
        assert bus.goals() == []
        assert not any(bus.truth()["torque_enabled"])


def test_poses_live_beside_the_calibration_and_survive_its_rewrite(tmp_path: Path) -> None:
    """``armctl pose save p1`` (the simulation: its start pose, the home keyframe), ``armctl pose list
    --json``, ``armctl pose delete p1 --json`` in a user file with a calibration and settings: both stay;
    a calibration written afterwards keeps the poses."""
    config = tmp_path / "so101.toml"
    config.write_text('arm = "so101"\n[calibration.shoulder_pan]\nzero_ticks = 2000\ndirection = 1\n'
                      '[settings]\nrate_hz = 50.0\n')
    arm = load_arm("so101")
    r = run_armctl("pose", "save", "p1", config=config)
    assert r.returncode == 0, r.stderr
    assert str(config) in r.stdout and "home keyframe" in r.stdout  # where it is kept, and what was saved
    user = load_user_config("so101", config)
    assert user.calibration["shoulder_pan"].zero_ticks == 2000 and user.settings.rate_hz == 50.0
    assert np.allclose([user.poses["p1"][j] for j in arm.joint_names], arm.keyframe("home"), atol=1e-3)

    listed = one_json_object(run_armctl("pose", "list", "--json", config=config).stdout)
    assert list(listed["poses"]) == ["p1"] and listed["keyframes"] == ["home", "rest"]

    write_calibration(config, "so101", Calibration({"shoulder_pan": {"zero_ticks": 2100, "direction": 1}}))
    user = load_user_config("so101", config)
    assert user.calibration["shoulder_pan"].zero_ticks == 2100 and "p1" in user.poses

    r = run_armctl("pose", "delete", "p1", "--json", config=config)
    assert r.returncode == 0 and one_json_object(r.stdout)["deleted"] == "p1"
    user = load_user_config("so101", config)
    assert user.poses == {} and user.calibration["shoulder_pan"].zero_ticks == 2100 and user.settings.rate_hz == 50.0


@pytest.mark.parametrize("text, says", [
    ("[poses.2x]\nshoulder_pan = 0.0\n", "[poses.2x]: a pose name must be a simple identifier"),
    ("[poses.a]\nshoulder_pan = 'x'\n", "[poses.a] key 'shoulder_pan': expected a number, got a string"),
    ("[poses.a]\nshoulder_pan = nan\n", "[poses.a] key 'shoulder_pan': expected a finite number"),
    ("poses = 3\n", "key 'poses': expected tables [poses.<name>], got an integer 3"),
])
def test_a_bad_pose_in_the_user_file_is_named(tmp_path: Path, text: str, says: str) -> None:
    """``armctl pose list`` with a hand-edited user file: exit 2, one line naming the file, the table and the key."""
    config = tmp_path / "so101.toml"
    config.write_text(text)
    r = run_armctl("pose", "list", config=config)
    line = one_line(r.stderr)
    assert r.returncode == 2 and str(config) in line and says in line, line


def test_a_pose_of_other_joints_is_named_before_anything_moves(tmp_path: Path) -> None:
    """``armctl go p1`` with a pose that lacks the gripper (hand-edited): exit 2 naming the joint and the remedy."""
    config = tmp_path / "so101.toml"
    names = [j for j in load_arm("so101").joint_names if j != "gripper"]
    config.write_text("[poses.p1]\n" + "".join(f"{j} = 0.0\n" for j in names))
    r = run_armctl("go", "p1", config=config)
    line = one_line(r.stderr)
    assert r.returncode == 2 and "[poses.p1]: no value for gripper" in line and "armctl pose save p1" in line, line
