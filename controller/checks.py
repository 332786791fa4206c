"""Physics-backed checks before a move: collisions and the torque to hold a pose.

Both run MuJoCo on a private ``MjData`` so the caller's model and data are
untouched:

- collisions: ``mj_forward`` at the pose, then every contact in ``data.contact``
  between bodies that are not kinematic neighbours (a body and its parent touch
  by design at the joint), named by body. Where the model has no floor plane, a
  floor at ``floor_height`` is checked geometrically against every moving geom's
  lowest point (the MJCF of an arm rarely includes the table it stands on).
- holding torque: ``mj_inverse`` with qvel = qacc = 0 gives ``qfrc_inverse``, the
  generalized force the actuators must supply to keep the pose still (gravity
  minus passive springs); each servo joint's share must be within
  ``margin * stall torque``.

Each check returns a list of human-readable problems; empty means go.

The same holding torque gives the servos' sag: a P-only position servo of
stiffness kp [N·m/rad] holds a load tau short of its goal by tau / kp.
``sag_offset`` turns that into the feed-forward ``controller.loop.run`` adds to
its goals (``goal_offset``).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import mujoco
import numpy as np
from numpy.typing import ArrayLike

from armctl.controller.trajectory import Trajectory
from armctl.models.errors import ModelError


def full_qpos(model: mujoco.MjModel, joint_names: Sequence[str], q: ArrayLike, qpos: ArrayLike | None = None) -> np.ndarray:
    """A full qpos, shape (nq,), with the named joints set to q [rad].

    Joints not named keep ``qpos`` (default: the model's qpos0).
    """
    out = np.array(model.qpos0 if qpos is None else qpos, dtype=float)
    if out.shape != (model.nq,):
        raise ValueError(f"qpos: expected shape ({model.nq},), got {out.shape}")
    q = np.asarray(q, dtype=float)
    if q.shape != (len(joint_names),):
        raise ValueError(f"q: expected shape ({len(joint_names)},), got {q.shape}")
    out[_qpos_addresses(model, joint_names)] = q
    return out


def check_goal(
    model: mujoco.MjModel,
    q_goal_full: ArrayLike,
    joint_names: Sequence[str],
    stall_torques: ArrayLike,
    margin: float = 0.8,
    *,
    floor_height: float | None = 0.0,
    penetration_tolerance: float = 1e-4,
    data: mujoco.MjData | None = None,
) -> list[str]:
    """Problems with holding the arm at ``q_goal_full`` (qpos, shape (nq,)); [] if none.

    joint_names: the servo-driven joints; stall_torques: their servos' stall
    torque [N·m], shape (len(joint_names),), at the joint (gear 1); margin: the
    fraction of stall a servo may use to hold the pose; floor_height [m]: a
    floor the model lacks (None: none); penetration_tolerance [m]: contacts
    shallower than this count as touching, not colliding; data: an MjData of ``model`` to work in
    (default a new one).
    """
    qpos = np.asarray(q_goal_full, dtype=float)
    if qpos.shape != (model.nq,):
        raise ValueError(f"q_goal_full: expected shape ({model.nq},), got {qpos.shape}")
    stall = np.asarray(stall_torques, dtype=float)
    if stall.shape != (len(joint_names),):
        raise ValueError(f"stall_torques: expected shape ({len(joint_names)},), got {stall.shape}")
    if not 0 < margin <= 1:
        raise ValueError(f"margin must be in (0, 1], got {margin!r}")
    joints = [_joint_id(model, name) for name in joint_names]

    problems = _range_problems(model, qpos, joints)
    data = mujoco.MjData(model) if data is None else data  # a caller checking many goals passes one of its own
    problems += _collisions(model, data, qpos, floor_height, penetration_tolerance)
    if problems:
        return problems  # limit and contact forces would make the torques meaningless

    for name, need, limit in zip(joint_names, np.abs(_holding(model, data, joints)), stall):
        if need > margin * limit:
            problems.append(
                f"{name} needs {need:.2f} N·m to hold this pose; its servo gives {limit:.2f} N·m "
                f"(margin {100 * margin:.0f}%)"
            )
    return problems


def penetration(model: mujoco.MjModel, joint_names: Sequence[str], q: ArrayLike) -> float:
    """Deepest contact penetration [m] with the named joints at q [rad or m] (0 when free)."""
    data = mujoco.MjData(model)
    data.qpos[:] = full_qpos(model, joint_names, q)
    mujoco.mj_forward(model, data)
    return max([0.0] + [-float(c.dist) for c in data.contact[: data.ncon]])


def holding_torques(model: mujoco.MjModel, qpos: ArrayLike, joint_names: Sequence[str]) -> np.ndarray:
    """Torque [N·m] (force [N] on a slide) each named joint's actuator must give to hold
    the arm still at qpos (shape (nq,)), signed along the joint axis; shape (len(joint_names),)."""
    qpos = np.asarray(qpos, dtype=float)
    if qpos.shape != (model.nq,):
        raise ValueError(f"qpos: expected shape ({model.nq},), got {qpos.shape}")
    data = mujoco.MjData(model)
    data.qpos[:] = qpos
    return _holding(model, data, [_joint_id(model, n) for n in joint_names])


def sag_offset(
    model: mujoco.MjModel,
    joint_names: Sequence[str],
    stiffness: ArrayLike,
    qpos: ArrayLike | None = None,
) -> Callable[[np.ndarray], np.ndarray]:
    """Feed-forward for P-only servos: q (n,) [rad] -> holding torque / stiffness (n,) [rad].

    stiffness: each servo's position gain kp [N·m/rad], shape (n,); qpos: the
    other joints' positions (default qpos0). Commanding q + offset(q) makes a
    servo that sags by tau / kp end at q. One private MjData, reused per call.
    """
    kp = np.asarray(stiffness, dtype=float)
    if kp.shape != (len(joint_names),) or not np.all(kp > 0):
        raise ValueError(f"stiffness: expected {len(joint_names)} positive values [N·m/rad], got {stiffness!r}")
    joints = [_joint_id(model, n) for n in joint_names]
    base = full_qpos(model, joint_names, np.zeros(len(joint_names)), qpos)
    addresses = model.jnt_qposadr[joints]
    data = mujoco.MjData(model)

    def offset(q: np.ndarray) -> np.ndarray:
        data.qpos[:] = base
        data.qpos[addresses] = q
        return _holding(model, data, joints) / kp

    return offset


def check_path(
    model: mujoco.MjModel,
    trajectory: Trajectory,
    joint_names: Sequence[str],
    *,
    qpos: ArrayLike | None = None,
    max_joint_step: float = 0.02,
    floor_height: float | None = 0.0,
    penetration_tolerance: float = 1e-4,
) -> list[str]:
    """Collisions along a trajectory of the named joints; [] if none.

    The path is sampled so no joint moves more than max_joint_step [rad] between
    samples; the other joints stay at ``qpos`` (default qpos0). Reports the first
    colliding sample with its time [s].
    """
    duration = trajectory.duration
    coarse = np.asarray(trajectory.sample(np.linspace(0.0, duration, 101)))
    travel = np.abs(np.diff(coarse, axis=0)).sum(axis=0).max()
    count = max(2, int(np.ceil(travel / max_joint_step)) + 1)
    times = np.linspace(0.0, duration, count)
    data = mujoco.MjData(model)
    for t, q in zip(times, np.asarray(trajectory.sample(times))):
        found = _collisions(model, data, full_qpos(model, joint_names, q, qpos), floor_height, penetration_tolerance)
        if found:
            return [f"at {t:.2f} s of {duration:.2f} s along the path: {p}" for p in found]
    return []


# ------------------------------------------------------------------ helpers
def _joint_id(model: mujoco.MjModel, name: str) -> int:
    j = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
    if j < 0:
        known = ", ".join(model.joint(i).name for i in range(model.njnt))
        raise ModelError(f"joint {name!r} is not in the model; its joints are: {known}")
    if int(model.jnt_type[j]) not in (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)):
        raise ModelError(f"joint {name!r} is not a hinge or slide joint, so no servo can drive it")
    return int(j)


def _qpos_addresses(model: mujoco.MjModel, joint_names: Sequence[str]) -> np.ndarray:
    return np.array([model.jnt_qposadr[_joint_id(model, n)] for n in joint_names], dtype=int)


def _holding(model: mujoco.MjModel, data: mujoco.MjData, joints: list[int]) -> np.ndarray:
    """qfrc_inverse at data.qpos with qvel = qacc = 0 on the given joints' dofs [N·m]."""
    data.qvel[:] = 0.0
    data.qacc[:] = 0.0  # holding still: no acceleration (mj_forward may have left the free fall here)
    mujoco.mj_inverse(model, data)
    return np.array([data.qfrc_inverse[model.jnt_dofadr[j]] for j in joints])


def _range_problems(model: mujoco.MjModel, qpos: np.ndarray, joints: list[int]) -> list[str]:
    problems = []
    for j in joints:
        if not model.jnt_limited[j]:
            continue
        lo, hi = model.jnt_range[j]
        q = qpos[model.jnt_qposadr[j]]
        if not lo <= q <= hi:
            problems.append(f"{model.joint(j).name} goal {q:.3f} rad is outside its range [{lo:.3f}, {hi:.3f}] rad")
    return problems


def _collisions(
    model: mujoco.MjModel, data: mujoco.MjData, qpos: np.ndarray, floor_height: float | None, tolerance: float
) -> list[str]:
    """Contacts at qpos between non-neighbouring bodies, and geoms below a floor the model lacks."""
    data.qpos[:] = qpos
    data.qvel[:] = 0.0
    mujoco.mj_forward(model, data)

    deepest: dict[tuple[str, str], float] = {}
    for c in data.contact[: data.ncon]:
        if c.dist >= -tolerance:
            continue
        b1, b2 = int(model.geom_bodyid[c.geom1]), int(model.geom_bodyid[c.geom2])
        if _neighbours(model, b1, b2):
            continue
        a, b = _label(model, b1, c.geom1), _label(model, b2, c.geom2)
        key = (b, a) if b1 == 0 else (a, b) if b2 == 0 else tuple(sorted((a, b)))  # the arm's body first
        deepest[key] = max(deepest.get(key, 0.0), -float(c.dist))
    problems = [f"'{a}' collides with '{b}' (penetration {1e3 * d:.1f} mm)" for (a, b), d in sorted(deepest.items())]

    if floor_height is not None and not _has_floor(model):
        below: dict[str, float] = {}
        for g in range(model.ngeom):
            b = int(model.geom_bodyid[g])
            if model.body_weldid[b] == 0 or not (model.geom_contype[g] or model.geom_conaffinity[g]):
                continue  # fixed to the world (the base stands on the floor), or not a collision geom
            depth = floor_height - _lowest_z(model, data, g)
            if depth > tolerance:
                name = model.body(b).name
                below[name] = max(below.get(name, 0.0), depth)
        if below:
            worst_first = sorted(below.items(), key=lambda item: -item[1])
            problems.append(
                f"below the floor (z = {floor_height:.3f} m): "
                + ", ".join(f"'{name}' by {1e3 * d:.1f} mm" for name, d in worst_first)
            )
    return problems


def _neighbours(model: mujoco.MjModel, b1: int, b2: int) -> bool:
    """Same rigid body, or parent and child across one joint (they touch at the joint by design).

    Geoms of the world body itself (a floor, a table, an obstacle) are never a
    neighbour; a base welded to the world is, to the first moving link.
    """
    if b1 == 0 or b2 == 0:
        return False
    w1, w2 = int(model.body_weldid[b1]), int(model.body_weldid[b2])
    if w1 == w2:
        return True
    p1 = int(model.body_weldid[model.body_parentid[w1]])
    p2 = int(model.body_weldid[model.body_parentid[w2]])
    return p1 == w2 or p2 == w1


def _label(model: mujoco.MjModel, body: int, geom: int) -> str:
    """A body's name; for the world body, its geom's (the floor, a table) instead."""
    if body == 0:
        return model.geom(geom).name or ("floor" if int(model.geom_type[geom]) == int(mujoco.mjtGeom.mjGEOM_PLANE) else "world")
    return model.body(body).name


def _has_floor(model: mujoco.MjModel) -> bool:
    planes = model.geom_type == int(mujoco.mjtGeom.mjGEOM_PLANE)
    collides = (model.geom_contype != 0) | (model.geom_conaffinity != 0)
    return bool(np.any(planes & collides))


def _lowest_z(model: mujoco.MjModel, data: mujoco.MjData, g: int) -> float:
    """World z [m] of the lowest point of geom g (exact for spheres, its rotated bounding box otherwise)."""
    z = float(data.geom_xpos[g, 2])
    if int(model.geom_type[g]) == int(mujoco.mjtGeom.mjGEOM_SPHERE):
        return z - float(model.geom_size[g, 0])
    R_WG = data.geom_xmat[g].reshape(3, 3)
    center, half = model.geom_aabb[g, :3], model.geom_aabb[g, 3:]  # box in the geom frame
    return z + float(R_WG[2] @ center) - float(np.abs(R_WG[2]) @ half)
