"""Trajectories: min-jerk timing, limits held along the path, straight Cartesian lines.

The Cartesian tests use small planar arms with closed-form IK written here, so
the planner is tested alone; test_line_on_so101 runs it on the real model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

from armctl.controller.cartesian import LineOptions, PathError, plan_line
from armctl.controller.trajectory import (
    PEAK_ACCELERATION,
    PEAK_VELOCITY,
    JointLimits,
    JointTrajectory,
    min_jerk,
    plan_joint_move,
)
from armctl.models.errors import LimitError


def limits_n(n: int, *, v: float = 2.0, a: float = 8.0, lo: float = -2.0, hi: float = 2.0) -> JointLimits:
    return JointLimits(np.full(n, lo), np.full(n, hi), np.full(n, v), np.full(n, a), tuple(f"j{i}" for i in range(n)))


def derivatives(traj: JointTrajectory, k: int = 20001) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Dense samples and their finite-difference velocity / acceleration."""
    t = np.linspace(0.0, traj.duration, k)
    q = traj.sample(t)
    dt = t[1] - t[0]
    v = np.diff(q, axis=0) / dt
    a = np.diff(v, axis=0) / dt
    return q, v, a


# ------------------------------------------------------------------ min-jerk
def test_min_jerk_profile_ends_and_peaks():
    assert min_jerk(0.0) == 0.0 and min_jerk(1.0) == 1.0
    tau = np.linspace(0, 1, 200001)
    s = min_jerk(tau)
    assert np.all(np.diff(s) >= 0)
    ds = np.gradient(s, tau)
    dds = np.gradient(ds, tau)
    assert ds.max() == pytest.approx(PEAK_VELOCITY, rel=1e-6)
    assert np.abs(dds).max() == pytest.approx(PEAK_ACCELERATION, rel=1e-4)


# --------------------------------------------------------- joint-space moves
def test_joint_move_duration_is_set_by_the_binding_limit():
    lim = JointLimits([-3, -3], [3, 3], [1.0, 2.0], [100.0, 0.5])
    traj = plan_joint_move([0.0, 0.0], [1.5, 0.2], lim)
    # joint 0 is velocity bound (1.875*1.5/1 = 2.81 s), joint 1 acceleration bound (sqrt(5.77*0.2/0.5) = 1.52 s)
    assert traj.duration == pytest.approx(1.875 * 1.5 / 1.0)
    _, v, a = derivatives(traj)
    assert np.abs(v[:, 0]).max() == pytest.approx(1.0, rel=1e-3)  # the binding joint uses its limit
    assert np.all(np.abs(v).max(axis=0) <= lim.max_velocity * (1 + 1e-6))
    assert np.all(np.abs(a).max(axis=0) <= lim.max_acceleration * (1 + 1e-3))

    lim_a = JointLimits([-3], [3], [100.0], [0.5])
    traj_a = plan_joint_move([0.0], [0.2], lim_a)
    assert traj_a.duration == pytest.approx(math.sqrt(PEAK_ACCELERATION * 0.2 / 0.5))
    _, _, a = derivatives(traj_a)
    assert np.abs(a).max() == pytest.approx(0.5, rel=1e-2)


def test_speed_fraction_stretches_the_move():
    lim = limits_n(3)
    full = plan_joint_move([0, 0, 0], [1, -0.5, 0.25], lim)
    half = plan_joint_move([0, 0, 0], [1, -0.5, 0.25], lim, speed=0.5)
    assert half.duration == pytest.approx(2 * full.duration)
    with pytest.raises(ValueError, match="speed"):
        plan_joint_move([0, 0, 0], [1, 0, 0], lim, speed=1.5)


def test_samples_start_at_start_and_end_exactly_at_goal():
    lim = limits_n(4)
    q0 = np.array([0.1, -0.2, 0.3, 0.0])
    q1 = np.array([1.234567891, 0.987654321, -1.5, 0.7])
    traj = plan_joint_move(q0, q1, lim)
    np.testing.assert_array_equal(traj.sample(0.0), q0)
    np.testing.assert_array_equal(traj.sample(traj.duration), q1)  # bit-exact, not approx
    np.testing.assert_array_equal(traj.sample(traj.duration + 10), q1)
    np.testing.assert_array_equal(traj.sample(-1.0), q0)
    assert traj.sample(np.linspace(0, traj.duration, 7)).shape == (7, 4)
    assert traj.velocity(np.array([0.0, traj.duration])).tolist() == [[0.0] * 4] * 2


def test_zero_length_move_is_already_there():
    lim = limits_n(2)
    traj = plan_joint_move([0.5, 0.5], [0.5, 0.5], lim)
    assert traj.duration == 0.0
    np.testing.assert_array_equal(traj.sample(0.0), [0.5, 0.5])


def test_limits_hold_everywhere_on_random_moves():
    rng = np.random.default_rng(7)
    lower = np.array([-1.9, -1.7, -1.69, -1.65, -2.7])
    upper = np.array([1.9, 1.7, 1.69, 1.65, 2.7])
    lim = JointLimits(lower, upper, np.full(5, 3.0), np.full(5, 10.0))
    for _ in range(50):
        q0 = rng.uniform(lower, upper)
        q1 = rng.uniform(lower, upper)
        # goals right on the limits are the hardest case for round-off
        q1[rng.integers(5)] = upper[0] if rng.random() < 0.5 else lower[0]
        q1 = np.clip(q1, lower, upper)
        traj = plan_joint_move(q0, q1, lim)
        q = traj.sample(np.linspace(-0.1, traj.duration + 0.1, 1001))
        assert np.all(q >= lower) and np.all(q <= upper)


def test_goal_outside_limits_is_refused_naming_the_joint():
    lim = JointLimits([-1, -1], [1, 1], [1, 1], [1, 1], ("shoulder_pan", "elbow_flex"))
    with pytest.raises(LimitError, match=r"1\.2000 rad for 'elbow_flex' is outside its limits \[-1\.0000, 1\.0000\]"):
        plan_joint_move([0, 0], [0, 1.2], lim)


def test_start_a_hair_outside_the_limits_is_clipped_in():
    lim = limits_n(1, lo=-1.0, hi=1.0)
    traj = plan_joint_move([1.002], [0.0], lim)
    q = traj.sample(np.linspace(0, traj.duration, 101))
    assert q.max() <= 1.0 and traj.start[0] == 1.0


# ------------------------------------------------------------ planar test arms
@dataclass(frozen=True)
class IK:
    q: np.ndarray
    success: bool
    position_error: float


@dataclass(frozen=True)
class Planar:
    """Planar arm in the world x-y plane, revolute joints about z; closed-form IK.

    Two links: position IK, elbow branch ``elbow`` (+1 / -1). Three links: pose
    IK for a target frame rotated about z. ``flip_at_y0`` makes the IK switch
    elbow branch when the target crosses y = 0 (a solver with a branch jump).
    """

    links: tuple[float, ...]
    elbow: float = 1.0
    flip_at_y0: bool = False
    lower: float = -3.0
    upper: float = 3.0

    def fk(self, q: np.ndarray) -> np.ndarray:
        X = np.eye(4)
        phi = np.cumsum(q)
        X[0, 3] = float(np.sum(np.asarray(self.links) * np.cos(phi)))
        X[1, 3] = float(np.sum(np.asarray(self.links) * np.sin(phi)))
        c, s = math.cos(phi[-1]), math.sin(phi[-1])
        X[:2, :2] = [[c, -s], [s, c]]
        return X

    def _two_link(self, x: float, y: float, elbow: float) -> IK:
        l1, l2 = self.links[:2]
        c2 = (x * x + y * y - l1 * l1 - l2 * l2) / (2 * l1 * l2)
        if abs(c2) > 1:  # out of reach: the closest configuration, stretched or folded towards the target
            r = math.hypot(x, y)
            q2 = 0.0 if c2 > 1 else elbow * math.pi
            q = np.array([math.atan2(y, x) if (c2 > 1 or l1 >= l2) else math.atan2(-y, -x), q2])
            return IK(q, False, abs(r - min(max(r, abs(l1 - l2)), l1 + l2)))
        q2 = elbow * math.acos(c2)
        q1 = math.atan2(y, x) - math.atan2(l2 * math.sin(q2), l1 + l2 * math.cos(q2))
        q1 = (q1 + math.pi) % (2 * math.pi) - math.pi
        return IK(np.array([q1, q2]), True, 0.0)

    def solve(self, target: np.ndarray, q_prev: np.ndarray) -> IK:
        if target.shape == (4, 4):
            phi = math.atan2(target[1, 0], target[0, 0])
            w = target[:2, 3] - self.links[2] * np.array([math.cos(phi), math.sin(phi)])
            r = self._two_link(w[0], w[1], self.elbow)
            q = np.array([r.q[0], r.q[1], phi - r.q[0] - r.q[1]])
            q[2] = (q[2] + math.pi) % (2 * math.pi) - math.pi
            r = IK(q, r.success, r.position_error)
        else:
            elbow = self.elbow * (np.sign(target[1]) or 1.0) if self.flip_at_y0 else self.elbow
            r = self._two_link(target[0], target[1], elbow)
        ok = r.success and bool(np.all((r.q >= self.lower) & (r.q <= self.upper)))
        return IK(r.q, ok, r.position_error)

    def limits(self, v: float = 2.0, a: float = 8.0) -> JointLimits:
        return limits_n(len(self.links), v=v, a=a, lo=self.lower, hi=self.upper)


def dense_tip(arm: Planar, traj: JointTrajectory, k: int = 4001) -> tuple[np.ndarray, np.ndarray]:
    t = np.linspace(0, traj.duration, k)
    q = traj.sample(t)
    return q, np.array([arm.fk(qi)[:3, 3] for qi in q])


def distance_to_segment(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ab = b - a
    s = np.clip((p - a) @ ab / (ab @ ab), 0, 1)
    return np.linalg.norm(p - (a + s[:, None] * ab), axis=1)


# ------------------------------------------------------------ Cartesian lines
def test_line_stays_within_2mm_of_the_straight_line_and_ends_on_target():
    arm = Planar((0.3, 0.25))
    q0 = np.array([0.3, 1.6])
    p0 = arm.fk(q0)[:3, 3]
    target = np.array([0.45, -0.15, 0.0])
    lim = arm.limits()
    traj = plan_line(q0, target, solve=arm.solve, fk=arm.fk, limits=lim)

    q, tip = dense_tip(arm, traj)
    assert distance_to_segment(tip, p0, target).max() < 1e-3
    np.testing.assert_allclose(tip[-1], target, atol=1e-9)
    np.testing.assert_array_equal(traj.sample(traj.duration), traj.goal)
    assert np.all(q >= lim.lower) and np.all(q <= lim.upper)
    # The line is timed by min-jerk along its length: at half the time, half the way.
    p_half = arm.fk(traj.sample(traj.duration / 2))[:3, 3]
    np.testing.assert_allclose(p_half, 0.5 * (p0 + target), atol=1e-3)
    # And the joint velocity limits hold on the curved joint path.
    _, v, _ = derivatives(traj)
    assert np.all(np.abs(v).max(axis=0) <= lim.max_velocity * (1 + 1e-3))


def test_line_waypoints_get_denser_where_the_arm_curves_more():
    arm = Planar((0.3, 0.25))
    q0 = np.array([0.3, 1.6])
    opts = LineOptions(spacing=0.2)  # start coarse: only the deviation check adds waypoints
    traj = plan_line(q0, np.array([0.45, -0.15, 0.0]), solve=arm.solve, fk=arm.fk, limits=arm.limits(), options=opts)
    assert traj.points.shape[0] > 3
    _, tip = dense_tip(arm, traj)
    assert distance_to_segment(tip, arm.fk(q0)[:3, 3], np.array([0.45, -0.15, 0.0])).max() < 1e-3


def test_line_leaving_the_workspace_is_refused_where_it_leaves():
    arm = Planar((0.3, 0.25))
    q0 = np.array([0.0, 1.0])
    p0 = arm.fk(q0)[:3, 3]
    target = np.array([0.7, 0.2, 0.0])  # beyond the 0.55 m reach
    with pytest.raises(PathError, match=r"leaves the reachable workspace") as info:
        plan_line(q0, target, solve=arm.solve, fk=arm.fk, limits=arm.limits())
    err = info.value
    # Where the line crosses the reach circle |p| = 0.55, solved in closed form.
    d = target - p0
    a, b, c = d @ d, 2 * p0 @ d, p0 @ p0 - 0.55**2
    crossing = (-b + math.sqrt(b * b - 4 * a * c)) / (2 * a)
    assert err.problem == "unreachable"
    assert err.fraction == pytest.approx(crossing, abs=2e-3)
    assert np.linalg.norm(err.point) == pytest.approx(0.55, abs=1e-3)
    assert err.index >= 1
    assert f"{100 * err.fraction:.1f}%" in str(err) and "nothing was moved" in str(err)


def test_line_through_the_hole_around_the_base_is_refused():
    arm = Planar((0.3, 0.2), lower=-3.2, upper=3.2)  # unreachable inside r < 0.1 m
    q0 = np.array([0.0, 0.5])
    target = -arm.fk(q0)[:3, 3]  # straight through the base
    with pytest.raises(PathError) as info:
        plan_line(q0, target, solve=arm.solve, fk=arm.fk, limits=arm.limits())
    assert info.value.problem == "unreachable"
    assert np.linalg.norm(info.value.point) < 0.1 + 1e-3


def test_line_across_an_ik_branch_switch_is_refused_as_a_jump():
    arm = Planar((0.3, 0.25), flip_at_y0=True)
    q0 = arm.solve(np.array([0.35, 0.2, 0.0]), np.zeros(2)).q
    with pytest.raises(PathError, match=r"'j\d' would jump") as info:
        plan_line(q0, np.array([0.35, -0.2, 0.0]), solve=arm.solve, fk=arm.fk, limits=arm.limits())
    assert info.value.problem == "jump"
    assert info.value.fraction == pytest.approx(0.5, abs=0.01)  # where y crosses 0
    assert info.value.point[1] == pytest.approx(0.0, abs=1e-3)


def test_line_joint_limits_are_respected_or_refused():
    arm = Planar((0.3, 0.25), lower=-1.0, upper=2.5)
    q0 = np.array([0.5, 1.0])
    # A target whose IK needs q1 < -1: refused as unreachable within the limits.
    with pytest.raises(PathError, match="unreachable|leaves"):
        plan_line(q0, np.array([0.3, -0.35, 0.0]), solve=arm.solve, fk=arm.fk, limits=arm.limits())
    traj = plan_line(q0, np.array([0.35, 0.05, 0.0]), solve=arm.solve, fk=arm.fk, limits=arm.limits())
    q, _ = dense_tip(arm, traj)
    assert q.min() >= -1.0 and q.max() <= 2.5


def test_pose_line_slerps_the_orientation():
    arm = Planar((0.3, 0.25, 0.1))
    q0 = np.array([0.2, 1.2, -0.4])
    X0 = arm.fk(q0)
    phi1 = math.atan2(X0[1, 0], X0[0, 0]) - 1.0
    X1 = np.eye(4)
    X1[:2, :2] = [[math.cos(phi1), -math.sin(phi1)], [math.sin(phi1), math.cos(phi1)]]
    X1[:3, 3] = X0[:3, 3] + [0.05, -0.12, 0.0]
    traj = plan_line(q0, X1, solve=arm.solve, fk=arm.fk, limits=arm.limits())

    phi0 = math.atan2(X0[1, 0], X0[0, 0])
    for frac in (0.25, 0.5, 0.75, 1.0):
        # at time tau the path fraction is s(tau): invert by choosing the time for the fraction
        t = traj.duration * _inverse_min_jerk(frac)
        X = arm.fk(traj.sample(t))
        np.testing.assert_allclose(X[:3, 3], (1 - frac) * X0[:3, 3] + frac * X1[:3, 3], atol=1e-3)
        assert math.atan2(X[1, 0], X[0, 0]) == pytest.approx(phi0 + frac * (phi1 - phi0), abs=5e-3)
    np.testing.assert_allclose(arm.fk(traj.goal), X1, atol=1e-9)


def _inverse_min_jerk(s: float) -> float:
    lo, hi = 0.0, 1.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if min_jerk(mid) < s else (lo, mid)
    return 0.5 * (lo + hi)


def test_waypoint_times_invert_the_timing_law():
    arm = Planar((0.3, 0.25))
    traj = plan_line(np.array([0.3, 1.6]), np.array([0.45, -0.15, 0.0]), solve=arm.solve, fk=arm.fk, limits=arm.limits())
    t = traj.waypoint_times()
    assert t[0] == pytest.approx(0.0) and t[-1] == pytest.approx(traj.duration)
    np.testing.assert_allclose(traj.sample(t), traj.points, atol=1e-9)


def test_trajectory_rejects_malformed_waypoints():
    with pytest.raises(ValueError, match="increase strictly"):
        JointTrajectory(np.array([0.0, 0.7, 0.5, 1.0]), np.zeros((4, 2)), 1.0)
    with pytest.raises(ValueError, match=r"points \(m, n\)"):
        JointTrajectory(np.array([0.0, 1.0]), np.zeros((3, 2)), 1.0)


# ------------------------------------------------------- pre-move checks (controller.checks)
# A 0.5 kg bob on a massless 0.2 m rod about a y hinge: holding it needs m g l cos(q).
PENDULUM = """
<mujoco>
  <compiler angle="radian"/>
  <option gravity="0 0 -9.81"><flag filterparent="{filterparent}"/></option>
  <worldbody>
    {world}
    <body name="link" pos="0 0 0.5">
      <joint name="hinge" type="hinge" axis="0 1 0" range="-2 2"/>
      <geom type="capsule" fromto="0 0 0 0.2 0 0" size="0.01" mass="0"/>
      <geom type="sphere" pos="0.2 0 0" size="0.02" mass="0.5"/>
      {child}
    </body>
  </worldbody>
</mujoco>
"""


def pendulum(world: str = "", child: str = "", filterparent: str = "enable"):
    import mujoco

    return mujoco.MjModel.from_xml_string(PENDULUM.format(world=world, child=child, filterparent=filterparent))


def test_holding_torque_is_checked_against_margin_times_stall():
    from armctl.controller.checks import check_goal

    model = pendulum()
    assert check_goal(model, [1.0], ["hinge"], [1.0]) == []  # 0.981 cos(1) = 0.53 N·m < 0.8 N·m
    assert check_goal(model, [0.0], ["hinge"], [1.0]) == [
        "hinge needs 0.98 N·m to hold this pose; its servo gives 1.00 N·m (margin 80%)"
    ]
    assert check_goal(model, [0.0], ["hinge"], [1.0], margin=1.0) == []


def test_sag_offset_is_holding_torque_over_stiffness():
    from armctl.controller.checks import holding_torques, sag_offset

    model = pendulum()
    mgl = 0.5 * 9.81 * 0.2
    for q in (0.0, 0.7, -1.2):
        # gravity pulls the bob towards +q with m g l cos q; the servo must push back
        assert holding_torques(model, [q], ["hinge"])[0] == pytest.approx(-mgl * math.cos(q), rel=1e-9)
        assert sag_offset(model, ["hinge"], [15.0])(np.array([q]))[0] == pytest.approx(-mgl * math.cos(q) / 15.0, rel=1e-9)
    with pytest.raises(ValueError, match="stiffness"):
        sag_offset(model, ["hinge"], [0.0])


def test_the_floor_plane_of_the_model_is_a_collision():
    from armctl.controller.checks import check_goal

    model = pendulum(world='<geom name="table" type="plane" size="1 1 0.1" pos="0 0 0.29"/>')
    # hanging straight down the bob reaches z = 0.5 - 0.2 - 0.02 = 0.28: 10 mm into the table
    assert check_goal(model, [math.pi / 2], ["hinge"], [1.0]) == ["'link' collides with 'table' (penetration 10.0 mm)"]
    assert check_goal(model, [1.0], ["hinge"], [1.0]) == []


def test_neighbouring_links_touching_at_their_joint_are_not_a_collision():
    import mujoco

    from armctl.controller.checks import check_goal

    child = """<body name="link2" pos="0.2 0 0"><joint name="hinge2" type="hinge" axis="0 1 0" range="-2 2"/>
               <geom type="sphere" size="0.03" mass="0.01"/></body>"""
    model = pendulum(child=child, filterparent="disable")
    data = mujoco.MjData(model)
    data.qpos[:] = [math.pi / 2, 0.0]
    mujoco.mj_forward(model, data)
    assert data.ncon > 0  # MuJoCo itself reports the overlap at the joint here
    assert check_goal(model, np.array([math.pi / 2, 0.0]), ["hinge", "hinge2"], [5.0, 5.0]) == []


def test_a_path_through_an_obstacle_is_refused_where_it_hits():
    from armctl.controller.checks import check_path

    # a post where the bob is at q = 0.8
    post = '<geom name="post" type="box" size="0.01 0.05 0.01" pos="{:.4f} 0 {:.4f}"/>'.format(
        0.2 * math.cos(0.8), 0.5 - 0.2 * math.sin(0.8)
    )
    model = pendulum(world=post)
    lim = JointLimits([-2.0], [2.0], [2.0], [8.0], ("hinge",))
    assert check_path(model, plan_joint_move([0.0], [0.5], lim), ["hinge"], floor_height=None) == []
    through = plan_joint_move([0.0], [1.5], lim)
    problems = check_path(model, through, ["hinge"], floor_height=None)
    assert len(problems) == 1 and "'link' collides with 'post'" in problems[0]
    t_hit = float(problems[0].split(" s of ")[0].removeprefix("at "))
    q_hit = through.sample(t_hit)[0]
    assert 0.8 - 0.2 < q_hit < 0.8  # the first sample that touches, just before the post's centre


def test_shipped_so101_goal_checks():
    import mujoco

    from armctl.controller.checks import check_goal, full_qpos
    from armctl.models import arm_dir

    model = mujoco.MjModel.from_xml_path(str(arm_dir("so101") / "so101.xml"))
    names = so101_joints(model)
    stall = np.full(len(names), 2.94)  # STS3215 at 12 V
    for key in ("home", "rest"):
        assert check_goal(model, model.key(key).qpos, names, stall) == []
    through_table = check_goal(model, full_qpos(model, names, [0.0, 1.5, 0.0, 0.0, 0.0, 0.0]), names, stall)
    assert "'gripper' collides with 'floor'" in " ".join(through_table)
    folded = check_goal(model, full_qpos(model, names, [0.44, -0.41, 1.68, 1.59, 1.02, 1.07]), names, stall)
    assert "'shoulder' collides with 'wrist'" in " ".join(folded)
    # the 7.4 V STS3215 (1.91 N·m) still holds the arm stretched out; an XL330 (0.52 N·m) does not
    stretched = full_qpos(model, names, [0.0, 1.57, -1.57, 0.0, 0.0, 0.0])
    assert check_goal(model, stretched, names, np.full(len(names), 1.91)) == []
    weak = check_goal(model, stretched, names, np.full(len(names), 0.52))
    assert weak and weak[0].startswith("shoulder_lift needs 0.8")


def so101_joints(model) -> list[str]:
    return [model.joint(i).name for i in range(model.njnt)]


def test_so101_goal_checks(shared_arms):
    import mujoco

    from armctl.controller.checks import check_goal, full_qpos

    model = mujoco.MjModel.from_xml_path(str(shared_arms / "so101_menagerie.xml"))
    names = so101_joints(model)
    stall = np.full(len(names), 2.94)
    assert check_goal(model, np.zeros(model.nq), names, stall) == []

    folded = full_qpos(model, names, [0.44, -0.41, 1.68, 1.59, 1.02, 1.07])
    problems = check_goal(model, folded, names, stall)
    assert "'lower_arm' collides with 'shoulder'" in " ".join(problems)

    # Reaching down through the table the arm stands on (z = 0): the gripper is lowest.
    data = mujoco.MjData(model)
    down = full_qpos(model, names, [0.0, 1.5, 0.0, 0.0, 0.0, 0.0])
    data.qpos[:] = down
    mujoco.mj_forward(model, data)
    tip_z = data.site("gripperframe").xpos[2]
    problems = check_goal(model, down, names, stall)
    assert tip_z < -0.15 and len(problems) == 1
    assert problems[0].startswith("below the floor (z = 0.000 m): 'gripper' by")
    assert check_goal(model, down, names, stall, floor_height=None) == []

    out = full_qpos(model, names, [0.0, 0.0, 0.0, 0.0, 2.8, 0.0])
    assert check_goal(model, out, names, stall) == ["wrist_roll goal 2.800 rad is outside its range [-2.744, 2.744] rad"]


def test_so101_holding_torque_matches_gravity_about_the_joint_axis(shared_arms):
    import mujoco

    from armctl.controller.checks import check_goal, full_qpos

    model = mujoco.MjModel.from_xml_path(str(shared_arms / "so101_menagerie.xml"))
    names = so101_joints(model)
    stretched = full_qpos(model, names, [0.0, 1.57, -1.57, 0.0, 0.0, 0.0])  # arm out horizontally
    data = mujoco.MjData(model)
    data.qpos[:] = stretched
    mujoco.mj_forward(model, data)
    # Gravity torque of everything beyond shoulder_lift about its axis, from masses and centres of mass.
    j = model.joint("shoulder_lift").id
    root = model.jnt_bodyid[j]
    beyond = [b for b in range(model.nbody) if _descends(model, b, root)]
    g = model.opt.gravity
    torque = sum(model.body_mass[b] * np.cross(data.xipos[b] - data.xanchor[j], g) @ data.xaxis[j] for b in beyond)
    assert abs(torque) > 0.5

    stall = np.full(len(names), 2.94)
    assert check_goal(model, stretched, names, stall) == []
    stall[1] = 1.0
    assert check_goal(model, stretched, names, stall) == [
        f"shoulder_lift needs {abs(torque):.2f} N·m to hold this pose; its servo gives 1.00 N·m (margin 80%)"
    ]


def _descends(model, body: int, root: int) -> bool:
    while body != 0:
        if body == root:
            return True
        body = model.body_parentid[body]
    return False


def test_unknown_joint_names_the_known_ones():
    from armctl.controller.checks import check_goal
    from armctl.models.errors import ModelError

    with pytest.raises(ModelError, match=r"joint 'elbow' is not in the model; its joints are: hinge"):
        check_goal(pendulum(), [0.0], ["elbow"], [1.0])


# ------------------------------------------------------- on the shipped SO-101 with the project's IK
def so101_chain_and_home():
    import mujoco

    from armctl.controller.kinematics import Chain
    from armctl.models import arm_dir

    path = arm_dir("so101") / "so101.xml"
    chain = Chain.from_mjcf(path, "gripperframe")
    home = mujoco.MjModel.from_xml_path(str(path)).key("home").qpos[: len(chain.joint_names)]
    limits = JointLimits(chain.lower, chain.upper, np.full(5, 3.0), np.full(5, 10.0), chain.joint_names)
    return chain, np.array(home), limits


def so101_solve(chain):
    from armctl.controller import ik

    # No random restarts: a restart may land on another IK branch; the planner must see the real failure.
    return lambda target, q: ik.solve(chain, target, q, mode="position", max_restarts=0, timeout=None)


def test_line_on_so101():
    chain, q0, limits = so101_chain_and_home()
    p0 = chain.fk(q0)[:3, 3]
    target = np.array([0.2, 0.0, 0.15])
    traj = plan_line(q0, target, solve=so101_solve(chain), fk=chain.fk, limits=limits)

    q = traj.sample(np.linspace(0, traj.duration, 2001))
    tips = np.array([chain.fk(qi)[:3, 3] for qi in q])
    assert distance_to_segment(tips, p0, target).max() < 1e-3
    np.testing.assert_allclose(chain.fk(traj.goal)[:3, 3], target, atol=1e-5)
    assert np.all(q >= chain.lower) and np.all(q <= chain.upper)


def test_line_out_of_so101_reach_is_refused_at_the_edge():
    from armctl.controller import ik

    chain, q0, limits = so101_chain_and_home()
    target = np.array([0.7, 0.0, 0.15])
    with pytest.raises(PathError) as info:
        plan_line(q0, target, solve=so101_solve(chain), fk=chain.fk, limits=limits)
    err = info.value
    assert err.problem == "unreachable" and 0 < err.fraction < 1
    # Independently: a little before that point the arm reaches the line, a little after it does not.
    p0 = chain.fk(q0)[:3, 3]
    on_line = lambda f: p0 + f * (target - p0)  # noqa: E731
    before = ik.solve(chain, on_line(err.fraction - 0.01), q0, mode="position", max_restarts=20, timeout=None)
    after = ik.solve(chain, on_line(err.fraction + 0.01), q0, mode="position", max_restarts=20, timeout=None)
    assert before.success and not after.success
    np.testing.assert_allclose(err.point, on_line(err.fraction), atol=1e-12)


def test_axis_line_on_so101_turns_the_tool_axis_and_leaves_the_roll_free():
    from armctl.controller import ik

    chain, q0, limits = so101_chain_and_home()
    tool_axis = np.array([1.0, 0.0, 0.0])  # the wrist-roll axis out of the gripper
    approach = np.array([math.cos(1.285), 0.0, -math.sin(1.285)])  # 74 degrees down (home points 45 down)
    goal = ik.solve(chain, np.array([0.25, 0.0, 0.1]), q0, mode="axis", axis=approach, tool_axis=tool_axis, timeout=None)
    assert goal.success
    X_goal = chain.fk(goal.q)

    def solve(X, q):  # the 5-DOF arm's IK: position plus one direction
        return ik.solve(chain, X[:3, 3], q, mode="axis", axis=X[:3, :3] @ tool_axis, tool_axis=tool_axis,
                        max_restarts=0, timeout=None)  # fmt: skip

    traj = plan_line(q0, X_goal, solve=solve, fk=chain.fk, limits=limits, tool_axis=tool_axis)
    X0 = chain.fk(q0)
    a0, a1 = X0[:3, :3] @ tool_axis, X_goal[:3, :3] @ tool_axis
    q = traj.sample(np.linspace(0, traj.duration, 1001))
    X = np.array([chain.fk(qi) for qi in q])
    assert distance_to_segment(X[:, :3, 3], X0[:3, 3], X_goal[:3, 3]).max() < 1e-3
    axes = X[:, :3, :3] @ tool_axis
    # The axis follows the slerp from the start orientation to the goal's (at the path
    # fraction s(t/T)); the roll about it is whatever the IK found.
    sigma = min_jerk(np.linspace(0, 1, 1001))
    wanted = np.array([_slerp(X0[:3, :3], X_goal[:3, :3], f) @ tool_axis for f in sigma])
    assert np.arccos(np.clip(np.sum(axes * wanted, axis=1), -1, 1)).max() < 0.01
    np.testing.assert_allclose(axes[-1], a1, atol=1e-5)
    assert np.arccos(np.clip(a0 @ a1, -1, 1)) > 0.45  # the axis did have to turn
    assert np.all(q >= chain.lower) and np.all(q <= chain.upper)


def _slerp(R0: np.ndarray, R1: np.ndarray, f: float) -> np.ndarray:
    """R0 turned by the fraction f of the rotation to R1 (Rodrigues about the relative axis)."""
    R = R0.T @ R1
    theta = math.acos(np.clip(0.5 * (np.trace(R) - 1), -1, 1))
    k = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / (2 * math.sin(theta))
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    a = f * theta
    return R0 @ (np.eye(3) + math.sin(a) * K + (1 - math.cos(a)) * K @ K)
