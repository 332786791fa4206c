"""Restart configurations for the IK: a coarse lookup table per chain.

When the descent from the caller's seed fails, the solver restarts from
configurations whose tip is near the target: once per chain (``build``; a
``controller.ik.Solver`` builds it before its clock starts and keeps it)
``TABLE_SIZE`` configurations are drawn within the limits from a fixed
RNG and their tip poses stored; for a target, the ``NEAREST`` of them closest in
task space come first, nearest first. The distance adds the squared position
error relative to the chain's reach and, in modes "pose" and "axis", a
rotation term (2 (1 - cos angle) ~ angle^2 [rad^2]) weighted by
``ROTATION_WEIGHT``. Deterministic: the table depends only on the chain.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from armctl.controller.kinematics import Chain
from armctl.controller.residuals import Goal

__all__ = ["NEAREST", "ROTATION_WEIGHT", "TABLE_SIZE", "Table", "build", "nearest"]

TABLE_SIZE = 1024  # configurations per chain
NEAREST = 32  # restarts taken from the table, before random ones
ROTATION_WEIGHT = 0.25  # [1/rad^2] against the position term [1/reach^2]
_TABLE_SEED = 20240


@dataclass(frozen=True)
class Table:
    """A chain's lookup table of configurations and their tip poses."""

    q: NDArray[np.float64]  # configurations, shape (M, n)
    features: NDArray[np.float64]  # per tip (p_BE [m], R_BE row-major, |p_BE|^2 [m^2]), shape (tips, M, 13)
    reach: float  # largest |p_BE| in the table [m] (a length scale for the distance)


def build(chain: Chain) -> Table:
    """The chain's table (a few milliseconds: a ``controller.ik.Solver`` builds it once and keeps it)."""
    rng = np.random.default_rng(_TABLE_SEED)
    q = chain.random(rng, TABLE_SIZE)
    poses = np.array([chain.kernel_fk(row) for row in q.tolist()]).transpose(1, 0, 2)  # (tips, M, 12)
    p = poses[:, :, 9:]
    reach = float(np.max(np.linalg.norm(p, axis=2)))
    features = np.concatenate([p, poses[:, :, :9], np.einsum("tmi,tmi->tm", p, p)[:, :, None]], axis=2)
    return Table(q, np.ascontiguousarray(features), reach if reach > 0.0 else 1.0)


def nearest(table: Table, goals: Sequence[Goal]) -> list[list[float]]:
    """The table's configurations nearest to the goal in task space, nearest first (none for
    several goals)."""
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
    d = table.features[g.tip] @ np.array(w)
    k = min(NEAREST, len(d))
    idx = np.argpartition(d, k - 1)[:k]
    return table.q[idx[np.argsort(d[idx])]].tolist()
