"""Chains from MuJoCo models: FK against MuJoCo's own kinematics, Jacobians against
finite differences and mj_jacSite/mj_jacBody, limits, coordinates, and misuse."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import mujoco
import numpy as np
import pytest

from armctl import models
from armctl.controller.chain_kernel import rotvec_terms
from armctl.controller.chain_model import JointKind
from armctl.controller.kinematics import Chain
from armctl.models.errors import ModelError
from tests.conftest import MENAGERIE_ARMS

TEST_MODELS = Path(__file__).parent / "models"
MIXED = TEST_MODELS / "mixed_tree.xml"
URDF = TEST_MODELS / "two_link_urdf.xml"


def shipped_arms() -> list[tuple[str, Path, str, str | None]]:
    """(name, MJCF path, tip, base) of every arm in models/ (from its arm.toml)."""
    out = []
    for name in models.available():
        folder = models.arm_dir(name)
        arm = tomllib.loads((folder / "arm.toml").read_text())["arm"]
        out.append((name, folder / arm["mjcf"], arm["tip"], arm.get("base") or None))
    return out


SHIPPED = shipped_arms()


def chain_cases() -> list:
    """Every chain the FK/Jacobian tests run on: shipped arms, Menagerie arms, test models."""
    cases = [pytest.param(("file", path, tip, base), id=name) for name, path, tip, base in SHIPPED]
    cases += [pytest.param(("shared", file, tip, None), id=name) for name, (file, tip) in MENAGERIE_ARMS.items()]
    cases += [
        pytest.param(("file", MIXED, ("left_tip", "right_tip"), None), id="mixed-two-tips"),
        pytest.param(("file", MIXED, "right_tip", "link1"), id="mixed-base-link1"),
        pytest.param(("file", MIXED, "left_hand", "cart"), id="mixed-body-tip"),
        pytest.param(("file", URDF, "l2", None), id="urdf"),
    ]
    return cases


@pytest.fixture(params=chain_cases())
def chain(request: pytest.FixtureRequest) -> Chain:
    where, path, tip, base = request.param
    if where == "shared":
        path = request.getfixturevalue("shared_arms") / path
    return Chain.from_mjcf(path, tip, base)


def mujoco_pose(model: mujoco.MjModel, data: mujoco.MjData, name: str) -> np.ndarray:
    """X_WE of a site (or else a body) from MuJoCo's data after mj_kinematics."""
    X = np.eye(4)
    site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, name)
    if site >= 0:
        X[:3, :3], X[:3, 3] = data.site_xmat[site].reshape(3, 3), data.site_xpos[site]
    else:
        body = model.body(name).id
        X[:3, :3], X[:3, 3] = data.xmat[body].reshape(3, 3), data.xpos[body]
    return X


def base_pose(chain: Chain, data: mujoco.MjData) -> np.ndarray:
    X = np.eye(4)
    if chain.base:
        b = chain.model.body(chain.base).id
        X[:3, :3], X[:3, 3] = data.xmat[b].reshape(3, 3), data.xpos[b]
    return X


def rotation_log(R: np.ndarray) -> np.ndarray:
    quat, vel = np.empty(4), np.empty(3)
    mujoco.mju_mat2Quat(quat, R.ravel())
    mujoco.mju_quat2Vel(vel, quat, 1.0)
    return vel


# ---- FK and Jacobian ----------------------------------------------------------------------
def test_fk_equals_mujoco_for_random_q(chain: Chain) -> None:
    rng = np.random.default_rng(7)
    model = chain.model
    data = mujoco.MjData(model)
    for _ in range(50):
        q = chain.random(rng)
        # Other joints (grippers, joints above the base) anywhere: they must not matter.
        qpos = chain.qpos(q, model.qpos0 + rng.uniform(-0.3, 0.3, model.nq))
        data.qpos[:] = qpos
        mujoco.mj_kinematics(model, data)
        X_WB = base_pose(chain, data)
        for tip in chain.tips:
            X_BE = np.linalg.inv(X_WB) @ mujoco_pose(model, data, tip)
            np.testing.assert_allclose(chain.fk(q, tip), X_BE, atol=1e-12)


def test_jacobian_equals_finite_differences(chain: Chain) -> None:
    rng = np.random.default_rng(8)
    h = 1e-6
    for _ in range(10):
        q = chain.clip(chain.random(rng) * 0.95)  # keep q +- h away from a ball's cone edge
        for tip in chain.tips:
            X = chain.fk(q, tip)
            numeric = np.zeros((6, chain.n))
            for i in range(chain.n):
                dq = np.zeros(chain.n)
                dq[i] = h
                Xp, Xm = chain.fk(q + dq, tip), chain.fk(q - dq, tip)
                numeric[:3, i] = (Xp[:3, 3] - Xm[:3, 3]) / (2 * h)
                # angular velocity, B-aligned: log(R(q + h) R(q)^T) / h
                numeric[3:, i] = (rotation_log(Xp[:3, :3] @ X[:3, :3].T) - rotation_log(Xm[:3, :3] @ X[:3, :3].T)) / (2 * h)
            np.testing.assert_allclose(chain.jacobian(q, tip), numeric, atol=1e-7)


def test_jacobian_equals_mujoco(chain: Chain) -> None:
    model = chain.model
    data = mujoco.MjData(model)
    rng = np.random.default_rng(9)
    for _ in range(10):
        q = chain.random(rng)
        data.qpos[:] = chain.qpos(q)
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        R_WB = base_pose(chain, data)[:3, :3]
        # MuJoCo's ball columns are angular velocity in the joint's child frame; the chain's are
        # derivatives in the rotation vector r, related by the right Jacobian: J_r(r) = J_l(r)^T.
        to_q = []
        for joint in chain.joints:
            dof = int(model.jnt_dofadr[model.joint(joint.name).id])
            if joint.kind is JointKind.BALL:
                J_l = np.reshape(rotvec_terms(*q[joint.index : joint.index + 3])[9:], (3, 3))
                to_q.append((list(range(dof, dof + 3)), J_l.T))
            else:
                to_q.append(([dof], np.eye(1)))
        for tip in chain.tips:
            jp, jr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
            site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, tip)
            if site >= 0:
                mujoco.mj_jacSite(model, data, jp, jr, site)
            else:
                mujoco.mj_jacBody(model, data, jp, jr, model.body(tip).id)
            # MuJoCo's Jacobian is world-aligned; the chain's is aligned with its base.
            J_mj = np.vstack([R_WB.T @ jp, R_WB.T @ jr])
            expected = np.hstack([J_mj[:, dofs] @ M for dofs, M in to_q])
            np.testing.assert_allclose(chain.jacobian(q, tip), expected, atol=1e-12)


def test_kernels_agree_with_the_array_interface(chain: Chain) -> None:
    q = chain.random(np.random.default_rng(10))
    for k, tip in enumerate(chain.tips):
        pose, rows = chain.kernel_fkjac(q.tolist())[k]
        assert pose == chain.kernel_fk(q.tolist())[k]
        X = chain.fk(q, tip)
        np.testing.assert_array_equal(np.reshape(pose[:9], (3, 3)), X[:3, :3])
        np.testing.assert_array_equal(pose[9:], X[:3, 3])
        np.testing.assert_array_equal(np.array(rows), chain.jacobian(q, tip))


def test_branch_jacobians_have_zero_columns_for_the_other_branch() -> None:
    chain = Chain.from_mjcf(MIXED, ("left_tip", "right_tip"))
    q = chain.random(np.random.default_rng(11))
    J_left, J_right = chain.jacobian(q, "left_tip"), chain.jacobian(q, "right_tip")
    left_only = [i for i in range(chain.n) if i not in chain.tip_dofs("right_tip")]
    right_only = [i for i in range(chain.n) if i not in chain.tip_dofs("left_tip")]
    assert left_only and right_only
    assert np.all(J_right[:, left_only] == 0.0) and np.all(J_left[:, right_only] == 0.0)
    assert np.all(np.abs(J_left[:, left_only]).sum(axis=0) > 0)


# ---- planar2: the lecture's closed form ------------------------------------------------------
def test_planar2_fk_equals_the_closed_form() -> None:
    if "planar2" not in models.available():
        pytest.skip("models/planar2 not present")
    _, path, tip, base = next(a for a in SHIPPED if a[0] == "planar2")
    chain = Chain.from_mjcf(path, tip, base)
    l1, l2 = 0.3, 0.2
    rng = np.random.default_rng(12)
    for _ in range(200):
        t1, t2 = chain.random(rng)
        p = chain.fk([t1, t2])[:3, 3]
        expected = (l1 * math.cos(t1) + l2 * math.cos(t1 + t2), 0.0, l1 * math.sin(t1) + l2 * math.sin(t1 + t2))
        np.testing.assert_allclose(p, expected, atol=1e-12)


# ---- limits and coordinates ----------------------------------------------------------------------
def test_limits_are_the_mjcf_ranges_and_ball_cones() -> None:
    chain = Chain.from_mjcf(MIXED, ("left_tip", "right_tip"))
    assert chain.joint_names == ("rail", "tilt", "wrist", "left_hinge", "left_ball", "right_hinge", "right_slide")
    assert [j.kind for j in chain.joints] == [JointKind.SLIDE, JointKind.HINGE, JointKind.BALL, JointKind.HINGE,
                                              JointKind.BALL, JointKind.HINGE, JointKind.SLIDE]  # fmt: skip
    assert chain.n == 11
    np.testing.assert_allclose(chain.lower, [-0.3, -2, -1.2, -1.2, -1.2, -1.5, -math.pi, -math.pi, -math.pi, -1.0, 0.0])
    np.testing.assert_allclose(chain.upper, [0.4, 2.5, 1.2, 1.2, 1.2, 1.5, math.pi, math.pi, math.pi, 2.0, 0.1])
    assert chain.joints[2].cone == pytest.approx(1.2) and chain.joints[4].cone == pytest.approx(math.pi)
    with pytest.raises(ValueError):
        chain.lower[0] = 0.0  # read-only


def test_unlimited_hinges_report_infinite_limits(tmp_path: Path) -> None:
    xml = tmp_path / "free_hinge.xml"
    xml.write_text(
        '<mujoco><worldbody><body><joint name="spin" axis="0 0 1"/><geom size="0.1"/>'
        '<site name="tip" pos="0.2 0 0"/></body></worldbody></mujoco>'
    )
    chain = Chain.from_mjcf(xml, "tip")
    assert chain.lower[0] == -math.inf and chain.upper[0] == math.inf
    assert chain.mid_range().tolist() == [0.0]
    q = chain.random(np.random.default_rng(0))
    assert -math.pi <= q[0] <= math.pi


def test_random_configurations_are_within_limits_and_clip_projects() -> None:
    chain = Chain.from_mjcf(MIXED, ("left_tip", "right_tip"))
    rng = np.random.default_rng(13)
    for _ in range(200):
        assert chain.within_limits(chain.random(rng))
    wild = rng.uniform(-5, 5, chain.n)
    assert not chain.within_limits(wild)
    clipped = chain.clip(wild)
    assert chain.within_limits(clipped, tol=1e-12)
    assert np.linalg.norm(clipped[2:5]) <= 1.2 + 1e-12  # the ball's cone


def test_qpos_round_trip_and_ball_quaternions() -> None:
    chain = Chain.from_mjcf(MIXED, ("left_tip", "right_tip"))
    rng = np.random.default_rng(14)
    for _ in range(20):
        q = chain.random(rng)
        qpos = chain.qpos(q)
        np.testing.assert_allclose(chain.q_from_qpos(qpos), q, atol=1e-12)
        adr = chain.model.jnt_qposadr[chain.model.joint("wrist").id]
        angle = np.linalg.norm(q[2:5])
        assert qpos[adr] == pytest.approx(math.cos(angle / 2))  # w-x-y-z, MuJoCo's order


def test_mid_range_is_the_middle_of_the_limits(shared_arms: Path) -> None:
    chain = Chain.from_mjcf(shared_arms / "panda_menagerie.xml", "hand")
    np.testing.assert_allclose(chain.mid_range(), (chain.lower + chain.upper) / 2)
    assert chain.joint_names == tuple(f"joint{i}" for i in range(1, 8))  # fingers are not on the chain


# ---- misuse --------------------------------------------------------------------------------------
def test_unknown_tip_lists_the_valid_names() -> None:
    with pytest.raises(ModelError, match=r"unknown tip 'nose'; sites: left_tip, right_tip; bodies: world, mount"):
        Chain.from_mjcf(MIXED, "nose")


def test_unknown_base_lists_the_bodies() -> None:
    with pytest.raises(ModelError, match=r"unknown base body 'plinth'; bodies: world, mount, cart"):
        Chain.from_mjcf(MIXED, "left_tip", base="plinth")


def test_tip_not_below_base() -> None:
    with pytest.raises(ModelError, match="tip 'left_tip' is not below base body 'right'"):
        Chain.from_mjcf(MIXED, "left_tip", base="right")


def test_no_joints_between_base_and_tip() -> None:
    with pytest.raises(ModelError, match="no joints between base 'left_hand' and tip 'left_tip'"):
        Chain.from_mjcf(MIXED, "left_tip", base="left_hand")


def test_missing_or_broken_model_file(tmp_path: Path) -> None:
    with pytest.raises(ModelError, match="model file not found"):
        Chain.from_mjcf(tmp_path / "none.xml", "tip")
    bad = tmp_path / "bad.xml"
    bad.write_text("<mujoco><worldbody><body><joint type='hinge'/></worldbody></mujoco>")
    with pytest.raises(ModelError, match="cannot load model"):
        Chain.from_mjcf(bad, "tip")


def test_free_joint_needs_a_base_below_it(tmp_path: Path) -> None:
    xml = tmp_path / "floating.xml"
    xml.write_text(
        '<mujoco><worldbody><body name="torso"><freejoint name="float"/><geom size="0.1"/>'
        '<body name="arm"><joint name="shoulder" axis="0 1 0"/><geom size="0.05"/>'
        '<site name="hand" pos="0.3 0 0"/></body></body></worldbody></mujoco>'
    )
    with pytest.raises(ModelError, match="free joint 'float' on the chain"):
        Chain.from_mjcf(xml, "hand")
    chain = Chain.from_mjcf(xml, "hand", base="torso")
    assert chain.joint_names == ("shoulder",)
    np.testing.assert_allclose(chain.fk([0.0])[:3, 3], [0.3, 0, 0])


@pytest.mark.parametrize("q", [[0.1, 0.2], [0.1] * 12, [[0.0] * 11], [math.nan] * 11, [math.inf] + [0.0] * 10])
def test_bad_q_raises_value_error_naming_it(q: list) -> None:
    chain = Chain.from_mjcf(MIXED, ("left_tip", "right_tip"))
    with pytest.raises(ValueError, match=r"^q must"):
        chain.fk(q)
    with pytest.raises(ValueError, match=r"^q must"):
        chain.jacobian(q)


def test_unknown_tip_of_a_chain() -> None:
    chain = Chain.from_mjcf(MIXED, ("left_tip", "right_tip"))
    with pytest.raises(ModelError, match="unknown tip 'mid'; this chain's tips: left_tip, right_tip"):
        chain.fk(np.zeros(chain.n), tip="mid")


def test_base_pose_carries_the_base_frame_chain_into_the_world() -> None:
    """``base_pose()`` is X_WB (here a turned, offset mount), so ``base_pose() @ fk(q)`` is the tip's
    world pose as MuJoCo computes it; identity for a chain that starts at the world."""
    chain = Chain.from_mjcf(MIXED, "right_tip", base="mount")
    assert np.array_equal(Chain.from_mjcf(MIXED, "right_tip").base_pose(), np.eye(4))
    data = mujoco.MjData(chain.model)
    site = chain.model.site("right_tip").id
    rng = np.random.default_rng(31)
    for _ in range(20):
        q = chain.random(rng)
        data.qpos[:] = chain.qpos(q)
        mujoco.mj_kinematics(chain.model, data)
        X_WE = chain.base_pose() @ chain.fk(q)
        np.testing.assert_allclose(X_WE[:3, 3], data.site_xpos[site], atol=1e-12)
        np.testing.assert_allclose(X_WE[:3, :3], data.site_xmat[site].reshape(3, 3), atol=1e-12)
