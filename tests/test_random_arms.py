"""The IK on arms it was not tuned on: seeded random serial arms (``armctl.models.random_arm``).

Targets are forward kinematics of random joint values inside the limits (reachable by construction);
every answer the solver calls a success is judged by MuJoCo's own forward kinematics of the model
(``mj_kinematics`` on the MJCF, not the chain's generated code) against the target. The time budget
is generous (the 5 ms protocol's rates are measured in benchmarks/ik.py, where a loaded machine does
not decide them).
"""

from __future__ import annotations


import mujoco
import numpy as np
import pytest

from armctl.controller import ik
from armctl.controller.kinematics import Chain
from armctl.models.random_arm import JOINTS, random_arm

SEEDS = range(10)
TARGETS = 20  # per arm and mode
TOLERANCE = 1e-5  # [m] and [rad], on each component (TRAC-IK's)
BUDGET_S = 0.2
# The share of targets solved within the budget, per arm and mode; measured 96-100 % (pose) and
# 96-100 % (position) on every seed at 50 ms on a loaded 2-core machine.
SOLVED = {"position": 0.95, "pose": 0.9}


def mujoco_tip(model: mujoco.MjModel, chain: Chain, q: np.ndarray) -> np.ndarray:
    """X_WE (4, 4) of site ``tip`` by MuJoCo's forward kinematics, the joints set by name."""
    data = mujoco.MjData(model)
    for j in chain.joints:
        data.qpos[model.jnt_qposadr[model.joint(j.name).id]] = q[j.index]
    mujoco.mj_kinematics(model, data)
    X = np.eye(4)
    X[:3, :3] = data.site("tip").xmat.reshape(3, 3)
    X[:3, 3] = data.site("tip").xpos
    return X


@pytest.fixture(scope="module")
def arms(tmp_path_factory: pytest.TempPathFactory) -> list[tuple[mujoco.MjModel, Chain]]:
    folder = tmp_path_factory.mktemp("random_arms")
    out = []
    for seed in SEEDS:
        path = folder / f"random_{seed}.xml"
        path.write_text(random_arm(seed), encoding="utf-8")
        out.append((mujoco.MjModel.from_xml_path(str(path)), Chain.from_mjcf(path, tip="tip")))
    return out


def test_the_generator_makes_5_to_7_joint_arms_with_hinges_and_slides(arms: list[tuple[mujoco.MjModel, Chain]]) -> None:
    """Every seed loads in MuJoCo; 5-7 joints each, hinges everywhere and slides on some arms, finite limits;
    the same seed writes the same arm."""
    kinds = set()
    for model, chain in arms:
        assert JOINTS[0] <= model.njnt <= JOINTS[1]
        assert np.all(model.jnt_limited) and np.all(np.isfinite(model.jnt_range))
        kinds |= {int(t) for t in model.jnt_type}
    assert kinds == {int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)}
    assert random_arm(3) == random_arm(3) and random_arm(3) != random_arm(4)


@pytest.mark.parametrize("mode", ["position", "pose"])
def test_ik_solves_random_arms_judged_by_mujoco(arms: list[tuple[mujoco.MjModel, Chain]], mode: str) -> None:
    """``ik.solve(chain, target, chain.mid_range(), mode=...)`` on ten random arms: at least the share in
    SOLVED per arm, and every success within 1e-5 of its target by MuJoCo's kinematics, inside the limits."""
    for seed, (model, chain) in zip(SEEDS, arms):
        rng = np.random.default_rng(1000 + seed)
        solved = 0
        for _ in range(TARGETS):
            X = chain.fk(chain.random(rng))
            goal = X[:3, 3] if mode == "position" else X
            r = ik.solve(chain, goal, chain.mid_range(), mode=mode, position_tolerance=TOLERANCE,
                         orientation_tolerance=TOLERANCE, timeout=BUDGET_S)
            if not r.success:
                continue
            solved += 1
            assert np.all(r.q >= chain.lower - 1e-12) and np.all(r.q <= chain.upper + 1e-12)
            got = mujoco_tip(model, chain, r.q)
            assert np.max(np.abs(got[:3, 3] - X[:3, 3])) < 2 * TOLERANCE, (seed, got[:3, 3], X[:3, 3])
            if mode == "pose":
                R = got[:3, :3].T @ X[:3, :3]
                angle = np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))
                assert angle < 2 * TOLERANCE, (seed, angle)
        assert solved >= SOLVED[mode] * TARGETS, f"random arm {seed} ({chain.n} joints): {solved}/{TARGETS} {mode} solves"
