"""Smoke test of the IK benchmark harness (benchmarks/ik.py): correctness only, never timing.

Checks that the success test judges answers right (an exact configuration
passes, a perturbed one, one outside the limits or a late one fails), that the
MJCF→URDF export reproduces MuJoCo's FK (shipped, Menagerie and random arms,
slides and arbitrary axes included, and as each installed URDF peer reads it),
that the harness runs armctl and each installed peer on a handful of targets,
and that ``--random K --start both`` gives random-arm cells from both starts.
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import mujoco
import numpy as np
import pytest

from benchmarks import ik as bench
from benchmarks import peers
from benchmarks.protocol import Checker, SolveOutput, Target, make_problem, run_cell, sample_targets
from benchmarks.chain import chain_fk
from benchmarks.urdf_export import export_urdf, max_fk_mismatch, urdf_fk

N_TARGETS = 20
#: A budget no machine misses, so these tests never depend on speed.
GENEROUS_BUDGET_S = 60.0
#: Random arms of the URDF checks: 0 and 1 have slides on axes off the body's own (1 two of them),
#: 7 a ``home`` keyframe clipped into the limits (zero lies outside two of its ranges).
RANDOM_SEEDS = (0, 1, 7)


def _project_problem(name: str = "so101"):
    from armctl import models

    if name not in models.available():
        pytest.skip(f"project arm {name!r} not in models/")
    return bench.project_problem(name)


@pytest.fixture(scope="module")
def so101():
    return _project_problem("so101")


@pytest.fixture(scope="module")
def so101_targets(so101):
    return sample_targets(so101, N_TARGETS, seed=0)


class _Replay:
    """A fake solver: returns the sampled configuration, optionally changed, with a fake clock step."""

    name = "replay"

    def __init__(self, targets, change=None, clock=None, step_s: float = 0.0):
        self._q = {id(t): q for t, q in zip(targets.targets, targets.q)}
        self._change = change or (lambda q: q)
        self._clock = clock
        self._step_s = step_s

    def unsupported(self, mode):
        return None

    def prepare(self, mode):
        pass

    def solve(self, target: Target, q0: np.ndarray) -> SolveOutput:
        if self._clock is not None:
            self._clock.now += self._step_s
        return SolveOutput(self._change(self._q[id(target)].copy()), 1)


class _FakeClock:
    def __init__(self):
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def test_exact_configuration_passes_every_mode(so101, so101_targets):
    checker = Checker(so101)
    for mode in so101.modes:
        for q, t in zip(so101_targets.q, so101_targets.targets):
            assert checker.judge(q, t, mode) == "ok"
            assert np.max(checker.errors(q, t, mode)) < 1e-12


def test_perturbed_configuration_fails(so101, so101_targets):
    checker = Checker(so101)
    q, t = so101_targets.q[0], so101_targets.targets[0]
    for j in range(so101.chain.n):
        bumped = q.copy()
        bumped[j] += 1e-3 if bumped[j] + 1e-3 < so101.chain.upper[j] else -1e-3
        assert checker.judge(bumped, t, "pose") == "error"
    outside = q.copy()
    outside[0] = so101.chain.upper[0] + 1e-3
    assert checker.judge(outside, t, "pose") == "limits"
    assert checker.judge(np.full(so101.chain.n, np.nan), t, "pose") == "invalid"
    assert checker.judge(q[:-1], t, "pose") == "invalid"
    assert checker.judge(None, t, "pose") == "no answer"


def test_rotation_about_the_tool_axis_fails_pose_but_passes_axis_mode():
    # the last SO-101 joint (wrist roll) turns the tip about its own x axis: the position and
    # the tool axis stay, the full orientation does not
    problem = _project_problem("so101")
    targets = sample_targets(problem, 5, seed=1)
    checker = Checker(problem)
    for q, t in zip(targets.q, targets.targets):
        rolled = q.copy()
        rolled[-1] += 0.01 if rolled[-1] + 0.01 < problem.chain.upper[-1] else -0.01
        assert checker.judge(rolled, t, "pose") == "error"
        if "axis" in problem.modes and np.allclose(problem.axis_E, [1.0, 0.0, 0.0]):
            errors = checker.errors(rolled, t, "axis")
            assert errors[3] < 1e-9


def test_harness_counts_perturbed_and_late_answers_as_failures(so101, so101_targets):
    checker = Checker(so101)
    exact = run_cell(_Replay(so101_targets), checker, so101_targets, "pose", budget_s=GENEROUS_BUDGET_S)
    assert (exact.attempted, exact.solved) == (N_TARGETS, N_TARGETS)
    off = run_cell(_Replay(so101_targets, change=lambda q: q + 1e-4), checker, so101_targets, "pose",
                   budget_s=GENEROUS_BUDGET_S)
    assert off.solved == 0 and sum(off.failures.values()) == N_TARGETS
    clock = _FakeClock()
    late = run_cell(_Replay(so101_targets, clock=clock, step_s=6e-3), checker, so101_targets, "pose",
                    budget_s=5e-3, clock=clock)
    assert late.solved == 0 and late.failures == {"timeout": N_TARGETS}


def test_urdf_export_reproduces_mujoco_fk(so101):
    urdf = export_urdf(so101.chain)
    assert urdf.joint_names == so101.chain.joint_names
    assert max_fk_mismatch(so101.chain, urdf, n=20) < 1e-12


def test_urdf_export_of_external_arms(shared_arms):
    for label, (file, tip, _) in bench.MENAGERIE.items():
        problem = make_problem(label, shared_arms / file, tip)
        urdf = export_urdf(problem.chain)
        assert max_fk_mismatch(problem.chain, urdf, n=10) < 1e-12, label


def test_urdf_export_of_random_arms_with_slides_and_arbitrary_axes(tmp_path: Path):
    kinds = set()
    for seed in RANDOM_SEEDS:
        problem = bench.random_problem(seed, tmp_path)
        m = problem.chain.model
        for j in problem.chain.joints:
            aligned = np.isclose(np.max(np.abs(m.jnt_axis[j.id])), 1.0)
            kinds.add((j.type, "aligned" if aligned else "oblique"))
        urdf = export_urdf(problem.chain)
        assert urdf.joint_names == problem.chain.joint_names
        assert max_fk_mismatch(problem.chain, urdf, n=20, seed=seed) < 1e-12, seed
    # the seeds cover what the check claims: slides and hinges on oblique axes
    assert {("slide", "oblique"), ("hinge", "oblique")} <= kinds


def _peer_fk(peer: str, solver, q: np.ndarray) -> np.ndarray:
    """The tip pose X_BE at ``q`` as the peer computes it from the URDF it loaded, shape (4, 4)."""
    if peer == "trac_ik":
        import pytracik

        return np.asarray(pytracik.fk(solver._solver, q))
    if peer == "ikpy":
        full = solver._full.copy()
        full[solver._active] = q
        return np.asarray(solver.chain.forward_kinematics(full))
    full = solver._q_neutral.copy()
    full[solver._offsets] = q
    solver.robot.state.q = full
    solver.robot.update_kinematics()
    return np.asarray(solver.robot.get_T_world_frame(solver._tip))


@pytest.mark.parametrize("peer", ["trac_ik", "ikpy", "placo"])
def test_urdf_peers_read_random_arms_as_mujoco_does(peer: str, tmp_path: Path):
    # slides and oblique axes as TRAC-IK (KDL), ikpy and placo (pinocchio) parse the exported URDF
    if importlib.util.find_spec({"trac_ik": "pytracik"}.get(peer, peer)) is None:
        pytest.skip(f"{peer} not installed")
    for seed in RANDOM_SEEDS:
        problem = bench.random_problem(seed, tmp_path)
        solver = peers.make_solver(peer, problem, tmp_path, GENEROUS_BUDGET_S)
        assert not isinstance(solver, peers.Unavailable), getattr(solver, "reason", "")
        for q in sample_targets(problem, 10, seed=seed).q:
            assert np.max(np.abs(_peer_fk(peer, solver, q) - chain_fk(problem.chain, q))) < 1e-9, (seed, q)


def test_urdf_export_handles_joint_anchor_and_reference(tmp_path: Path):
    # a hinge off the body origin with a nonzero reference angle, two joints in one body, a slide
    xml = """
    <mujoco>
      <worldbody>
        <body name="a" pos="0.1 0 0.2" euler="0.3 -0.2 0.5">
          <joint name="j1" type="hinge" axis="0 1 1" pos="0.05 0.02 0" ref="0.4" range="-2 2"/>
          <joint name="j2" type="hinge" axis="1 0 0" pos="0 0.03 0.01" range="-1 1"/>
          <geom size="0.01"/>
          <body name="b" pos="0 0 0.3" quat="0.5 0.5 0.5 0.5">
            <joint name="j3" type="slide" axis="0 0 1" ref="0.1" range="-0.2 0.2"/>
            <geom size="0.01"/>
            <site name="tip" pos="0.01 0.02 0.03" euler="1 0 0"/>
          </body>
        </body>
      </worldbody>
    </mujoco>"""
    path = tmp_path / "odd.xml"
    path.write_text(xml)
    problem = make_problem("odd", path, "tip")
    urdf = export_urdf(problem.chain)
    assert max_fk_mismatch(problem.chain, urdf, n=20) < 1e-12
    q = np.array([0.3, -0.4, 0.05])
    X = urdf_fk(urdf.xml, urdf.tip_link, dict(zip(urdf.joint_names, q)))
    assert np.allclose(X, chain_fk(problem.chain, q), atol=1e-12)


def test_planar_arm_is_position_only():
    problem = _project_problem("planar2")
    assert problem.modes == ("position",)
    assert set(problem.skipped) == {"pose", "axis"}


def test_armctl_answers_are_judged_by_fk(so101, so101_targets):
    pytest.importorskip("armctl.controller.ik")
    solver = peers.make_solver("armctl", so101, Path("."), GENEROUS_BUDGET_S)
    assert not isinstance(solver, peers.Unavailable), getattr(solver, "reason", "")
    checker = Checker(so101)
    for mode in so101.modes:
        cell = run_cell(solver, checker, so101_targets, mode, budget_s=GENEROUS_BUDGET_S, warmup=0)
        assert cell.attempted == N_TARGETS
        assert cell.solved + sum(cell.failures.values()) == N_TARGETS
        # every target is reachable by construction; armctl reaches (nearly) all of them
        assert cell.solved >= N_TARGETS - 1, (mode, cell.failures)


@pytest.mark.parametrize("peer", peers.PEERS)
def test_installed_peer_runs_through_the_harness(peer: str, so101, tmp_path: Path):
    module = {"trac_ik": "pytracik"}.get(peer, peer)
    if importlib.util.find_spec(module) is None:
        pytest.skip(f"{peer} not installed")
    solver = peers.make_solver(peer, so101, tmp_path, GENEROUS_BUDGET_S)
    assert not isinstance(solver, peers.Unavailable), getattr(solver, "reason", "")
    targets = sample_targets(so101, 5, seed=0)
    checker = Checker(so101)
    for mode in so101.modes:
        cell = run_cell(solver, checker, targets, mode, budget_s=GENEROUS_BUDGET_S, warmup=0)
        if cell.na:
            continue
        assert cell.attempted == 5
        assert cell.solved + sum(cell.failures.values()) == 5


def test_cli_writes_json(tmp_path: Path):
    _project_problem("so101")
    pytest.importorskip("armctl.controller.ik")
    out = tmp_path / "r.json"
    assert bench.main(["--arm", "so101", "--n", "5", "--solvers", "armctl", "--no-batch",
                       "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert {c["mode"] for c in doc["cells"]} == set(doc["arms"][0]["modes"])
    assert all(c["solver"] == "armctl" and c["attempted"] == 5 for c in doc["cells"])
    assert doc["machine"]["cores"] >= 1


def test_random_arms_from_both_starts_are_judged_by_fk(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    """``python benchmarks/ik.py --random 2 --start both --solvers armctl --n 20 --no-batch`` (with a
    budget no machine misses): a cell per random arm, mode and start; every success the run counts is
    a configuration inside the limits whose MuJoCo FK is within the tolerance of the target (re-checked
    here on the solver's answers, the rotation by its angle: each rotation-vector component below the
    tolerance bounds the angle by sqrt(3) times it); the home cells start from the model's ``home``
    keyframe (the joint zeros clipped into the limits)."""
    pytest.importorskip("armctl.controller.ik")
    from armctl.models.random_arm import random_arm

    seen: list[tuple[str, str, str, np.ndarray, int]] = []  # arm, mode, start, q0, answers judged ok
    real_run_cell = bench.run_cell

    def recording_run_cell(solver, checker, targets, mode, **kw):
        # the same solver and checker as the run, with every answer recorded and re-judged by FK
        start = kw.get("start", "mid")
        answers: list[np.ndarray | None] = []

        class Recording:
            name = solver.name

            def unsupported(self, m):
                return solver.unsupported(m)

            def prepare(self, m):
                solver.prepare(m)

            def solve(self, target, q0):
                out = solver.solve(target, q0)
                answers.append(out.q)
                seen_q0.append(q0.copy())
                return out

        seen_q0: list[np.ndarray] = []
        cell = real_run_cell(Recording(), checker, targets, mode, **kw)
        timed = answers[-cell.attempted:]  # after the warm-up calls
        problem = checker.problem
        ok = 0
        for q, t in zip(timed, targets.targets):
            if q is None or not problem.chain.within_limits(np.asarray(q), 1e-6):
                continue
            X = chain_fk(problem.chain, np.asarray(q))
            e = np.abs(X[:3, 3] - t.p_BT)
            ok_angle = True
            if mode == "pose":
                R = X[:3, :3].T @ t.R_BT
                ok_angle = np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)) < 3**0.5 * checker.tolerance
            elif mode == "axis":
                a = X[:3, :3] @ problem.axis_E
                ok_angle = np.arccos(np.clip(a @ t.d_B, -1.0, 1.0)) < checker.tolerance
            ok += bool(np.all(e < checker.tolerance) and ok_angle)
        assert all(np.array_equal(q0, seen_q0[0]) for q0 in seen_q0)  # one start per cell
        seen.append((problem.label, mode, start, seen_q0[0], ok))
        assert cell.solved <= ok, (problem.label, mode, start, cell.solved, ok)  # no success FK does not confirm
        return cell

    monkeypatch.setattr(bench, "run_cell", recording_run_cell)
    out = tmp_path / "r.json"
    assert bench.main(["--random", "2", "--start", "both", "--solvers", "armctl", "--n", "20", "--no-batch",
                       "--budget-ms", str(GENEROUS_BUDGET_S * 1e3), "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    arms = {a["label"]: a for a in doc["arms"]}
    assert set(arms) == {"random_0", "random_1"}
    cells = {(c["arm"], c["mode"], c["start"]): c for c in doc["cells"]}
    expected = {(a, m, s) for a in arms for m in arms[a]["modes"] for s in ("mid", "home")}
    assert set(cells) == expected and len(seen) == len(expected)
    for arm, mode, start, q0, ok in seen:
        c = cells[(arm, mode, start)]
        assert c["solver"] == "armctl" and c["attempted"] == 20 and c["solved"] <= ok
        model = mujoco.MjModel.from_xml_string(random_arm(int(arm.split("_")[1])))
        if start == "home":  # the keyframe, every joint at zero clipped into its range
            assert np.allclose(q0, model.key("home").qpos) and np.allclose(q0, arms[arm]["home"])
            assert np.allclose(q0, np.clip(0.0, model.jnt_range[:, 0], model.jnt_range[:, 1]))
        else:
            assert np.allclose(q0, model.jnt_range.mean(axis=1))
    # the goals judge each start
    assert {(g["arm"], g["mode"], g["start"]) for g in doc["goals"]} == expected
    # armctl reaches (nearly) every target from both starts (reachable by construction)
    assert all(c["solved"] >= 20 - 2 for c in doc["cells"]), [(k, c["solved"]) for k, c in cells.items()]


def test_arm_without_home_keyframe_has_no_home_cells(shared_arms, tmp_path: Path):
    # the Menagerie SO-101 has no keyframe: its home cells are left out and the run says so
    pytest.importorskip("armctl.controller.ik")
    out = tmp_path / "r.json"
    assert bench.main(["--arm", "so101_menagerie", "--start", "both", "--modes", "position", "--solvers", "armctl",
                       "--n", "5", "--no-batch", "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert {c["start"] for c in doc["cells"]} == {"mid"}
    assert doc["arms"][0]["home"] is None
    assert any("so101_menagerie" in s and "no 'home' keyframe" in s for s in doc["skipped"])


def test_ball_joint_coordinates_round_trip():
    # the gantry's wrist is a ball joint: q holds its rotation vector, sampled inside its cone
    problem = _project_problem("gantry")
    chain = problem.chain
    ball = next(j for j in chain.joints if j.type == "ball")
    targets = sample_targets(problem, 10, seed=0)
    checker = Checker(problem)
    for q, t in zip(targets.q, targets.targets):
        assert np.linalg.norm(q[ball.index:ball.index + 3]) <= ball.cone
        assert np.allclose(chain.from_qpos(chain.to_qpos(q)), q, atol=1e-12)
        assert checker.judge(q, t, "pose") == "ok"
    outside = targets.q[0].copy()
    outside[ball.index:ball.index + 3] = [ball.cone + 0.01, 0.0, 0.0]
    assert checker.judge(outside, targets.targets[0], "pose") == "limits"
    with pytest.raises(ValueError, match="ball joint"):
        export_urdf(chain)


def test_startup_benchmark_times_the_console_script_and_the_first_goal_on_the_wire(tmp_path: Path, capsys):
    """benchmarks/startup.py runs the installed armctl (ik, move in simulation, move over armctl sim-bus)
    and reports each cell; the bus cell's time comes from the bus's goal log, so a move that wrote no goal
    would fail it."""
    from benchmarks import startup

    out = tmp_path / "startup.json"
    assert startup.main(["--runs", "1", "--arms", "so101", "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    cells = doc["results"]["so101"]
    assert set(cells) == {"ik", "move", "move_bus"}
    assert all(0.05 < c["median_s"] < 30.0 and c["runs"] == 1 for c in cells.values()), cells
    printed = capsys.readouterr().out
    assert "armctl move --port: to first goal" in printed and "goal <= 0.5 s" in printed
