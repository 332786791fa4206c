"""``ik.solve_many``: many targets in one vectorised solve, judged by independent forward kinematics.

Targets are poses the arm can reach (FK of random configurations within the limits), for the shipped arms
and the Menagerie arms; every solution is checked with ``Chain.fk`` against its target and against the
limits, never by the solver's own error report.
"""

from __future__ import annotations

import numpy as np
import pytest

from armctl.controller.ik import solve, solve_many
from armctl.controller.kinematics import Chain
from tests.conftest import shipped
from tests.test_ik import TOL, reached

N = 300  # targets per arm and mode


def reachable(chain: Chain, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    q = chain.random(np.random.default_rng(seed), n)
    return q, np.array([chain.fk(x) for x in q])


@pytest.mark.parametrize("mode", ["position", "axis", "pose"])
def test_solve_many_reaches_reachable_targets_within_the_limits(ik_arm: tuple[Chain, np.ndarray], mode: str) -> None:
    chain, tool = ik_arm
    if mode == "pose" and chain.n < 6:
        pytest.skip("a 5-joint arm cannot reach arbitrary poses")
    _, X = reachable(chain, N, seed=3)
    targets = X if mode == "pose" else X[:, :3, 3]
    axis = X[:, :3, :3] @ tool if mode == "axis" else None
    r = solve_many(chain, targets, mode=mode, axis=axis, tool_axis=tool, position_tolerance=TOL,
                   orientation_tolerance=TOL)  # fmt: skip
    ok = np.array([reached(chain, q, x, mode, tool) for q, x in zip(r.q, X)])
    assert np.array_equal(ok, r.success), "the solver's success flags disagree with forward kinematics"
    assert ok.mean() >= 0.99, f"{ok.mean():.1%} of {N} reachable targets"
    assert np.all((r.q >= chain.lower - 1e-12) & (r.q <= chain.upper + 1e-12))


def test_solve_many_gives_what_solve_gives_target_for_target_near_the_seed() -> None:
    """Warm-started next to the answer, both descend to the same branch: the same q."""
    path, tip, base, _ = shipped("koch")
    chain = Chain.from_mjcf(path, tip, base)
    q_true, X = reachable(chain, 200, seed=5)
    q0 = np.clip(q_true + np.random.default_rng(6).normal(0.0, 0.05, q_true.shape), chain.lower, chain.upper)
    many = solve_many(chain, X[:, :3, 3], q0, mode="position", max_restarts=0)
    one = [solve(chain, X[i, :3, 3], q0[i], mode="position", max_restarts=0, timeout=None) for i in range(len(X))]
    both = many.success & np.array([r.success for r in one])
    assert both.mean() > 0.95
    gap = np.max(np.abs(many.q[both] - np.array([r.q for r in one])[both]), axis=1)
    assert np.median(gap) < 1e-4 and np.mean(gap < 1e-3) > 0.95, np.sort(gap)[-5:]


def test_solve_many_gives_what_solve_gives_where_the_answers_lie_on_a_limit() -> None:
    """Narrowed limits with the shoulder's answer on one of them: the batch pins coordinates at limits as
    ``solve`` does (each pin kept for the rest of the iteration), so the two descend to the same q."""
    path, tip, base, _ = shipped("so101")
    chain = Chain.from_mjcf(path, tip, base)
    mid, half = 0.5 * (chain.lower + chain.upper), 0.5 * (chain.upper - chain.lower)
    lo, hi = mid - 0.4 * half, mid + 0.4 * half
    rng = np.random.default_rng(1)
    q = lo + rng.random((300, chain.n)) * (hi - lo)
    q[:, 1] = np.where(rng.random(300) < 0.5, lo[1], hi[1])
    targets = np.array([chain.fk(x)[:3, 3] for x in q])
    q0 = np.clip(q + rng.normal(0.0, 0.3, q.shape), lo, hi)
    kw = {"mode": "position", "max_restarts": 0, "limits": (lo, hi), "position_tolerance": 1e-6}
    many = solve_many(chain, targets, q0, **kw)
    one = [solve(chain, t, q0[i], timeout=None, **kw) for i, t in enumerate(targets)]
    both = many.success & np.array([r.success for r in one])
    assert both.mean() > 0.95
    gap = np.max(np.abs(many.q[both] - np.array([r.q for r in one])[both]), axis=1)
    assert np.mean(gap < 1e-6) >= 0.99, np.sort(gap)[-5:]
    assert np.all((many.q >= lo - 1e-12) & (many.q <= hi + 1e-12))


def test_an_unreachable_target_gives_the_closest_configuration_and_no_success() -> None:
    path, tip, base, _ = shipped("so101")
    chain = Chain.from_mjcf(path, tip, base)
    targets = np.array([[0.2, 0.0, 0.15], [3.0, 0.0, 0.0]])
    r = solve_many(chain, targets, mode="position", max_restarts=4)
    assert r.success.tolist() == [True, False]
    far = chain.fk(r.q[1])[:3, 3]
    assert np.linalg.norm(far) > 0.3 and far[0] > 0.3  # stretched out towards it
    assert r.position_error[1] == pytest.approx(np.linalg.norm(far - targets[1]))


def test_a_chain_with_a_ball_joint_is_solved_target_by_target() -> None:
    path, tip, base, tool = shipped("gantry")
    chain = Chain.from_mjcf(path, tip, base)
    _, X = reachable(chain, 20, seed=2)
    r = solve_many(chain, X[:, :3, 3], mode="axis", axis=X[:, :3, :3] @ np.array(tool), tool_axis=tool,
                   position_tolerance=TOL, orientation_tolerance=TOL)  # fmt: skip
    ok = [reached(chain, q, x, "axis", np.array(tool)) for q, x in zip(r.q, X)]
    assert np.mean(ok) >= 0.95 and np.array_equal(ok, r.success)


@pytest.mark.parametrize(
    ("kwargs", "words"),
    [
        ({"targets": np.zeros((4, 2))}, "targets must be"),
        ({"targets": np.full((2, 3), np.nan)}, "finite"),
        ({"targets": np.zeros((2, 3)), "mode": "axis"}, "axis="),
        ({"targets": np.zeros((2, 3)), "mode": "spin"}, "mode must be"),
        ({"targets": np.zeros((2, 3)), "q0": np.zeros((3, 5))}, "q0 must have shape"),
    ],
)
def test_bad_input_is_named(kwargs: dict, words: str) -> None:
    path, tip, base, _ = shipped("so101")
    chain = Chain.from_mjcf(path, tip, base)
    with pytest.raises(ValueError, match=words):
        solve_many(chain, **kwargs)


@pytest.mark.parametrize(("k", "n"), [(3, 5), (6, 5), (5, 5), (6, 6), (6, 7), (6, 4)])
@pytest.mark.parametrize("m", [40, 1500])  # under and over CHOLESKY_MIN: LAPACK, and the factorisation over arrays
def test_the_damped_step_solves_its_normal_equations(k: int, n: int, m: int) -> None:
    """(J^T J + lam I) dq = J^T e to round-off for every target (backward error), also where two columns
    of J are the same (a rank-deficient J^T J) and the damping all but nothing; where J has full rank,
    the SVD's answer to 1e-9. (Rows that are the same make J J^T singular: with fewer rows than joints,
    at a damping of 1e-12, that step is good to about 1e-3 only; the solver's
    damping grows with the squared error, so such steps come only next to a solution.)"""
    from armctl.controller.ik_batch import _damped_step

    rng = np.random.default_rng(k * 100 + n + m)
    J = rng.standard_normal((m, k, n))
    J[: m // 5, :, -1] = J[: m // 5, :, 0]  # a fifth of them rank deficient
    e = rng.standard_normal((m, k))
    lam = 10.0 ** rng.uniform(-12.0, 0.0, m)
    dq = _damped_step(J, e, lam)
    A = np.einsum("mki,mkj->mij", J, J) + lam[:, None, None] * np.eye(n)
    b = np.einsum("mki,mk->mi", J, e)
    residual = np.linalg.norm(np.einsum("mij,mj->mi", A, dq) - b, axis=1)
    scale = np.linalg.norm(A, axis=(1, 2)) * np.linalg.norm(dq, axis=1) + np.linalg.norm(b, axis=1)
    assert np.all(residual <= 1e-12 * scale), np.max(residual / scale)
    U, s, Vt = np.linalg.svd(J[m // 5:], full_matrices=False)
    ref = np.einsum("mji,mj->mi", Vt, s / (s * s + lam[m // 5:, None]) * np.einsum("mkj,mk->mj", U, e[m // 5:]))
    assert np.allclose(dq[m // 5:], ref, rtol=1e-9, atol=1e-9 * np.abs(ref).max())


def test_a_search_begun_at_a_later_attempt_is_that_attempt_of_the_whole_search(tmp_path) -> None:
    """start_attempt=k starts at restart k (the lookup table's k-th nearest configuration, past the table
    the random start the whole search would draw) with the attempts before it counted as made: the same
    answer as the whole search, in fewer iterations."""
    from armctl.controller.seeds import NEAREST
    from armctl.models.random_arm import random_arm

    path, tip, base, _ = shipped("so101")
    so101 = Chain.from_mjcf(path, tip, base)
    (tmp_path / "random_5.xml").write_text(random_arm(5), encoding="utf-8")
    arm5 = Chain.from_mjcf(tmp_path / "random_5.xml", "tip")
    kw = {"mode": "pose", "position_tolerance": TOL, "orientation_tolerance": TOL, "timeout": None, "max_restarts": 100}
    cases = []
    for chain, n, seed in ((so101, 200, 11), (arm5, 400, 0)):
        X = np.array([chain.fk(q) for q in chain.random(np.random.default_rng(seed), n)])
        whole = [solve(chain, x, **kw) for x in X]
        table = [i for i, r in enumerate(whole) if r.success and 2 <= r.restarts <= NEAREST][:3]
        past = [i for i, r in enumerate(whole) if r.success and r.restarts > NEAREST + 1][:2]
        cases += [(chain, X[i], whole[i]) for i in table + past]
        assert table and (chain is so101 or past), "no target of the sample needed those restarts"
    for chain, x, whole in cases:
        later = solve(chain, x, start_attempt=whole.restarts, **kw)
        assert later.success and later.restarts == whole.restarts
        assert later.iterations < whole.iterations
        assert np.allclose(later.q, whole.q, atol=1e-12)
    for bad in (4, True, -1):
        with pytest.raises(ValueError, match="start_attempt must be"):
            solve(so101, cases[0][1], max_restarts=3, start_attempt=bad)


def test_the_batched_rotation_error_is_the_scalar_one_near_zero_and_near_half_a_turn() -> None:
    """solve_many's pose error, written entry by entry over the targets, against ``residuals.log_rotation``
    per target, for error rotations of every size, within 1e-9 rad of half a turn, and under 1e-5 rad."""
    from armctl.controller.ik_batch import _log_rotation
    from armctl.controller.residuals import log_rotation

    rng = np.random.default_rng(0)

    def rot(axis: np.ndarray, angle: float) -> np.ndarray:
        x, y, z = axis / np.linalg.norm(axis)
        k = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
        return np.eye(3) + np.sin(angle) * k + (1.0 - np.cos(angle)) * k @ k

    angles = np.r_[rng.uniform(0.0, np.pi, 300), np.pi - 10.0 ** rng.uniform(-9, -3, 50), 10.0 ** rng.uniform(-9, -5, 50)]
    m = len(angles)
    R = np.array([rot(rng.standard_normal(3), rng.uniform(0.0, np.pi)) for _ in range(m)])  # the tip's
    G = np.array([rot(rng.standard_normal(3), a) for a in angles]) @ R  # the targets: that far from the tip
    pose = np.zeros((12, m))
    pose[:9] = R.reshape(m, 9).T
    w, angle = _log_rotation(pose, np.ascontiguousarray(G.transpose(1, 2, 0)))
    ref = np.array([log_rotation(*(g @ r.T).reshape(-1).tolist()) for g, r in zip(G, R)])
    assert np.allclose(angle, angles, atol=1e-9) and np.allclose(ref[:, 3], angle, atol=1e-12)
    assert np.max(np.abs(w - ref[:, :3])) < 1e-9


def test_solve_many_runs_blas_on_one_thread_and_gives_the_threads_back(monkeypatch: pytest.MonkeyPatch) -> None:
    """Inside the batch BLAS has one thread (its spinning threads cost a third of the rate when another
    core is busy); after it, the process's setting is as it was."""
    from threadpoolctl import threadpool_info

    from armctl.controller import ik_batch

    def blas_threads() -> list[int]:
        return [p["num_threads"] for p in threadpool_info() if p["user_api"] == "blas"]

    seen: list[list[int]] = []
    original = ik_batch.solve_batch

    def spy(*args: object, **kwargs: object) -> object:
        seen.append(blas_threads())
        return original(*args, **kwargs)

    monkeypatch.setattr(ik_batch, "solve_batch", spy)
    path, tip, base, _ = shipped("so101")
    chain = Chain.from_mjcf(path, tip, base)
    before = blas_threads()
    if not before:
        pytest.skip("numpy's BLAS has no thread pool threadpoolctl knows")
    r = solve_many(chain, np.array([[0.2, 0.0, 0.15], [0.22, 0.05, 0.1]]), mode="position")
    assert r.success.all()
    assert seen and all(n == 1 for n in seen[0]), seen
    assert blas_threads() == before
