"""The IK's compiled attempts (``controller.ik_compiled``, the extra ``armctl[fast]``) against the
interpreter's: the same solves, target for target, on the shipped, Menagerie and random arms in
every mode, within narrowed limits, with a rest configuration, on unreachable targets and near
singular configurations (where the SVD step takes over); and the IK tests once more in the interpreter. Every success is judged by MuJoCo's forward kinematics of the model (not
by either solver's kernels). Skips where numba is not installed.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import mujoco
import numpy as np
import pytest

from armctl.controller import descent, ik, lsq
from armctl.controller.kinematics import Chain
from armctl.models.random_arm import random_arm
from tests.conftest import shipped

pytest.importorskip("numba", reason="the compiled attempts need the extra armctl[fast] (numba)")
from armctl.controller import ik_compiled

TOLERANCE = 1e-5  # [m] and [rad] (TRAC-IK's, the benchmark's)
TARGETS = 25  # per arm and mode
# Targets whose answers may differ: the two sum in another order, and a step accepted or refused by
# rounding sends a descent elsewhere. Measured: none of 200 per arm and mode on three random arms.
KNIFE_EDGES = 0.1


def mujoco_tip(chain: Chain, q: np.ndarray) -> np.ndarray:
    """X_BE (4, 4) by MuJoCo's forward kinematics of the model (the chain's joints set by name)."""
    model = chain.model
    data = mujoco.MjData(model)
    data.qpos[:] = chain.qpos(q)
    mujoco.mj_kinematics(model, data)
    tip = chain.tips[0]
    frame = data.site(tip) if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, tip) >= 0 else data.body(tip)
    X = np.eye(4)
    X[:3, :3], X[:3, 3] = frame.xmat.reshape(3, 3), frame.xpos
    return np.linalg.inv(chain.base_pose()) @ X


def solve_both(monkeypatch: pytest.MonkeyPatch, chain: Chain, target: np.ndarray, **kw: object) -> tuple[ik.IKResult, ik.IKResult]:
    """(interpreted, compiled) results of the same solve, each on a fresh Solver."""
    out = []
    for flag in ("0", "1"):
        monkeypatch.setenv("ARMCTL_COMPILED", flag)
        out.append(ik.Solver(chain).solve(target, **kw))
    assert ik.compiled_attempts() is ik_compiled
    return out[0], out[1]


def targets(chain: Chain, mode: str, tool: np.ndarray, count: int = TARGETS) -> list[tuple[np.ndarray, dict]]:
    """Reachable targets (forward kinematics of random joint values) with the solve's mode arguments."""
    out = []
    for q in chain.random(np.random.default_rng(7), count):
        X = chain.fk(q)
        if mode == "pose":
            out.append((X, {"mode": "pose"}))
        elif mode == "position":
            out.append((X[:3, 3], {"mode": "position"}))
        else:
            out.append((X[:3, 3], {"mode": "axis", "axis": X[:3, :3] @ tool, "tool_axis": tool}))
    return out


def check_success(chain: Chain, r: ik.IKResult, target: np.ndarray, kw: dict) -> None:
    """A success within the limits, on the target by MuJoCo's kinematics."""
    assert chain.within_limits(r.q)
    X = mujoco_tip(chain, r.q)
    p = target[:3, 3] if target.shape == (4, 4) else target
    assert np.max(np.abs(X[:3, 3] - p)) < 1.01 * TOLERANCE
    if kw["mode"] == "pose":
        R = X[:3, :3].T @ target[:3, :3]
        assert np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)) < 2.0 * TOLERANCE
    elif kw["mode"] == "axis":
        assert np.arccos(np.clip(X[:3, :3] @ kw["tool_axis"] @ kw["axis"], -1.0, 1.0)) < 2.0 * TOLERANCE


def compare(monkeypatch: pytest.MonkeyPatch, chain: Chain, cases: list[tuple[np.ndarray, dict]], **kw: object) -> None:
    """Both solvers on every case: as many successes, the same answers but on a few knife edges."""
    options = {"timeout": None, "max_restarts": 20, "position_tolerance": TOLERANCE,
               "orientation_tolerance": TOLERANCE, **kw}  # fmt: skip
    solved = [0, 0]
    same = 0
    for target, mode_kw in cases:
        a, b = solve_both(monkeypatch, chain, target, **mode_kw, **options)
        for k, r in enumerate((a, b)):
            solved[k] += r.success
            if r.success:
                check_success(chain, r, target, mode_kw)
            assert chain.within_limits(r.q)
        if a.success == b.success and a.restarts == b.restarts and np.allclose(a.q, b.q, atol=1e-6):
            same += 1
    assert abs(solved[0] - solved[1]) <= KNIFE_EDGES * len(cases), f"solved {solved} of {len(cases)}"
    assert same >= (1.0 - KNIFE_EDGES) * len(cases), f"{same} of {len(cases)} the same"
    assert solved[1] >= 0.9 * len(cases)


@pytest.mark.parametrize("mode", ["pose", "position", "axis"])
def test_compiled_attempts_solve_as_the_interpreter_on_the_ik_arms(
        monkeypatch: pytest.MonkeyPatch, ik_arm: tuple[Chain, np.ndarray], mode: str) -> None:  # fmt: skip
    chain, tool = ik_arm
    if mode == "pose" and chain.n < 6:
        pytest.skip("a 5-joint arm cannot reach general poses")
    compare(monkeypatch, chain, targets(chain, mode, tool))


@pytest.fixture(scope="module")
def random_chains(tmp_path_factory: pytest.TempPathFactory) -> list[Chain]:
    folder = tmp_path_factory.mktemp("random_arms")
    out = []
    for seed in range(6):
        path = folder / f"random_{seed}.xml"
        path.write_text(random_arm(seed), encoding="utf-8")
        out.append(Chain.from_mjcf(path, tip="tip"))
    return out


@pytest.mark.parametrize("mode", ["pose", "position", "axis"])
def test_compiled_attempts_solve_as_the_interpreter_on_random_arms(
        monkeypatch: pytest.MonkeyPatch, random_chains: list[Chain], mode: str) -> None:  # fmt: skip
    """Hinges and slides on random axes (slides on some of the arms)."""
    for chain in random_chains:
        compare(monkeypatch, chain, targets(chain, mode, np.array([0.0, 0.0, 1.0]), count=15))


def test_narrowed_limits_and_rest_are_kept(monkeypatch: pytest.MonkeyPatch, random_chains: list[Chain]) -> None:
    """Within a caller's narrower limits (the active set works on them) and with a rest configuration
    pulled towards in the null space of a position task (redundant chains): the same answers."""
    for chain in random_chains:
        lo, hi = chain.lower, chain.upper
        quarter = 0.25 * (hi - lo)
        narrow = (lo + quarter, hi - quarter)
        rng = np.random.default_rng(3)
        cases = []
        for _ in range(10):
            q = narrow[0] + (narrow[1] - narrow[0]) * rng.random(chain.n)
            cases.append((chain.fk(q)[:3, 3], {"mode": "position"}))
        compare(monkeypatch, chain, cases, limits=narrow, rest=chain.mid_range())
        for target, _ in cases:
            a, b = solve_both(monkeypatch, chain, target, mode="position", limits=narrow, rest=chain.mid_range(),
                              timeout=None)  # fmt: skip
            assert np.all(b.q >= narrow[0]) and np.all(b.q <= narrow[1])
            if a.success and b.success:  # both on the target, as near the rest (motion in the null space
                # magnifies rounding, so the two q may part by more than the task's tolerance)
                assert np.linalg.norm(b.q - chain.mid_range()) == pytest.approx(np.linalg.norm(a.q - chain.mid_range()),
                                                                                rel=1e-3, abs=1e-4)  # fmt: skip


def test_unreachable_targets_get_the_same_closest_configuration(monkeypatch: pytest.MonkeyPatch,
                                                                random_chains: list[Chain]) -> None:  # fmt: skip
    """Out of reach: no success, and the polished closest configuration and its distance agree."""
    for chain in random_chains:
        far = 3.0 * max(np.linalg.norm(chain.fk(q)[:3, 3]) for q in chain.random(np.random.default_rng(0), 50))
        for direction in ((1.0, 0.0, 0.0), (0.0, 0.6, 0.8)):
            a, b = solve_both(monkeypatch, chain, far * np.array(direction), mode="position", timeout=None,
                              max_restarts=5)  # fmt: skip
            assert not a.success and not b.success
            assert b.reason is ik.StopReason.MAX_RESTARTS
            assert b.position_error == pytest.approx(a.position_error, rel=1e-6)
            measured = np.linalg.norm(mujoco_tip(chain, b.q)[:3, 3] - far * np.array(direction))
            assert measured == pytest.approx(b.position_error, rel=1e-6)


@pytest.mark.parametrize("shape", [(3, 5), (3, 7), (6, 6), (6, 5), (5, 5), (5, 7)])
def test_svd_step_matches_the_interpreters(shape: tuple[int, int]) -> None:
    """The near-singular fallback (one-sided Jacobi SVD) against lsq.svd_step (LAPACK's), on full-rank
    and rank-deficient systems, wide and tall."""
    rng = np.random.default_rng(sum(shape))
    for rank in (min(shape), min(shape) - 1, 1):
        A = rng.normal(size=(shape[0], rank)) @ rng.normal(size=(rank, shape[1]))
        rhs = rng.normal(size=shape[0])
        for lam, cost in ((1e-12, 1e-3), (0.1, 1.0)):
            want = lsq.svd_step([tuple(r) for r in A.tolist()], rhs.tolist(), lam, cost)
            got = ik_compiled.svd_step(A, rhs, lam, cost)
            np.testing.assert_allclose(got, want, rtol=1e-7, atol=1e-9 * max(1.0, np.abs(want).max()))


# An SO-101 configuration within 6e-4 of a singular one (the smallest singular value of its position
# Jacobian over the largest; found by a grid over elbow and wrist): descents near it take the SVD step.
NEAR_SINGULAR_SO101 = (0.0, 0.3, -1.29434783, 0.03881746, 0.0)


def test_near_singular_solves_take_the_svd_step_as_the_interpreter_does(monkeypatch: pytest.MonkeyPatch) -> None:
    """Where the damped normal equations are too ill-conditioned, both take the SVD step (the
    interpreter's calls to it are counted, so the case is known to reach it) and end the same."""
    path, tip, base, _ = shipped("so101")
    chain = Chain.from_mjcf(path, tip, base)
    q = np.array(NEAR_SINGULAR_SO101)
    X = chain.fk(q)
    calls = []
    monkeypatch.setattr(descent, "svd_step", lambda *a: calls.append(1) or lsq.svd_step(*a))
    for offset, mode, extra in ((0.02, "axis", {"axis": X[:3, 0], "tool_axis": (1.0, 0.0, 0.0)}),
                                (0.1, "axis", {"axis": X[:3, 0], "tool_axis": (1.0, 0.0, 0.0)}),
                                (0.3, "position", {})):  # fmt: skip
        before = len(calls)
        a, b = solve_both(monkeypatch, chain, X[:3, 3], q0=q + offset, mode=mode, timeout=None, max_restarts=0,
                          **extra)  # fmt: skip
        assert len(calls) > before, f"the interpreter's descent did not take the SVD step ({mode}, {offset})"
        assert a.success and b.success
        check_success(chain, b, X[:3, 3], {"mode": mode, **extra})
        # a crawl along a near-singular valley magnifies rounding: the same end, give or take an
        # iteration; in mode "axis" (5 rows, 5 joints) the same q, in mode "position" one of a family
        assert abs(a.iterations - b.iterations) <= max(1, a.iterations // 20)
        if mode == "axis":
            np.testing.assert_allclose(b.q, a.q, atol=1e-6)


def test_the_ik_tests_pass_in_the_interpreter_too() -> None:
    """With numba installed the library solves compiled, so the IK tests run again with
    ARMCTL_COMPILED=0: the interpreter's attempts (the command line's, and a default install's)
    keep passing them."""
    root = Path(__file__).resolve().parents[1]
    env = dict(os.environ, ARMCTL_COMPILED="0")
    run = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-x",
                          "tests/test_ik.py", "tests/test_ik_batch.py", "tests/test_random_arms.py"],
                         cwd=root, env=env, capture_output=True, text=True, timeout=600)  # fmt: skip
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-2000:]
    assert " passed" in run.stdout


def test_the_switch_the_environment_overrides(monkeypatch: pytest.MonkeyPatch) -> None:
    """The library's default is the compiled attempts; prefer_compiled(False) (the command line's)
    turns them off unless ARMCTL_COMPILED=1; ARMCTL_COMPILED=0 turns them off everywhere."""
    monkeypatch.delenv("ARMCTL_COMPILED", raising=False)
    assert ik.compiled_attempts() is ik_compiled
    try:
        ik.prefer_compiled(False)
        assert ik.compiled_attempts() is None
        monkeypatch.setenv("ARMCTL_COMPILED", "1")
        assert ik.compiled_attempts() is ik_compiled
    finally:
        ik.prefer_compiled(True)
    monkeypatch.setenv("ARMCTL_COMPILED", "0")
    assert ik.compiled_attempts() is None
