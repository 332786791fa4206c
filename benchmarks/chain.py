"""The benchmark's own view of a chain in a MuJoCo model: joints, limits, coordinates, FK.

The joints come from armctl's own reading of the model (``controller.kinematics``,
one source for which joints a chain holds, their order and ranges), with the
MuJoCo addresses the benchmark needs beside them; the judging stays independent
of armctl's kinematics: every solver, armctl included, is judged with MuJoCo's
FK (``mj_kinematics``) on the compiled model, through ``chain_fk``.

Coordinates ``q`` follow armctl's convention (and are exactly MuJoCo's qpos
for hinge and slide joints): a hinge is its angle [rad], a slide its
displacement [m], a ball joint a rotation vector [rad] (axis times angle) of
its local rotation, whose quaternion is MuJoCo's qpos entry. Limits: per
coordinate; a ball joint's range is a cone ``|r| <= cone`` (pi when the MJCF
sets none) with the box ``[-cone, cone]`` per component.

Frames: W world, B base body (W when none), E tip (site or body).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import mujoco
import numpy as np

from armctl.controller import chain_model
from armctl.controller.chain_model import JointKind
from armctl.controller.kinematics import Chain

#: Sampling range [rad] of hinges without limits.
UNLIMITED_HINGE_RANGE = (-math.pi, math.pi)
#: Sampling range [m] of slides without limits.
UNLIMITED_SLIDE_RANGE = (-1.0, 1.0)

HINGE = int(mujoco.mjtJoint.mjJNT_HINGE)
JointType = Literal["hinge", "slide", "ball"]


@dataclass(frozen=True, kw_only=True)
class ChainJoint(chain_model.ChainJoint):
    """One chain joint as armctl reads it (name, kind, index in q, size, ball cone [rad]) with its
    MuJoCo id and where it sits in qpos and qvel."""

    id: int
    qpos_adr: int
    dof_adr: int

    @property
    def type(self) -> JointType:
        """``"hinge"``, ``"slide"`` or ``"ball"``."""
        return self.kind.value  # type: ignore[return-value]


@dataclass(frozen=True)
class ChainInfo:
    """The joints from a base body to a tip in a compiled MuJoCo model.

    Attributes:
        model: The compiled model.
        tip: Tip name as given (site or body).
        tip_kind: ``"site"`` or ``"body"``.
        tip_id: Site or body id of the tip.
        base_body: Body id of the base (0 = world).
        joints: The chain's joints, base to tip.
        lower, upper: Per-coordinate ranges [rad or m], shape (n,) (sampling ranges
            for unlimited joints, the box of a ball joint's cone).
        limited: Whether each coordinate has a real limit, shape (n,).
        bodies: Body ids on the path below the base, base to tip.
    """

    model: mujoco.MjModel
    tip: str
    tip_kind: Literal["site", "body"]
    tip_id: int
    base_body: int
    joints: tuple[ChainJoint, ...]
    lower: np.ndarray
    upper: np.ndarray
    limited: np.ndarray
    bodies: tuple[int, ...]

    @property
    def n(self) -> int:
        """Number of coordinates of q."""
        return len(self.lower)

    @property
    def joint_names(self) -> tuple[str, ...]:
        """Joint names, base to tip."""
        return tuple(j.name for j in self.joints)

    @property
    def has_ball(self) -> bool:
        """Whether a ball joint is on the chain."""
        return any(j.type == "ball" for j in self.joints)

    @property
    def dof_adr(self) -> np.ndarray:
        """qvel (Jacobian column) addresses of the chain's dofs, shape (n,)."""
        return np.array([j.dof_adr + k for j in self.joints for k in range(j.size)], dtype=int)

    @property
    def tip_body(self) -> int:
        """Body id that carries the tip."""
        return int(self.model.site_bodyid[self.tip_id]) if self.tip_kind == "site" else self.tip_id

    def to_qpos(self, q: np.ndarray, qpos: np.ndarray | None = None) -> np.ndarray:
        """MuJoCo qpos with the chain at ``q`` (other joints at ``qpos0`` unless ``qpos`` is given), shape (nq,)."""
        out = np.array(self.model.qpos0 if qpos is None else qpos, dtype=float)
        for j in self.joints:
            if j.type == "ball":
                r = np.asarray(q[j.index:j.index + 3], dtype=float)
                angle = float(np.linalg.norm(r))
                quat = np.array([1.0, 0.0, 0.0, 0.0])
                if angle > 0.0:
                    mujoco.mju_axisAngle2Quat(quat, r / angle, angle)
                out[j.qpos_adr:j.qpos_adr + 4] = quat
            else:
                out[j.qpos_adr] = q[j.index]
        return out

    def from_qpos(self, qpos: np.ndarray) -> np.ndarray:
        """Chain coordinates q of a MuJoCo qpos, shape (n,) (ball joints: rotation vector, angle <= pi)."""
        q = np.empty(self.n)
        for j in self.joints:
            if j.type == "ball":
                quat = np.array(qpos[j.qpos_adr:j.qpos_adr + 4], dtype=float)
                quat /= np.linalg.norm(quat)
                v = np.empty(3)
                mujoco.mju_quat2Vel(v, quat, 1.0)
                q[j.index:j.index + 3] = v
            else:
                q[j.index] = qpos[j.qpos_adr]
        return q

    def within_limits(self, q: np.ndarray, slack: float = 0.0) -> bool:
        """Whether q is inside every range (ball joints: inside the cone), with ``slack`` [rad or m]."""
        for j in self.joints:
            s = slice(j.index, j.index + j.size)
            if j.type == "ball":
                if np.linalg.norm(q[s]) > j.cone + slack:  # type: ignore[operator]
                    return False
            elif np.any(q[s] < self.lower[s] - slack) or np.any(q[s] > self.upper[s] + slack):
                return False
        return True

    def sample(self, rng: np.random.Generator, count: int) -> np.ndarray:
        """``count`` configurations uniform within the limits (ball joints uniform in their cone's ball), shape (count, n)."""
        qs = rng.uniform(self.lower, self.upper, size=(count, self.n))
        for j in self.joints:
            if j.type != "ball":
                continue
            s = slice(j.index, j.index + 3)
            for row in qs:  # rejection from the box keeps the draw uniform in the ball
                while np.linalg.norm(row[s]) > j.cone:  # type: ignore[operator]
                    row[s] = rng.uniform(-j.cone, j.cone, size=3)  # type: ignore[operator]
        return qs


def name_of(model: mujoco.MjModel, obj: mujoco.mjtObj, i: int, prefix: str) -> str:
    """Name of a model object, or ``prefix<i>`` when it has none."""
    name = mujoco.mj_id2name(model, obj, i)
    return name if name else f"{prefix}{i}"


def load_model(mjcf: str | Path) -> mujoco.MjModel:
    """Compile an MJCF (or URDF) file; raises ``ValueError`` naming the file if it does not load."""
    try:
        return mujoco.MjModel.from_xml_path(str(mjcf))
    except (ValueError, OSError) as e:
        raise ValueError(f"cannot load model {mjcf}: {e}") from e


def chain_info(model: mujoco.MjModel, tip: str, base: str | None = None) -> ChainInfo:
    """Find the chain of hinge, slide and ball joints from ``base`` (default world) to ``tip``.

    ``tip`` is looked up as a site first, then as a body. Raises ``ValueError``
    (armctl's ``ModelError``) if a name is not found, the base is not an
    ancestor of the tip, or a free joint is on the path.
    """
    chain = Chain.from_model(model, tip, base)  # ModelError (a ValueError) naming what is wrong
    sid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, tip)
    if sid >= 0:
        kind: Literal["site", "body"] = "site"
        tip_id, body = sid, int(model.site_bodyid[sid])
    else:
        kind, tip_id = "body", mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, tip)
        body = tip_id
    base_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, base) if base else 0
    path = chain_model.body_path(model, base_id, body, tip, base)
    # the chain's joints in its q order are the path's, base to tip
    ids = [jid for b in path for jid in range(model.body_jntadr[b], model.body_jntadr[b] + model.body_jntnum[b])]
    joints: list[ChainJoint] = []
    lower: list[float] = []
    upper: list[float] = []
    limited: list[bool] = []
    for j, jid in zip(chain.joints, ids, strict=True):
        joints.append(ChainJoint(name=j.name, kind=j.kind, index=j.index, size=j.size, cone=j.cone, id=jid,
                                 qpos_adr=int(model.jnt_qposadr[jid]), dof_adr=int(model.jnt_dofadr[jid])))
        s = slice(j.index, j.index + j.size)
        lim = j.kind is JointKind.BALL or bool(model.jnt_limited[jid])
        if lim:
            lower += chain.lower[s].tolist()
            upper += chain.upper[s].tolist()
        else:
            lo, hi = UNLIMITED_HINGE_RANGE if j.kind is JointKind.HINGE else UNLIMITED_SLIDE_RANGE
            lower.append(lo)
            upper.append(hi)
        limited += [lim] * j.size
    return ChainInfo(model=model, tip=tip, tip_kind=kind, tip_id=tip_id, base_body=base_id,
                     joints=tuple(joints), lower=np.array(lower), upper=np.array(upper),
                     limited=np.array(limited, dtype=bool), bodies=tuple(path))


def transform(R: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Homogeneous 4x4 from a rotation (3, 3) and a translation (3,)."""
    X = np.eye(4)
    X[:3, :3] = R
    X[:3, 3] = p
    return X


def chain_fk(chain: ChainInfo, q: np.ndarray, data: mujoco.MjData | None = None) -> np.ndarray:
    """MuJoCo FK of the tip in the base frame: ``X_BE`` at chain coordinates ``q``, shape (4, 4).

    Other joints stay at ``qpos0``. Uses ``mj_kinematics`` only.
    """
    m = chain.model
    d = data if data is not None else mujoco.MjData(m)
    d.qpos[:] = chain.to_qpos(q)
    mujoco.mj_kinematics(m, d)
    if chain.tip_kind == "site":
        X_WE = transform(d.site_xmat[chain.tip_id].reshape(3, 3), d.site_xpos[chain.tip_id])
    else:
        X_WE = transform(d.xmat[chain.tip_id].reshape(3, 3), d.xpos[chain.tip_id])
    if chain.base_body == 0:
        return X_WE
    b = chain.base_body
    X_WB = transform(d.xmat[b].reshape(3, 3), d.xpos[b])
    return np.linalg.inv(X_WB) @ X_WE
