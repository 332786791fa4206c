"""A chain's geometry read out of a MuJoCo model: its joints, their fixed transforms and the tips.

``read(model, tips, base)`` walks the bodies from the base B to each tip E and
returns, per joint in MuJoCo's order (parent first), its ``ChainJoint`` and its
fixed transform X_PJ from the parent joint's moved frame (or B) to the joint
frame J (origin at the anchor, z along the axis, before the joint's motion),
and per tip the transform from its last joint's moved frame. Constants within
``_SNAP`` of 0 or +-1 are snapped so that the compiled kernel
(``controller.chain_kernel``) drops the terms of axis-permutation rotations.
Frames and conventions as in ``controller.kinematics``.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass

import mujoco
import numpy as np
from numpy.typing import ArrayLike, NDArray

from armctl.models.errors import ModelError

__all__ = ["ChainJoint", "JointKind", "Link", "body_path", "read"]

# Constants of the fixed transforms closer than this to 0 or +-1 are snapped, so
# that the compiled kernel drops terms of axis-permutation rotations.
_SNAP = 1e-12


class JointKind(enum.Enum):
    """Joint types a chain can hold (MuJoCo's names)."""

    HINGE = "hinge"  # revolute / pin, 1 coordinate [rad]
    SLIDE = "slide"  # prismatic, 1 coordinate [m]
    BALL = "ball"  # spherical, 3 coordinates: rotation vector [rad]


@dataclass(frozen=True)
class ChainJoint:
    """One joint of a chain: its MJCF name, kind and where it sits in ``q``.

    ``index``: first entry in ``q``; ``size``: 1 (hinge, slide) or 3 (ball);
    ``cone``: a ball joint's largest rotation angle [rad] (None otherwise).
    """

    name: str
    kind: JointKind
    index: int
    size: int
    cone: float | None = None


@dataclass(frozen=True)
class Link:
    """A joint as the compiler sees it: its fixed transform from the parent's moved frame."""

    joint: ChainJoint
    parent: int  # index of the parent link, -1 = base frame B
    X_PJ: tuple[float, ...]  # 12 floats: R row-major (9), then p (3)
    qposadr: int



def _snap(values: NDArray[np.float64]) -> tuple[float, ...]:
    out = []
    for v in values.ravel():
        for c in (0.0, 1.0, -1.0):
            if abs(v - c) < _SNAP:
                v = c
                break
        out.append(float(v) + 0.0)  # + 0.0 turns -0.0 into 0.0
    return tuple(out)


def _pose(pos: ArrayLike, quat: ArrayLike) -> NDArray[np.float64]:
    X = np.eye(4)
    R = np.empty(9)
    mujoco.mju_quat2Mat(R, np.asarray(quat, dtype=float))
    X[:3, :3] = R.reshape(3, 3)
    X[:3, 3] = pos
    return X


def _translation(p: ArrayLike) -> NDArray[np.float64]:
    X = np.eye(4)
    X[:3, 3] = p
    return X


def _rotation(R: NDArray[np.float64]) -> NDArray[np.float64]:
    X = np.eye(4)
    X[:3, :3] = R
    return X


def _rot_z(angle: float) -> NDArray[np.float64]:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _align_z(axis: NDArray[np.float64]) -> NDArray[np.float64]:
    """A rotation R with R @ e_z = axis; exact permutations for coordinate axes."""
    a = axis / np.linalg.norm(axis)
    h = np.zeros(3)
    h[int(np.argmin(np.abs(a)))] = 1.0  # the coordinate axis least aligned with a
    x = h - (h @ a) * a
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(a, x), a])



def read(model: mujoco.MjModel, tips: Sequence[str], base: str | None) -> tuple[list[Link], list[tuple[int, tuple[float, ...]]]]:
    """The links (joints in q order, each with its fixed transform from its parent's moved frame)
    and the tip frames (parent link, X from its moved frame to the tip, 12 floats) of the chain from
    ``base`` (a body; None or "" = world) to ``tips`` (site or body names); ModelError for a name
    that is not in the model or a chain that cannot be built."""
    if not tips:
        raise ModelError("no tip given: name at least one site or body")
    base_id = 0
    if base:
        base_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, base)
        if base_id < 0:
            raise ModelError(f"unknown base body {base!r}; bodies: {', '.join(_names(model, 'body'))}")
    links: dict[int, Link] = {}  # by MuJoCo joint id
    tip_frames: list[tuple[int, NDArray[np.float64]]] = []  # (parent joint id, X_PE)
    for name in tips:
        site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, name)
        if site >= 0:
            body, X_bodyE = int(model.site_bodyid[site]), _pose(model.site_pos[site], model.site_quat[site])
        else:
            body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
            if body < 0:
                raise ModelError(
                    f"unknown tip {name!r}; sites: {', '.join(_names(model, 'site')) or 'none'}; "
                    f"bodies: {', '.join(_names(model, 'body'))}"
                )
            X_bodyE = np.eye(4)
        path = body_path(model, base_id, body, name, base)
        parent, X_PE = _walk(model, path, links)
        tip_frames.append((parent, X_PE @ X_bodyE))
    if not links:
        raise ModelError(f"no joints between base {base or 'world'!r} and tip {', '.join(tips)!r}")
    # MuJoCo numbers joints parent-first, so sorting by id orders the tree topologically.
    order = sorted(links)
    index = {jid: i for i, jid in enumerate(order)}
    dof = 0
    final: list[Link] = []
    for jid in order:
        link = links[jid]
        joint = ChainJoint(link.joint.name, link.joint.kind, dof, link.joint.size, link.joint.cone)
        dof += joint.size
        final.append(Link(joint, index[link.parent] if link.parent >= 0 else -1, link.X_PJ, link.qposadr))
    frames = [(index[p] if p >= 0 else -1, _snap(X[:3, :3]) + _snap(X[:3, 3])) for p, X in tip_frames]
    return final, frames


def _names(model: mujoco.MjModel, kind: str) -> list[str]:
    count = {"body": model.nbody, "site": model.nsite}[kind]
    obj = {"body": mujoco.mjtObj.mjOBJ_BODY, "site": mujoco.mjtObj.mjOBJ_SITE}[kind]
    return [mujoco.mj_id2name(model, obj, i) or f"#{i}" for i in range(count)]


def body_path(model: mujoco.MjModel, base_id: int, body: int, tip: str, base: str | None) -> list[int]:
    """Bodies strictly below the base down to ``body``, root first."""
    path = []
    b = body
    while b != base_id:
        if b == 0:
            raise ModelError(f"tip {tip!r} is not below base body {base!r}: pick a base on the path from the world to the tip")
        path.append(b)
        b = int(model.body_parentid[b])
    return path[::-1]


def _walk(model: mujoco.MjModel, path: list[int], links: dict[int, Link]) -> tuple[int, NDArray[np.float64]]:
    """Follow ``path`` adding its joints to ``links``; returns (last joint id or -1, X from its moved frame to the last body)."""
    parent, X = -1, np.eye(4)  # X: from the last joint's moved frame (or B) to the current frame
    for b in path:
        if model.body_mocapid[b] >= 0:
            raise ModelError(f"body {model.body(b).name!r} on the chain is a mocap body: it has no joints to solve for")
        X = X @ _pose(model.body_pos[b], model.body_quat[b])
        for jid in range(model.body_jntadr[b], model.body_jntadr[b] + model.body_jntnum[b]):
            kind = int(model.jnt_type[jid])
            name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, jid) or f"joint#{jid}"
            adr = int(model.jnt_qposadr[jid])
            p, axis, ref = model.jnt_pos[jid], model.jnt_axis[jid], float(model.qpos0[adr])
            if kind == mujoco.mjtJoint.mjJNT_HINGE:
                A = _rotation(_align_z(axis))
                X_PJ, after = X @ _translation(p) @ A, _rotation(_rot_z(-ref)) @ A.T @ _translation(-p)
                joint = ChainJoint(name, JointKind.HINGE, 0, 1)
            elif kind == mujoco.mjtJoint.mjJNT_SLIDE:
                A = _rotation(_align_z(axis))
                X_PJ, after = X @ A, _translation([0.0, 0.0, -ref]) @ A.T
                joint = ChainJoint(name, JointKind.SLIDE, 0, 1)
            elif kind == mujoco.mjtJoint.mjJNT_BALL:
                # MuJoCo's ball rotates about the anchor by the qpos quaternion, with no reference offset.
                X_PJ, after = X @ _translation(p), _translation(-p)
                cone = float(model.jnt_range[jid][1]) if model.jnt_limited[jid] else math.pi
                joint = ChainJoint(name, JointKind.BALL, 0, 3, min(cone, math.pi))
            else:
                raise ModelError(f"free joint {name!r} on the chain: give a base body below it (base=...)")
            if jid not in links:
                Xs = _snap(X_PJ[:3, :3]) + _snap(X_PJ[:3, 3])
                links[jid] = Link(joint, parent, Xs, adr)
            parent, X = jid, after
    return parent, X
