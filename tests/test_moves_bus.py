"""``armctl move`` over ``armctl sim-bus`` ends on its target, judged by the physics, on both arms.

Issue 10, section 2: ``armctl move 0.18 0.05 0.12 --arm koch --port P`` on a
fresh ``armctl sim-bus --arm koch`` ended "target not reached: tip error 2.68
mm", exit 1: the IK put wrist_flex on its limit, where the goal sent (clipped
to the limits) could not lead the servo's sag. Here every move runs the
console script over a bus started as a user starts it, and the tip is taken
from the bus's physics (``truth()["q"]`` through FK), never from what armctl
prints. Speed is measured in benchmarks/moves.py, not here.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from benchmarks.armctl_cli import TipFK, run_armctl
from simbus import sim_bus  # noqa: F401  (the fixture)

from armctl.controller.arm import Arm
from armctl.controller.target import Target
from armctl.controller.trajectory import plan_joint_move

TOLERANCE = 1e-3  # [m] the goal of issue 10: every reachable target within 1.0 mm

# Varied targets in the box x 0.12..0.25, y -0.1..0.1, z 0.05..0.2 m, reachable by both arms;
# the first is the Koch target of the issue.
FRESH = ([0.18, 0.05, 0.12], [0.15, -0.08, 0.07], [0.22, 0.03, 0.18], [0.24, -0.05, 0.06])
CHAINED = ([0.2, -0.06, 0.1], [0.14, 0.02, 0.18], [0.23, 0.08, 0.08])


@pytest.fixture
def config(tmp_path):
    path = tmp_path / "armctl.toml"
    path.write_text("")
    return path


def move(arm: str, port: str, target, config, *extra: str):
    return run_armctl("move", *(str(v) for v in target), "--arm", arm, "--port", port, *extra, config=config)


def physics_error(bus, fk: TipFK, target) -> float:
    """|p_WE - p_WT| [m] from the bus's physics."""
    return float(np.linalg.norm(fk(bus.q()) - np.asarray(target)))


@pytest.mark.parametrize("arm", ["koch", "so101"])
@pytest.mark.parametrize("target", FRESH, ids=lambda t: " ".join(map(str, t)))
def test_a_move_from_a_fresh_bus_ends_within_1_mm(sim_bus, config, arm, target):
    """armctl sim-bus --arm ARM; armctl move X Y Z --arm ARM --port P  (the arm starts at rest)"""
    bus = sim_bus(arm)
    r = move(arm, bus.port, target, config)
    assert r.returncode == 0, r.stderr
    assert physics_error(bus, TipFK(arm), target) < TOLERANCE


@pytest.mark.parametrize("arm", ["koch", "so101"])
def test_chained_moves_on_one_bus_each_end_within_1_mm(sim_bus, config, arm):
    """armctl move X Y Z --arm ARM --port P --json, one target after another on one bus"""
    bus = sim_bus(arm)
    fk = TipFK(arm)
    for target in CHAINED:
        r = move(arm, bus.port, target, config, "--json")
        assert r.returncode == 0, r.stdout + r.stderr
        data = json.loads(r.stdout)
        assert data["reached"] is True
        assert physics_error(bus, fk, target) < TOLERANCE, target


def test_a_loaded_joint_that_ends_short_is_named_in_the_error(sim_bus, config):
    """armctl move 0.2 0 0.1 --arm koch --port P, with a payload on elbow_flex beyond what the
    servo's trim can lead: exit 1, and the error line says which joint is saturated."""
    bus = sim_bus("koch")
    bus.set_load("elbow_flex", 0.18)  # [N·m] pulling the forearm down; the XL330 holds 0.52 at stall
    target = (0.2, 0.0, 0.1)
    r = move("koch", bus.port, target, config)
    assert r.returncode == 1
    line = r.stderr.strip().splitlines()[-1]
    assert line.startswith("armctl: target not reached: tip error ") and "(tolerance 1.0 mm)" in line
    assert "elbow_flex is saturated (its trim at the 5.7 deg maximum)" in line, line
    assert physics_error(bus, TipFK("koch"), target) > TOLERANCE  # it did end short


def test_ik_keeps_the_koch_wrist_off_its_limit_for_the_issue_target():
    """The regression of issue 10: from rest, the Koch's solution for (0.18, 0.05, 0.12) put
    wrist_flex on -1.8 rad, its limit; with room left the feed-forward and trim can act."""
    arm = Arm.load("koch")
    rest = arm.config.keyframe(arm.config.rest)
    plan = arm.plan(Target.parse([0.18, 0.05, 0.12]), rest)
    margin = 0.05 * (arm.upper - arm.lower)
    k = arm.joint_names.index("wrist_flex")
    assert arm.lower[k] + margin[k] - 1e-9 <= plan.goal[k] <= arm.upper[k] - margin[k] + 1e-9
    assert np.linalg.norm(arm.tip_pose(plan.goal)[:3, 3] - [0.18, 0.05, 0.12]) < 1e-4


def test_the_shortfall_names_a_joint_whose_goal_is_clipped_on_its_limit():
    """A real MoveReport from the in-process simulation: the Koch sent to the pose the issue's
    IK chose (wrist_flex on its -1.8 rad limit, its sag feed-forward pointing further down)."""
    arm = Arm.load("koch")
    goal = np.array([0.2709, 0.0279, 0.354, -1.8, 0.0, 0.0])
    k = arm.joint_names.index("wrist_flex")
    assert goal[k] == arm.lower[k] and arm.sag_offset(goal)[k] < 0  # the feed-forward wants beyond the limit
    with arm.open_bus(None, real_time_factor=4.0) as bus:
        bus.torque(True)
        traj = plan_joint_move(bus.read_positions(), goal, arm.limits)
        report = arm.execute(bus, traj)
    assert report.at_limit[k] and report.at_limit.sum() == 1
    why = arm.shortfall(report)
    assert why.startswith(f"wrist_flex is at its lower limit ({math.degrees(arm.lower[k]):.1f} deg) and ends "), why
    assert "the goal sent cannot lead its sag there" in why
