"""Restart configurations for the IK: a coarse lookup table per chain.

When the descent from the caller's seed fails, the solver restarts from
configurations whose tip is near the target: once per chain (``build``; a
``controller.ik.Solver`` builds it before its clock starts and keeps it)
``TABLE_SIZE`` configurations (``BALL_TABLE_SIZE`` with ball joints) are drawn
within the limits from a fixed RNG and their tip poses stored; for a target, the ``NEAREST`` of them closest in
task space come first, nearest first. ``solve_many`` looks in the first
``BATCH_ROWS`` only (its distances are one matrix of targets by rows). The distance adds the squared position
error relative to the chain's reach and, in modes "pose" and "axis", a
rotation term (2 (1 - cos angle) ~ angle^2 [rad^2]) weighted by
``ROTATION_WEIGHT``. Deterministic: the table depends only on the chain.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from armctl.controller.chain_model import JointKind
from armctl.controller.kinematics import Chain
from armctl.controller.residuals import Goal

__all__ = ["BALL_TABLE_SIZE", "BATCH_ROWS", "NEAREST", "ROTATION_WEIGHT", "TABLE_SIZE", "Table", "build", "nearest"]

# Configurations per chain. A pose has 6 dimensions, so a table 16 times larger has its nearest entry only
# 16^(1/6) = 1.6 times closer; on random 7-joint arms (benchmarks/ik.py) that took the pose solve rate at
# 5 ms from 94.6 % to 98.3 % (random_5) and 97.9 % to 99.0 % (random_3) against 1024 rows. The lookup then
# costs about 0.1 ms at a target's first restart; the table is built in one batched forward kinematics.
TABLE_SIZE = 16384
BALL_TABLE_SIZE = 1024  # with ball joints, whose kernel runs row by row (its rotation-vector terms branch)
BATCH_ROWS = 1024  # the rows ``solve_many`` looks in
NEAREST = 32  # restarts taken from the table, before random ones
# [1/rad^2] against the position term [1/reach^2]. With the 16,384-row table, pose targets on random 7-joint arms
# (1000 each, 5 ms) needed fewer restarts at 0.05-0.1 than at 0.25 (random_5: 98.6 % at 0.25, 98.8-99.1 % at
# 0.05-0.1; random_4: 98.3 %, 98.4-98.8 %); the shipped and Menagerie arms were the same at all three.
ROTATION_WEIGHT = 0.1
_TABLE_SEED = 20240


@dataclass(frozen=True)
class Table:
    """A chain's lookup table of configurations and their tip poses."""

    q: NDArray[np.float64]  # configurations, shape (M, n)
    # per tip and configuration (p_BE [m], R_BE row-major, |p_BE|^2 [m^2]), shape (tips, 13, M): one contiguous
    # row per feature, in single precision (the order of the distances needs no more; the lookup is half the time)
    features: NDArray[np.float32]
    reach: float  # largest |p_BE| in the table [m] (a length scale for the distance)


def build(chain: Chain) -> Table:
    """The chain's table (10-15 ms; a ``controller.ik.Solver`` builds it once and keeps it)."""
    rng = np.random.default_rng(_TABLE_SEED)
    if any(j.kind is JointKind.BALL for j in chain.joints):
        q = chain.random(rng, BALL_TABLE_SIZE)
        poses = np.array([chain.kernel_fk(row) for row in q.tolist()]).transpose(1, 0, 2)  # (tips, M, 12)
    else:
        q = chain.random(rng, TABLE_SIZE)
        tips = chain.array_kernel("fk")(list(q.T))  # every row at once
        poses = np.empty((len(tips), len(q), 12))
        for t, entries in enumerate(tips):
            for k, v in enumerate(entries):  # constant entries are floats: assignment broadcasts them
                poses[t, :, k] = v
    p = poses[:, :, 9:]
    reach = float(np.max(np.linalg.norm(p, axis=2)))
    features = np.concatenate([p, poses[:, :, :9], np.einsum("tmi,tmi->tm", p, p)[:, :, None]], axis=2)
    return Table(q, np.ascontiguousarray(features.transpose(0, 2, 1), dtype=np.float32), reach if reach > 0.0 else 1.0)


def nearest(table: Table, goals: Sequence[Goal],
            select: Callable[[NDArray[np.float32], NDArray[np.float32], int], NDArray[np.int64]] | None = None,
            ) -> list[list[float]]:  # fmt: skip
    """The table's configurations nearest to the goal in task space, nearest first (none for
    several goals). ``select(w, features, k)``: the indices of the k smallest ``w @ features``,
    smallest first, ties in row order (default numpy's; ``controller.ik_compiled`` has a compiled
    one, whose single-precision sums may round differently)."""
    if len(goals) != 1:
        return []
    g = goals[0]
    # The distance less its constant part (which does not change the order), as one product with
    # the features: |p_BE - p_BT|^2 = |p_BE|^2 - 2 p_BE . p_BT + const; in mode "pose"
    # 3 - trace(R_BE^T R_BT) = -sum R_BE * R_BT + const;
    # in mode "axis" -2 (R_BE tool) . d = -2 sum_ik R_BE[i, k] d_i tool_k.
    k2 = 1.0 / (table.reach * table.reach)
    px, py, pz = g.p
    w = [-2.0 * k2 * px, -2.0 * k2 * py, -2.0 * k2 * pz]
    if g.mode == "pose":  # trace(R_BE^T R_BT) = 1 + 2 cos(angle)
        w += [-ROTATION_WEIGHT * r for r in g.R]
    elif g.mode == "axis":  # (R_BE tool) . d = cos(angle)
        w += [-2.0 * ROTATION_WEIGHT * d * t for d in g.R for t in g.tool]
    else:
        w += [0.0] * 9
    w.append(k2)
    features = table.features[g.tip]
    k = min(NEAREST, features.shape[1])
    if select is not None:
        return table.q[select(np.array(w, dtype=np.float32), features, k)].tolist()
    d = np.array(w, dtype=np.float32) @ features
    idx = np.sort(np.argpartition(d, k - 1)[:k])  # ties in row order, as the compiled selection keeps them
    return table.q[idx[np.argsort(d[idx], kind="stable")]].tolist()
