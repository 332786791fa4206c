"""World vs base frame: an arm whose base body is mounted away from the world's origin, and turned,
reaches the world point it is given.

``Arm`` takes targets and gives tip poses in the world frame W (the MJCF's, the simulation's, a
scene's); its chain works in the base frame B. The mounted arm is the shipped arm with its base
body placed at ``MOUNT_P`` turned ``MOUNT_YAW`` about z (written from the shipped MJCF and arm.toml,
so the arm's facts have one source). Tips are judged in W by MuJoCo's own forward kinematics
(``mj_kinematics`` on the mounted model) of the physics' joint angles, never by armctl's chain.
Regression: ``Arm`` passed world targets to its base-frame chain, and the tip ended ~0.1 m away.
"""

from __future__ import annotations

import json
import math
import re
import time
from pathlib import Path

import mujoco
import numpy as np
import pytest

from armctl import models
from armctl.controller.arm import Arm
from armctl.controller.config import load_arm
from armctl.controller.target import Target
from armctl.controller.userconfig import load_user_config
from armctl.sim.launch import start_bus
from benchmarks.armctl_cli import run_armctl

MOUNT_P = np.array([0.1, -0.05, 0.02])  # p_WB [m]
MOUNT_YAW = math.radians(30.0)  # R_WB: about the world's z [rad]


def mount() -> np.ndarray:
    """X_WB of the mounted base, shape (4, 4)."""
    c, s = math.cos(MOUNT_YAW), math.sin(MOUNT_YAW)
    X = np.eye(4)
    X[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    X[:3, 3] = MOUNT_P
    return X


def mounted(arm: str, folder: Path) -> Path:
    """The shipped ``arm`` with its base body at the mount, in ``folder``: the arm.toml path."""
    src = models.arm_dir(arm)
    toml = (src / "arm.toml").read_text()
    mjcf = re.search(r'^mjcf = "([^"]+)"', toml, re.M).group(1)  # type: ignore[union-attr]
    xml = (src / mjcf).read_text()
    body = '<body name="base" childclass="link">'
    assert xml.count(body) == 1, "the base body as the shipped models write it"
    quat = f"{math.cos(MOUNT_YAW / 2)!r} 0 0 {math.sin(MOUNT_YAW / 2)!r}"
    xml = xml.replace(body, f'<body name="base" childclass="link" pos="{" ".join(map(repr, MOUNT_P.tolist()))}" quat="{quat}">')
    folder.mkdir()
    (folder / mjcf).write_text(xml)
    toml, n = re.subn(r'^base = ""', 'base = "base"', toml, flags=re.M)
    assert n == 1
    (folder / "arm.toml").write_text(toml)
    return folder / "arm.toml"


class WorldTip:
    """p_WE [m] of the mounted arm's tip site by MuJoCo's FK of joint angles in arm.toml order."""

    def __init__(self, arm_toml: Path) -> None:
        self.config = load_arm(arm_toml)
        self.model = mujoco.MjModel.from_xml_path(str(self.config.mjcf))
        self.data = mujoco.MjData(self.model)
        self.adr = [int(self.model.joint(j).qposadr[0]) for j in self.config.joint_names]
        self.site = self.model.site(self.config.tip).id

    def __call__(self, q: np.ndarray) -> np.ndarray:
        self.data.qpos[:] = self.model.qpos0
        self.data.qpos[self.adr] = q
        mujoco.mj_kinematics(self.model, self.data)
        return self.data.site_xpos[self.site].copy()

    def rotation(self, q: np.ndarray) -> np.ndarray:
        """R_WE, shape (3, 3), at q."""
        self(q)
        return self.data.site_xmat[self.site].reshape(3, 3).copy()


def world_target(arm_toml: Path) -> np.ndarray:
    """The arm's example target (a point in front of it, in its own frame) carried into the world."""
    p_B = np.array(load_arm(arm_toml).example_target, dtype=float)
    return (mount() @ np.append(p_B, 1.0))[:3]


@pytest.mark.parametrize("arm", ["so101", "koch"])
def test_mounted_arm_solves_world_targets_and_reports_world_tip_poses(arm: str, tmp_path: Path) -> None:
    path = mounted(arm, tmp_path / arm)
    a = Arm(load_arm(path), load_user_config(arm, tmp_path / "none.toml", missing_ok=True))
    tip = WorldTip(path)
    np.testing.assert_allclose(a.X_WB, mount(), atol=1e-12)
    rng = np.random.default_rng(3)
    for _ in range(20):  # tip_pose is X_WE
        q = rng.uniform(a.lower, a.upper)
        np.testing.assert_allclose(a.tip_pose(q)[:3, 3], tip(q), atol=1e-9)
    home = a.config.keyframe(a.config.home)
    target = world_target(path)
    plan = a.plan(Target.parse(target), home)
    assert np.linalg.norm(tip(plan.goal) - target) < 1e-4
    # a tip position and tool direction asked in W, from a configuration MuJoCo puts there, are met in W
    q = a.clipped(a.config.keyframe(a.config.home) + rng.uniform(-0.3, 0.3, len(home)))[0]
    p, d = tip(q), tip.rotation(q) @ np.array(a.config.tool_axis)
    result, mode = a.solve(Target.parse(p, axis=d), a.chain_q(home))
    assert result.success and mode == "axis"
    q_found = a.bus_q(result.q, home)
    assert np.linalg.norm(tip(q_found) - p) < 1e-4
    assert math.acos(min(1.0, float((tip.rotation(q_found) @ np.array(a.config.tool_axis)) @ d))) < 1e-3


@pytest.mark.parametrize("arm", ["so101", "koch"])
def test_move_of_a_mounted_arm_reaches_the_world_target_in_physics(arm: str, tmp_path: Path) -> None:
    """``armctl sim-bus --arm mounted/arm.toml`` and ``armctl move X Y Z --arm mounted/arm.toml``:
    the physics' tip ends on X Y Z in the world, and ``armctl where --json`` reports it there."""
    path = mounted(arm, tmp_path / arm)
    tip = WorldTip(path)
    target = world_target(path)
    config = tmp_path / "none.toml"
    with start_bus(str(path)) as bus:
        r = run_armctl("move", *map(str, target), "--port", bus.port, "--arm", str(path), config=config)
        assert r.returncode == 0, r.stderr
        time.sleep(0.2)
        assert np.linalg.norm(tip(bus.q()) - target) < 0.002
        w = run_armctl("where", "--port", bus.port, "--arm", str(path), "--json", config=config)
        assert w.returncode == 0, w.stderr
        assert np.linalg.norm(np.array(json.loads(w.stdout)["tip"]) - tip(bus.q())) < 0.001
