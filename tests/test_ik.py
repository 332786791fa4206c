"""Inverse kinematics: FK(IK(target)) == target on every arm and mode, limits on every
result, the closed form against the numerical solver, unreachable targets, warm starts,
several tips, the rest pose, collisions, and misuse."""

from __future__ import annotations

import dataclasses
import itertools
import math
from pathlib import Path

import mujoco
import numpy as np
import pytest

from armctl import models
from armctl.controller.ik import IKResult, Solver, StopReason, Task, solve, solve_two_link
from armctl.controller.kinematics import Chain
from armctl.controller.lsq import normal_solver
from armctl.controller.residuals import log_rotation
from armctl.models.errors import ModelError
from tests.conftest import shipped

TEST_MODELS = Path(__file__).parent / "models"
MIXED = TEST_MODELS / "mixed_tree.xml"
FLOOR = TEST_MODELS / "planar_floor.xml"
TOL = 1e-5  # [m] and [rad]: what "reached" means in these tests
# Deterministic budgets: no clock, a bounded number of restarts.
BUDGET = {"timeout": None, "max_restarts": 200}


def rotation_angle(R: np.ndarray) -> float:
    return math.acos(max(-1.0, min(1.0, (np.trace(R) - 1.0) / 2.0)))


def reached(chain: Chain, q: np.ndarray, X_BT: np.ndarray, mode: str, tool: np.ndarray) -> bool:
    """FK of q against the target, judged independently of the solver's own error report."""
    X = chain.fk(q)
    if np.linalg.norm(X[:3, 3] - X_BT[:3, 3]) > TOL:
        return False
    if mode == "pose":
        return rotation_angle(X_BT[:3, :3].T @ X[:3, :3]) <= TOL
    if mode == "axis":
        return math.acos(min(1.0, float((X[:3, :3] @ tool) @ (X_BT[:3, :3] @ tool)))) <= TOL
    return True


# ---- FK(IK(target)) on every arm ------------------------------------------------------------------
@pytest.mark.parametrize(("mode", "count"), [("pose", 1000), ("position", 300), ("axis", 300)])
def test_fk_of_ik_reaches_random_reachable_targets(ik_arm: tuple[Chain, np.ndarray], mode: str, count: int) -> None:
    chain, tool = ik_arm
    rng = np.random.default_rng(2024)
    hits = 0
    for _ in range(count):
        X_BT = chain.fk(chain.random(rng))
        target = X_BT[:3, 3] if mode == "position" else X_BT
        result = solve(chain, target, mode=mode, tool_axis=tool, **BUDGET)  # seed: mid-range
        assert chain.within_limits(result.q), result
        ok = reached(chain, result.q, X_BT, mode, tool)
        assert ok == result.success or not result.success  # a reported success is a real one
        hits += ok
    assert hits >= 0.995 * count, f"{hits}/{count} targets reached in mode {mode}"


def test_axis_mode_takes_a_position_and_a_direction(ik_arm: tuple[Chain, np.ndarray]) -> None:
    chain, tool = ik_arm
    rng = np.random.default_rng(5)
    for _ in range(50):
        X_BT = chain.fk(chain.random(rng))
        direction = X_BT[:3, :3] @ tool
        result = solve(chain, X_BT[:3, 3], mode="axis", axis=direction, tool_axis=tool, **BUDGET)
        assert result.success
        X = chain.fk(result.q)
        assert np.linalg.norm(X[:3, 3] - X_BT[:3, 3]) <= TOL
        assert math.acos(min(1.0, float((X[:3, :3] @ tool) @ direction))) <= TOL
        assert result.orientation_error <= 1e-6


def test_base_frame_targets() -> None:
    chain = Chain.from_mjcf(MIXED, "right_tip", base="link1")
    rng = np.random.default_rng(6)
    for _ in range(100):
        X_BT = chain.fk(chain.random(rng))  # in the frame of body link1
        result = solve(chain, X_BT, **BUDGET)
        assert result.success and reached(chain, result.q, X_BT, "pose", np.zeros(3))


# ---- the closed form -------------------------------------------------------------------------------
def test_two_link_returns_both_elbows() -> None:
    l1, l2 = 0.3, 0.2
    sol = solve_two_link(0.25, 0.3, l1, l2)
    assert sol.reachable and sol.distance == 0.0 and len(sol.solutions) == 2
    assert sol.solutions[0][1] > 0 > sol.solutions[1][1]
    for t1, t2 in sol.solutions:
        px = l1 * math.cos(t1) + l2 * math.cos(t1 + t2)
        pz = l1 * math.sin(t1) + l2 * math.sin(t1 + t2)
        assert (px, pz) == pytest.approx((0.25, 0.3), abs=1e-12)


def test_two_link_on_the_boundary_has_one_solution() -> None:
    sol = solve_two_link(0.0, 0.5, 0.3, 0.2)
    assert sol.reachable and sol.solutions == ((pytest.approx(math.pi / 2), pytest.approx(0.0)),)


@pytest.mark.parametrize(
    ("p", "closest", "distance"),
    [((0.6, 0.8), (0.3, 0.4), 0.5), ((0.0, -0.05), (0.0, -0.1), 0.05), ((0.0, 0.0), (0.1, 0.0), 0.1)],
)
def test_two_link_unreachable_gives_the_closest_point(p: tuple, closest: tuple, distance: float) -> None:
    l1, l2 = 0.3, 0.2
    sol = solve_two_link(*p, l1, l2)
    assert not sol.reachable
    assert sol.closest == pytest.approx(closest) and sol.distance == pytest.approx(distance)
    ((t1, t2),) = sol.solutions
    reach = (l1 * math.cos(t1) + l2 * math.cos(t1 + t2), l1 * math.sin(t1) + l2 * math.sin(t1 + t2))
    assert reach == pytest.approx(closest)


def test_two_link_rejects_bad_input() -> None:
    with pytest.raises(ValueError, match="px must be finite"):
        solve_two_link(math.nan, 0.0, 0.3, 0.2)
    with pytest.raises(ValueError, match="segment lengths must be positive"):
        solve_two_link(0.1, 0.0, 0.3, 0.0)


@pytest.fixture
def planar2() -> Chain:
    if "planar2" not in models.available():
        pytest.skip("models/planar2 not present")
    path, tip, base, _ = shipped("planar2")
    return Chain.from_mjcf(path, tip, base)


def test_analytic_and_numerical_solutions_agree_on_planar2(planar2: Chain) -> None:
    rng = np.random.default_rng(7)
    for _ in range(200):
        p = planar2.fk(planar2.random(rng))[:3, 3]
        analytic = solve_two_link(p[0], p[2], 0.3, 0.2)
        assert analytic.reachable
        for t1, t2 in analytic.solutions:
            np.testing.assert_allclose(planar2.fk([t1, t2])[:3, 3], p, atol=1e-12)
        numeric = solve(planar2, p, planar2.random(rng), mode="position", **BUDGET)
        assert numeric.success
        # the numerical answer is one of the two elbows (angles modulo a turn); near the stretched
        # arm a 1e-6 m tolerance allows a larger angle difference, hence 1e-4 rad
        gaps = [np.abs(np.angle(np.exp(1j * (numeric.q - np.array(s))))).max() for s in analytic.solutions]
        assert min(gaps) < 1e-4


def test_unreachable_target_reports_the_true_closest_distance(planar2: Chain) -> None:
    for p in ([0.9, 0.0, 0.3], [-0.2, 0.0, -0.7], [0.0, 0.0, 0.8]):
        result = solve(planar2, p, mode="position", **BUDGET)
        expected = solve_two_link(p[0], p[2], 0.3, 0.2)
        assert not result.success and not expected.reachable
        assert result.position_error == pytest.approx(expected.distance, abs=1e-6)
        np.testing.assert_allclose(planar2.fk(result.q)[[0, 2], 3], expected.closest, atol=1e-5)
        assert planar2.within_limits(result.q)


def test_inside_the_hole_the_limits_decide_the_closest_point(planar2: Chain) -> None:
    # theta2 stops at +-2.9 rad, short of folding back: the innermost reach is the law of cosines at 2.9.
    r_min = math.sqrt(0.3**2 + 0.2**2 + 2 * 0.3 * 0.2 * math.cos(2.9))
    result = solve(planar2, [0.05, 0.0, 0.0], mode="position", **BUDGET)
    assert not result.success
    assert result.position_error == pytest.approx(r_min - 0.05, abs=1e-6)


# ---- seeds, budgets, results ------------------------------------------------------------------------
def test_warm_start_follows_the_present_branch(shared_arms: Path) -> None:
    chain = Chain.from_mjcf(shared_arms / "ur5e_menagerie.xml", "attachment_site")
    rng = np.random.default_rng(8)
    q = chain.random(rng)
    for _ in range(100):  # a control loop: small target moves, each solved from the present q
        q_next = q + rng.normal(scale=0.01, size=chain.n)
        result = solve(chain, chain.fk(q_next), q, **BUDGET)
        assert result.success and result.restarts == 0 and result.iterations <= 4
        assert np.abs(result.q - q).max() < 0.1
        q = result.q


def test_whole_turns_are_taken_towards_the_seed(shared_arms: Path) -> None:
    chain = Chain.from_mjcf(shared_arms / "ur5e_menagerie.xml", "attachment_site")  # joints span +-2 pi
    q = np.array([-0.5, -1.0, 1.2, 0.8, 1.1, -0.3])
    turns = np.array([2 * math.pi, 0, 0, -2 * math.pi, 0, 2 * math.pi])
    for seed in (q + turns + 0.2, q + turns - 0.2):
        result = solve(chain, chain.fk(q), seed, **BUDGET)
        assert result.success
        np.testing.assert_allclose(result.q, q + turns, atol=1e-6)


def test_unlimited_hinge_answers_near_the_seed(tmp_path: Path) -> None:
    xml = tmp_path / "spinner.xml"
    xml.write_text(
        '<mujoco><worldbody><body><joint name="spin" axis="0 0 1"/><geom size="0.1"/>'
        '<site name="tip" pos="0.2 0 0"/></body></worldbody></mujoco>'
    )
    chain = Chain.from_mjcf(xml, "tip")  # one coordinate, no limits
    X = chain.fk([2.5])
    for seed, expected in ((0.0, 2.5), (-3.0, 2.5 - 2 * math.pi), (9.0, 2.5 + 2 * math.pi)):
        result = solve(chain, X, [seed], **BUDGET)
        assert result.success and result.q[0] == pytest.approx(expected, abs=1e-6)


def test_closest_of_several_solutions(planar2: Chain) -> None:
    p = [0.25, 0.0, 0.3]
    elbows = solve_two_link(0.25, 0.3, 0.3, 0.2).solutions
    for elbow in elbows:
        seed = np.array(elbow) + 0.3
        result = solve(planar2, p, seed, mode="position", solutions=4, **BUDGET)
        assert result.success
        np.testing.assert_allclose(result.q, elbow, atol=1e-5)


def test_results_are_deterministic_and_frozen(shared_arms: Path) -> None:
    chain = Chain.from_mjcf(shared_arms / "so101_menagerie.xml", "gripperframe")
    X = chain.fk(chain.random(np.random.default_rng(9)))
    first, second = solve(chain, X, **BUDGET), solve(chain, X, **BUDGET)
    np.testing.assert_array_equal(first.q, second.q)
    assert dataclasses.replace(first, q=None) == dataclasses.replace(second, q=None)
    with pytest.raises(dataclasses.FrozenInstanceError):
        first.success = False  # type: ignore[misc]
    with pytest.raises(ValueError):
        first.q[0] = 1.0  # read-only


def test_not_converging_is_a_result_with_the_best_configuration(planar2: Chain) -> None:
    result = solve(planar2, [0.0, 0.0, 2.0], mode="position", max_restarts=3, timeout=None)
    assert isinstance(result, IKResult)
    assert not result.success and result.reason is StopReason.MAX_RESTARTS and result.restarts == 3
    assert result.position_error == pytest.approx(1.5, abs=1e-6)


def test_time_budget_ends_the_search() -> None:
    chain = Chain.from_mjcf(FLOOR, "tip")
    ticks = itertools.count(0.0, 1e-3)  # a clock that advances 1 ms per reading
    result = solve(chain, [2.0, 0.0, 0.0], mode="position", timeout=0.02, clock=lambda: next(ticks))
    assert not result.success and result.reason is StopReason.TIMEOUT
    assert result.restarts < 20


def test_first_timeout_ends_a_fruitless_search_early_and_a_fruitful_one_runs_on() -> None:
    """``first_timeout``: no solution by then ends the search (at about that budget, not ``timeout``'s);
    once one is found, the search for ``solutions`` goes on towards ``timeout`` (a 1 ms-per-reading clock)."""
    chain = Chain.from_mjcf(FLOOR, "tip")
    ticks = itertools.count(0.0, 1e-3)
    late = solve(chain, [2.0, 0.0, 0.0], mode="position", timeout=1.0, first_timeout=0.02, clock=lambda: next(ticks))
    ticks = itertools.count(0.0, 1e-3)
    full = solve(chain, [2.0, 0.0, 0.0], mode="position", timeout=1.0, clock=lambda: next(ticks))
    assert not late.success and late.reason is StopReason.TIMEOUT
    assert late.restarts < 20 < full.restarts
    assert late.position_error == pytest.approx(full.position_error, abs=1e-6)  # the same closest point
    target = chain.fk(chain.random(np.random.default_rng(3)))[:3, 3]
    ticks = itertools.count(0.0, 1e-3)
    many = solve(chain, target, mode="position", timeout=1.0, first_timeout=0.02, solutions=8, clock=lambda: next(ticks))
    assert many.success and many.restarts >= 7  # eight solutions, well past the first budget
    with pytest.raises(ValueError, match="first_timeout"):
        solve(chain, target, mode="position", first_timeout=0.0)


def test_orientation_weights_of_zero_free_the_rotation(shared_arms: Path) -> None:
    chain = Chain.from_mjcf(shared_arms / "so101_menagerie.xml", "gripperframe")
    rng = np.random.default_rng(10)
    X = chain.fk(chain.random(rng))
    X[:3, :3] = np.eye(3)  # an orientation this 5-DOF arm cannot take at that point
    free = solve(chain, X, weights=[1, 1, 1, 0, 0, 0], **BUDGET)
    assert free.success and free.orientation_error == 0.0
    assert np.linalg.norm(chain.fk(free.q)[:3, 3] - X[:3, 3]) <= TOL


# ---- several tips, rest pose, collisions ---------------------------------------------------------------
def test_several_tips_at_once() -> None:
    chain = Chain.from_mjcf(MIXED, ("left_tip", "right_tip"))
    rng = np.random.default_rng(11)
    solved = 0
    for _ in range(50):
        q = chain.random(rng)
        X_left, X_right = chain.fk(q, "left_tip"), chain.fk(q, "right_tip")
        tasks = [Task(X_left, tip="left_tip"), Task(X_right[:3, 3], tip="right_tip", mode="position", weights=[2, 2, 2])]
        result = solve(chain, tasks, **BUDGET)
        assert chain.within_limits(result.q)
        if result.success:
            solved += 1
            assert reached(chain, result.q, X_left, "pose", np.zeros(3))
            assert np.linalg.norm(chain.fk(result.q, "right_tip")[:3, 3] - X_right[:3, 3]) <= TOL
    assert solved >= 49


def test_rest_pose_is_approached_in_the_null_space(shared_arms: Path) -> None:
    chain = Chain.from_mjcf(shared_arms / "panda_menagerie.xml", "hand")
    home = chain.q_from_qpos(chain.model.key("home").qpos)
    rng = np.random.default_rng(12)
    closer = 0
    for _ in range(20):
        p = chain.fk(chain.random(rng))[:3, 3]
        plain = solve(chain, p, mode="position", **BUDGET)
        rested = solve(chain, p, mode="position", rest=home, **BUDGET)
        assert plain.success and rested.success
        assert np.linalg.norm(chain.fk(rested.q)[:3, 3] - p) <= 1e-6
        closer += np.linalg.norm(rested.q - home) < np.linalg.norm(plain.q - home) - 1e-3
    assert closer >= 18


def contacts(chain: Chain, q: np.ndarray) -> list[tuple[str, str]]:
    """MuJoCo's contacts at q, by body name, found independently of the solver."""
    model, data = chain.model, mujoco.MjData(chain.model)
    data.qpos[:] = chain.qpos(q)
    mujoco.mj_forward(model, data)
    return [(model.body(model.geom_bodyid[c.geom[0]]).name, model.body(model.geom_bodyid[c.geom[1]]).name)
            for c in data.contact[: data.ncon]]  # fmt: skip


def test_collision_check_picks_the_elbow_that_clears_the_floor() -> None:
    chain = Chain.from_mjcf(FLOOR, "tip")
    target, seed = [0.35, 0.0, 0.02], [-1.0, 1.5]  # the seed is near the elbow-down solution
    blind = solve(chain, target, seed, mode="position", **BUDGET)
    assert blind.success and ("world", "link1") in contacts(chain, blind.q)  # link 1 through the floor
    careful = solve(chain, target, seed, mode="position", check_collisions=True, **BUDGET)
    assert careful.success and careful.collisions == ()
    assert np.linalg.norm(chain.fk(careful.q)[:3, 3] - target) <= TOL
    # only the neighbour contact of the base block and link 1 remains, which does not count
    assert set(contacts(chain, careful.q)) <= {("link1", "base"), ("base", "link1")}


def test_a_target_reachable_only_in_collision_is_not_a_success() -> None:
    chain = Chain.from_mjcf(FLOOR, "tip")
    result = solve(chain, [0.35, 0.0, 0.0], mode="position", check_collisions=True, timeout=None, max_restarts=20)
    assert not result.success and result.reason is StopReason.MAX_RESTARTS
    assert result.position_error < 1e-6  # reached, but the tip's link is in the floor
    assert ("world", "link2") in result.collisions


# ---- misuse ------------------------------------------------------------------------------------------
@pytest.fixture
def so101m(shared_arms: Path) -> Chain:
    return Chain.from_mjcf(shared_arms / "so101_menagerie.xml", "gripperframe")


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"target": np.full((4, 4), np.nan)}, r"^target must be finite"),
        ({"target": np.eye(3)}, r"^target must have shape \(4, 4\)"),
        ({"target": np.diag([2.0, 1, 1, 1])}, r"^target must be a homogeneous transform"),
        ({"target": [0.1, 0.2, math.inf], "mode": "position"}, r"^target must be finite"),
        ({"target": [0.1, 0.2], "mode": "position"}, r"^target must have shape \(3,\)"),
        ({"target": [0.1, 0.0, 0.1], "mode": "axis"}, r"^mode 'axis' needs a direction"),
        ({"target": [0.1, 0.0, 0.1], "mode": "axis", "axis": [0, 0, 0]}, r"^axis must be a nonzero direction"),
        ({"target": np.eye(4), "mode": "axis", "tool_axis": [0, 0, math.nan]}, r"^tool_axis must be finite"),
        ({"target": np.eye(4), "mode": "orientation"}, r"^mode must be one of pose, position, axis"),
        ({"target": np.eye(4), "q0": np.zeros(6)}, r"^q0 must have shape \(5,\)"),
        ({"target": np.eye(4), "q0": [0, 0, math.nan, 0, 0]}, r"^q0 must be finite"),
        ({"target": np.eye(4), "rest": np.zeros(2)}, r"^rest must have shape \(5,\)"),
        ({"target": np.eye(4), "weights": [1, 1, 1]}, r"^weights must have shape \(6,\)"),
        ({"target": np.eye(4), "weights": [1, 1, 1, -1, 1, 1]}, r"^weights must be >= 0"),
        ({"target": np.eye(4), "timeout": 0.0}, r"^timeout must be positive"),
        ({"target": np.eye(4), "max_restarts": -1}, r"^max_restarts must be an integer >= 0"),
        ({"target": np.eye(4), "position_tolerance": math.nan}, r"^position_tolerance must be a positive number"),
    ],
)
def test_bad_input_raises_value_error_naming_the_argument(so101m: Chain, kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        solve(so101m, **kwargs)


def test_unknown_tip_in_a_task_lists_the_chain_tips(so101m: Chain) -> None:
    with pytest.raises(ModelError, match="unknown tip 'jaw'; this chain's tips: gripperframe"):
        solve(so101m, [Task(np.eye(4), tip="jaw")])


@pytest.mark.parametrize(
    ("kwargs", "given"),
    [({"mode": "position"}, "mode"), ({"axis": [0, 0, 1]}, "axis"), ({"weights": [1] * 6}, "weights"),
     ({"tool_axis": [1, 0, 0], "mode": "pose"}, "mode, tool_axis")],
)  # fmt: skip
def test_tasks_with_mode_axis_or_weights_arguments_are_refused(so101m: Chain, kwargs: dict, given: str) -> None:
    """A Task carries its own mode, axis, tool axis and weights: the same given to solve beside it
    would be ignored, so they are refused (regression: they were silently dropped)."""
    X = so101m.fk(so101m.mid_range())
    with pytest.raises(ValueError, match=f"^target is given as Task: set {given} in the Task, not as arguments to solve$"):
        solve(so101m, Task(X, mode="pose"), **kwargs)
    with pytest.raises(ValueError, match="^target is given as Task"):
        Solver(so101m).solve([Task(X)], **kwargs)
    assert solve(so101m, Task(X), **BUDGET).success  # the task alone is solved


def test_a_solver_keeps_its_chain_state_and_solves_as_the_one_call_form(so101m: Chain) -> None:
    """``Solver(chain).solve`` and ``solve(chain, ...)`` give the same answer; a second Solver of the
    same chain builds its own state (no module-level cache shared behind the caller's back)."""
    X = so101m.fk(so101m.random(np.random.default_rng(21)))
    a, b = Solver(so101m), Solver(so101m)
    first = a.solve(X, **BUDGET)
    assert first.success and np.array_equal(first.q, solve(so101m, X, **BUDGET).q)
    assert np.array_equal(a.solve(X, **BUDGET).q, first.q)  # kept state changes nothing
    assert a.table is a.table and a.table is not b.table
    np.testing.assert_array_equal(a.table.q, b.table.q)  # the table depends on the chain alone


def test_seed_outside_the_limits_is_clipped(so101m: Chain) -> None:
    X = so101m.fk(so101m.mid_range() + 0.2)
    result = solve(so101m, X, so101m.upper + 1.0, **BUDGET)
    assert result.success and so101m.within_limits(result.q)


def test_solver_internals_match_their_reference() -> None:
    """The unrolled normal-equation solver against numpy's least squares, for the shapes IK uses."""
    rng = np.random.default_rng(13)
    for m, n in [(6, 6), (6, 7), (6, 5), (3, 6), (5, 5), (6, 2), (8, 11), (6, 1), (3, 1)]:
        J, e = rng.normal(size=(m, n)), rng.normal(size=m)
        lam = 1e-3
        dq, _ = normal_solver(m, n)(tuple(map(tuple, J)), list(e), lam)
        expected = np.linalg.solve(J.T @ J + lam * np.eye(n), J.T @ e)
        np.testing.assert_allclose(dq, expected, atol=1e-9)


def test_rotation_error_log_map_near_zero_and_pi() -> None:
    """The orientation error's log map against MuJoCo's, including angles at and near 0 and pi."""
    rng = np.random.default_rng(14)
    for angle in [0.0, 1e-9, 1e-5, 0.3, 2.0, math.pi - 1e-3, math.pi - 1e-7, math.pi]:
        for _ in range(20):
            axis = rng.normal(size=3)
            axis /= np.linalg.norm(axis)
            quat, R = np.empty(4), np.empty(9)
            mujoco.mju_axisAngle2Quat(quat, axis, angle)
            mujoco.mju_quat2Mat(R, quat)
            wx, wy, wz, got = log_rotation(*R)
            assert got == pytest.approx(angle, abs=1e-9)
            w = np.array([wx, wy, wz])
            # at pi, +axis and -axis are the same rotation
            assert min(np.linalg.norm(w - angle * axis), np.linalg.norm(w + angle * axis)) < 1e-6
            if angle < math.pi - 1e-6:
                np.testing.assert_allclose(w, angle * axis, atol=1e-6)


def test_a_move_planned_again_after_the_arm_sagged_keeps_its_ik_answer_and_starts_where_the_arm_is(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``Arm.planner``: ``plan_and_execute`` plans again when the arm moved as torque went on; the target
    is the same, so the second plan keeps the first's IK answer (no second search) and only the path is
    made again, from the new pose, with the checks."""
    from armctl.controller.arm import Arm
    from armctl.controller.target import Target

    config = tmp_path / "empty.toml"
    config.write_text("")
    arm = Arm.load("koch", config)
    searches = []
    solve_once = arm.solve
    monkeypatch.setattr(arm, "solve", lambda *a, **k: searches.append(1) or solve_once(*a, **k))
    plan = arm.planner(Target.parse([0.2, 0.0, 0.1]))
    q0 = np.clip(np.zeros(len(arm.joint_names)), arm.lower, arm.upper)
    first = plan(q0)
    sagged = q0.copy()
    sagged[1] -= 0.1  # the shoulder dropped while torque went on
    again = plan(sagged)
    assert len(searches) == 1
    assert np.allclose(again.result.q, first.result.q) and again.mode == first.mode
    assert np.allclose(again.trajectory.sample(0.0), sagged) and np.allclose(again.goal, first.goal)
    assert np.allclose(first.trajectory.sample(0.0), q0)
