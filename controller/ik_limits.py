"""The chain's limits as the IK solver sees them: the box, ball cones, whole turns, neighbours.

``chain_data(chain)`` gathers, once per chain (a ``controller.ik.Solver`` keeps
it), the limits and the largest step per coordinate, the hinges with room for a
whole turn, and which bodies move with which joints (for the collision check);
``narrowed`` intersects it with a caller's narrower limits; ``clip`` projects a
configuration into the limits, ``near_seed`` shifts a solution by whole turns
towards the seed, ``collisions`` lists the body pairs in contact at q.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import mujoco
import numpy as np
from numpy.typing import ArrayLike

from armctl.controller.chain_model import JointKind
from armctl.controller.kinematics import Chain

__all__ = ["TURN", "ChainData", "chain_data", "clip", "collisions", "narrowed", "near_seed"]

_MAX_STEP = 1.0  # largest change of a hinge or ball coordinate per iteration [rad]
_SLIDE_STEP = 0.5  # ... of a slide, as a fraction of its travel (of 1 m when unlimited)
TURN = 2.0 * math.pi  # a whole turn [rad]
_INSIDE = 1.0 - 1e-12  # projection onto a ball's cone lands this fraction inside it


@dataclass(frozen=True)
class ChainData:
    """A chain's limits and bookkeeping in the solver's float form (see the module docstring)."""

    lower: tuple[float, ...]
    upper: tuple[float, ...]
    max_step: tuple[float, ...]  # per coordinate [rad or m]
    uniform_step: float | None  # the one max_step when all coordinates share it
    balls: tuple[tuple[int, float], ...]  # (first coordinate, cone [rad])
    turning: tuple[int, ...]  # hinges with room for a whole turn (shifted towards the seed)
    movers: tuple[frozenset[int], ...]  # per body: the chain joints between it and the world
    adjacent: frozenset[tuple[int, int]]  # body pairs joined by one joint (their contacts do not count)


def chain_data(chain: Chain) -> ChainData:
    """The chain's limits, step sizes and collision bookkeeping as the solver uses them."""
    steps, balls, turning = [], [], []
    for j in chain.joints:
        if j.kind is JointKind.BALL:
            balls.append((j.index, float(j.cone)))  # type: ignore[arg-type]
            steps += [_MAX_STEP] * 3
        elif j.kind is JointKind.HINGE:
            if not chain.upper[j.index] - chain.lower[j.index] < TURN:
                turning.append(j.index)
            steps.append(_MAX_STEP)
        else:  # a slide may move a fraction of its travel per step
            span = float(chain.upper[j.index] - chain.lower[j.index])
            steps.append(_SLIDE_STEP * (span if math.isfinite(span) else 1.0))
    model = chain.model
    index = {model.joint(name).id: i for i, name in enumerate(chain.joint_names)}
    movers: list[frozenset[int]] = [frozenset()]
    for b in range(1, model.nbody):
        own = {index[j] for j in range(model.body_jntadr[b], model.body_jntadr[b] + model.body_jntnum[b]) if j in index}
        movers.append(movers[int(model.body_parentid[b])] | own)
    # A jointed body (with the bodies welded to it) touches its parent by construction; the world
    # body itself is never a link's neighbour, so a floor still counts.
    adjacent = set()
    for b in range(1, model.nbody):
        parent = int(model.body_parentid[model.body_weldid[b]])
        if model.body_jntnum[model.body_weldid[b]] > 0 and parent != 0:
            adjacent |= {(b, parent), (parent, b)}
    uniform = steps[0] if len(set(steps)) == 1 else None
    return ChainData(tuple(chain.lower.tolist()), tuple(chain.upper.tolist()), tuple(steps), uniform,
                     tuple(balls), tuple(turning), tuple(movers), frozenset(adjacent))  # fmt: skip


def narrowed(chain: Chain, data: ChainData, limits: tuple[ArrayLike, ArrayLike]) -> ChainData:
    """``data`` with its limits intersected with ``limits`` = (lower, upper), shapes (n,)."""
    try:
        lower, upper = limits
    except (TypeError, ValueError) as e:
        raise ValueError(f"limits must be a pair (lower, upper); got {limits!r}") from e
    lo = np.maximum(np.asarray(lower, dtype=float).reshape(-1), chain.lower) if np.shape(lower) == (chain.n,) else None
    hi = np.minimum(np.asarray(upper, dtype=float).reshape(-1), chain.upper) if np.shape(upper) == (chain.n,) else None
    if lo is None or hi is None:
        raise ValueError(f"limits must be two arrays of shape ({chain.n},); got shapes {np.shape(lower)}, {np.shape(upper)}")
    if np.any(np.isnan(lo)) or np.any(np.isnan(hi)) or np.any(lo > hi):
        raise ValueError(f"limits must satisfy lower <= upper inside the chain's limits; got {lo.tolist()}, {hi.tolist()}")
    for j in chain.joints:
        if j.kind is JointKind.BALL:  # the cone is not a box: keep it
            lo[j.index : j.index + 3] = chain.lower[j.index : j.index + 3]
            hi[j.index : j.index + 3] = chain.upper[j.index : j.index + 3]
    turning = tuple(i for i in data.turning if not hi[i] - lo[i] < TURN)  # room for a whole turn still
    return dataclasses.replace(data, lower=tuple(lo.tolist()), upper=tuple(hi.tolist()), turning=turning)


def clip(data: ChainData, q: list[float], dq: list[float] | None = None, alpha: float = 1.0) -> tuple[list[float], bool]:
    """q (+ alpha dq) projected into the limits, and whether any coordinate was moved onto a limit."""
    if dq is not None:
        q = [x + alpha * d for x, d in zip(q, dq)]
    out = [lo if x < lo else hi if x > hi else x for x, lo, hi in zip(q, data.lower, data.upper)]
    touched = out != q
    for i, cone in data.balls:
        x, y, z = out[i : i + 3]
        angle = math.sqrt(x * x + y * y + z * z)
        if angle > cone:
            # limited: onto the cone (a hair inside, against rounding); unlimited: the same rotation
            k = _INSIDE * cone / angle if cone < math.pi else 1.0 - 2.0 * math.pi / angle
            out[i : i + 3] = [x * k, y * k, z * k]
    return out, touched


def collisions(chain: Chain, data: ChainData, mjdata: mujoco.MjData, q: list[float]) -> tuple[tuple[str, str], ...]:
    """Body pairs MuJoCo finds in contact at q, of bodies that are not neighbours (one joint apart)
    and whose relative pose depends on the chain's joints (so a base resting on the floor or a
    gripper's jaws at their fixed opening do not count)."""
    model = chain.model
    mjdata.qpos[:] = chain.qpos(q, mjdata.qpos)
    mujoco.mj_kinematics(model, mjdata)
    mujoco.mj_collision(model, mjdata)
    pairs: list[tuple[str, str]] = []
    for c in mjdata.contact[: mjdata.ncon]:
        b1, b2 = int(model.geom_bodyid[c.geom[0]]), int(model.geom_bodyid[c.geom[1]])
        if data.movers[b1] != data.movers[b2] and (b1, b2) not in data.adjacent:
            pair = (model.body(b1).name or "world", model.body(b2).name or "world")
            if pair not in pairs:
                pairs.append(pair)
    return tuple(pairs)


def near_seed(data: ChainData, q: list[float], seed: list[float]) -> list[float]:
    """Shift hinge angles by whole turns towards the seed where the limits allow (same pose)."""
    out = q
    for i in data.turning:
        x = q[i] + TURN * round((seed[i] - q[i]) / TURN)
        while x > data.upper[i]:
            x -= TURN
        while x < data.lower[i]:
            x += TURN
        if x != q[i]:
            out = out if out is not q else list(q)
            out[i] = x
    return out
