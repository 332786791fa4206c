"""Kinematic chains of MuJoCo models: forward kinematics, Jacobians, joint limits.

Frames (monogram notation: ``X_AB`` is the pose of frame B in frame A as a 4x4
homogeneous transform, ``p_AB`` the position of B's origin in A [m], ``R_AB``
the rotation, so ``X_AC = X_AB @ X_BC`` and ``inv(X_AB) = X_BA``):

- W: world frame of the model.
- B: base frame of the chain, a body's frame (W when no base is given).
- J: a joint frame: origin at the joint anchor, z along the joint axis (hinge
  and slide), before the joint's own motion.
- E: end effector, the chain's tip: a site's or a body's frame.
- T: a target frame for E (used by ``controller.ik``).

Conventions:

- ``q`` holds the chain's coordinates in MuJoCo's joint order, shape (n,): a
  hinge is its angle [rad] and a slide its displacement [m], exactly MuJoCo's
  ``qpos`` entry; a ball joint is a 3-vector rotation vector [rad] (axis times
  angle, ``|r| <= pi``) of its local rotation, whose quaternion is MuJoCo's
  ``qpos`` entry. ``Chain.qpos`` and ``Chain.q_from_qpos`` convert.
- ``fk(q)`` is ``X_BE``; ``jacobian(q)`` has shape (6, n), linear rows first,
  at the tip's origin and aligned with B (MuJoCo's world-aligned convention
  when B = W): ``[d/dt p_BE; w_BE] = J(q) @ dq/dt``. Ball columns are the
  derivative with respect to the rotation vector, so finite differences of
  ``fk`` in ``q`` reproduce them.
- Limits: ``lower``/``upper`` per coordinate (``-inf``/``inf`` for an
  unlimited hinge or slide); a ball joint's range is a cone on its rotation
  angle, ``|r| <= cone`` (pi when the MJCF sets none), and its box is
  ``[-cone, cone]`` per component.

Forward kinematics and the Jacobian are compiled once per chain into one
straight-line Python function over floats (``controller.chain_kernel``) from the
geometry read out of the model (``controller.chain_model``): for n <= 7 a
handful of numpy calls costs more than the arithmetic itself, and the fixed
transforms of real arms are mostly axis permutations whose zero terms can be
dropped at compile time.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from pathlib import Path

import mujoco
import numpy as np
from numpy.typing import ArrayLike, NDArray

from armctl.controller import chain_kernel, chain_model
from armctl.controller.chain_model import ChainJoint, JointKind, Link
from armctl.controller.codegen import Emitter, Entry
from armctl.models.errors import ModelError

__all__ = ["Chain"]

# Sampling range of joints without limits (random restarts, `Chain.random`).
_FREE_HINGE = math.pi  # [rad]
_FREE_SLIDE = 1.0  # [m]


class Chain:
    """The joints between a base frame B and one or more tips E of a MuJoCo model.

    Build with ``Chain.from_mjcf(path, tip, base=None)`` or ``Chain.from_model``;
    ``tip`` is a site or body name, or a sequence of them for a tree with
    several tips (the chain then holds the union of the joints on their paths).
    The model's geometry is read once, at construction.

    Attributes: ``model``; ``tips``; ``base`` (None = world); ``joints``
    (``ChainJoint`` in q order) and ``joint_names``; ``n`` (length of q);
    ``lower``/``upper`` (read-only arrays, shape (n,)). ``source`` is the
    generated kernel's Python text.

    Methods: ``fk(q, tip=None)`` -> X_BE (4, 4); ``jacobian(q, tip=None)`` ->
    (6, n); ``mid_range()``, ``random(rng)``, ``clip(q)``, ``within_limits(q)``;
    ``qpos(q)`` / ``q_from_qpos(qpos)`` to and from MuJoCo's qpos;
    ``tip_index(tip)``, ``tip_dofs(tip)``; ``check_q(q, name)``.

    The float kernels, for hot loops (no checks, no numpy): ``kernel_fk(q)``
    with q a sequence of n floats returns, per tip, 12 floats (R_BE row-major,
    then p_BE); ``kernel_fkjac(q)`` returns, per tip, (those 12 floats, the 6
    Jacobian rows as tuples of n floats).
    """

    def __init__(self, model: mujoco.MjModel, tips: Sequence[str], base: str | None, links: Sequence[Link],
                 tip_frames: Sequence[tuple[int, tuple[float, ...]]]) -> None:  # fmt: skip
        self.model = model
        self.tips: tuple[str, ...] = tuple(tips)
        self.base = base
        self._links = tuple(links)
        self._tip_frames = tuple(tip_frames)
        self.joints: tuple[ChainJoint, ...] = tuple(link.joint for link in links)
        self.joint_names: tuple[str, ...] = tuple(j.name for j in self.joints)
        self.n = sum(j.size for j in self.joints)
        lower, upper = [], []
        for link in links:
            j = link.joint
            if j.kind is JointKind.BALL:
                lower += [-j.cone] * 3  # type: ignore[operator]
                upper += [j.cone] * 3
            else:
                jid = model.joint(j.name).id
                limited = bool(model.jnt_limited[jid])
                lo, hi = model.jnt_range[jid] if limited else (-math.inf, math.inf)
                lower.append(float(lo))
                upper.append(float(hi))
        self.lower: NDArray[np.float64] = np.array(lower)
        self.upper: NDArray[np.float64] = np.array(upper)
        self.lower.flags.writeable = False
        self.upper.flags.writeable = False
        finite = np.isfinite(self.lower) & np.isfinite(self.upper)
        mid = np.where(finite, (np.where(finite, self.lower, 0.0) + np.where(finite, self.upper, 0.0)) / 2.0, 0.0)
        lo = np.where(np.isfinite(self.lower), self.lower, -_FREE_SLIDE)
        hi = np.where(np.isfinite(self.upper), self.upper, _FREE_SLIDE)
        self._balls = tuple(j for j in self.joints if j.kind is JointKind.BALL)
        for j in self.joints:
            if j.kind is JointKind.BALL:
                mid[j.index : j.index + 3] = 0.0
            elif j.kind is JointKind.HINGE and not math.isfinite(self.lower[j.index]):
                lo[j.index], hi[j.index] = -_FREE_HINGE, _FREE_HINGE
        self._mid = tuple(mid.tolist())
        self._sample_lo, self._sample_span = lo, hi - lo
        # Tips' dof masks: which coordinates move each tip.
        self._tip_dofs = tuple(frozenset(self._path_dofs(parent)) for parent, _ in self._tip_frames)
        self.source = chain_kernel.source(self._links, self._tip_frames, self.n)
        namespace: dict[str, object] = {"cos": math.cos, "sin": math.sin, "rotvec_terms": chain_kernel.rotvec_terms}
        exec(compile(self.source, f"<chain {'+'.join(self.tips)}>", "exec"), namespace)
        self.kernel_fk: Callable[[Sequence[float]], tuple[tuple[float, ...], ...]] = namespace["fk"]  # type: ignore[assignment]
        self.kernel_fkjac: Callable[[Sequence[float]], tuple[tuple[tuple[float, ...], tuple[tuple[float, ...], ...]], ...]]
        self.kernel_fkjac = namespace["fkjac"]  # type: ignore[assignment]


    # ---- construction -------------------------------------------------------------------
    @classmethod
    def from_mjcf(cls, path: str | Path, tip: str | Sequence[str], base: str | None = None) -> Chain:
        """Load an MJCF (or a URDF that MuJoCo compiles) and build the chain from ``base`` to ``tip``.

        Raises ModelError when the file does not load or a name is unknown.
        """
        path = Path(path)
        if not path.is_file():
            raise ModelError(f"model file not found: {path}")
        try:
            model = mujoco.MjModel.from_xml_path(str(path))
        except ValueError as e:
            raise ModelError(f"cannot load model {path}: {e}") from e
        return cls.from_model(model, tip, base)

    @classmethod
    def from_model(cls, model: mujoco.MjModel, tip: str | Sequence[str], base: str | None = None) -> Chain:
        """Build the chain from ``base`` (a body; None or "" = world) to ``tip`` (site/body name or names)."""
        tips = [tip] if isinstance(tip, str) else list(tip)
        links, frames = chain_model.read(model, tips, base)
        return cls(model, tips, base or None, links, frames)

    def base_pose(self) -> NDArray[np.float64]:
        """X_WB, shape (4, 4) [m]: the pose of the base frame B in the world W (the identity when the
        chain starts at the world), at the model's qpos0 (an arm's base is welded to the world)."""
        if self.base is None:
            return np.eye(4)
        data = mujoco.MjData(self.model)
        mujoco.mj_kinematics(self.model, data)
        b = self.model.body(self.base).id
        X = np.eye(4)
        X[:3, :3] = data.xmat[b].reshape(3, 3)
        X[:3, 3] = data.xpos[b]
        return X

    # ---- compiled kernel ----------------------------------------------------------------
    # ---- compiled kernel ----------------------------------------------------------------
    def _path_dofs(self, link: int) -> list[int]:
        dofs = []
        while link >= 0:
            j = self._links[link].joint
            dofs += range(j.index, j.index + j.size)
            link = self._links[link].parent
        return dofs

    def kernel_symbols(self, tip: int, em: Emitter) -> tuple[list[Entry], list[list[Entry]]]:
        """Emit into ``em`` the straight-line code of tip ``tip``'s pose and Jacobian as a function of
        a sequence ``q``: returns the pose's 12 entries (R_BE row-major, p_BE) and the Jacobian's
        columns (n lists of 6 entries, rows as in ``jacobian``), for kernels built on top
        (``controller.residuals``); run ``codegen.prune`` over the lines to drop what they do not use."""
        moved, frames, ball_jl = chain_kernel.emit_chain(em, self._links, self.n)
        return chain_kernel.emit_tip(em, self._links, self._tip_frames, self.n, tip, moved, frames, ball_jl)

    # ---- public evaluation ----------------------------------------------------------------
    def tip_index(self, tip: str | None) -> int:
        """Position of ``tip`` in ``tips`` (None: 0); ModelError listing the tips when unknown."""
        if tip is None:
            return 0
        try:
            return self.tips.index(tip)
        except ValueError:
            raise ModelError(f"unknown tip {tip!r}; this chain's tips: {', '.join(self.tips)}") from None

    def check_q(self, q: ArrayLike, name: str = "q") -> list[float]:
        """Validate q (shape (n,), finite) and return it as a list of floats; ValueError naming ``name``."""
        arr = np.asarray(q, dtype=float)
        if arr.shape != (self.n,):
            raise ValueError(f"{name} must have shape ({self.n},) for joints {', '.join(self.joint_names)}; got {arr.shape}")
        out = arr.tolist()
        if not all(map(math.isfinite, out)):
            raise ValueError(f"{name} must be finite; got {out}")
        return out

    def array_kernel(self, name: str) -> Callable[..., tuple]:
        """The generated kernel ``name`` ("fk" or "fkjac") compiled over numpy arrays: it takes q as n
        arrays of shape (m,) and gives per tip the entries of ``kernel_fk`` / ``kernel_fkjac`` as arrays
        (constant entries stay floats). For chains without ball joints (their terms branch per value)."""
        namespace: dict[str, object] = {"cos": np.cos, "sin": np.sin}
        exec(compile(self.source, f"<batched chain {'+'.join(self.tips)}>", "exec"), namespace)  # noqa: S102
        return namespace[name]  # type: ignore[return-value]

    def fk(self, q: ArrayLike, tip: str | None = None) -> NDArray[np.float64]:
        """Tip pose X_BE, shape (4, 4) [m]; ``tip`` picks one of several tips (default: the first)."""
        T = self.kernel_fk(self.check_q(q))[self.tip_index(tip)]
        X = np.eye(4)
        X[:3, :3] = np.reshape(T[:9], (3, 3))
        X[:3, 3] = T[9:]
        return X

    def jacobian(self, q: ArrayLike, tip: str | None = None) -> NDArray[np.float64]:
        """Jacobian at the tip, shape (6, n): rows (v_x, v_y, v_z [m/unit], w_x, w_y, w_z [rad/unit]) in B."""
        return np.array(self.kernel_fkjac(self.check_q(q))[self.tip_index(tip)][1])

    def tip_dofs(self, tip: str | None = None) -> frozenset[int]:
        """Indices of the coordinates that move ``tip``."""
        return self._tip_dofs[self.tip_index(tip)]

    # ---- limits and coordinates -------------------------------------------------------------
    def mid_range(self) -> NDArray[np.float64]:
        """Middle of every limited range, 0 for unlimited coordinates and ball joints, shape (n,)."""
        return np.array(self._mid)

    def clip(self, q: ArrayLike) -> NDArray[np.float64]:
        """Project q into the limits: clip to the box, scale ball rotation vectors into their cone."""
        out = np.clip(np.asarray(q, dtype=float), self.lower, self.upper)
        for j in self.joints:
            if j.kind is JointKind.BALL:
                r = out[j.index : j.index + 3]
                angle = float(np.linalg.norm(r))
                if angle > j.cone:  # type: ignore[operator]
                    r *= (1.0 - 1e-12) * j.cone / angle  # a hair inside, so rounding cannot leave the cone
        return out

    def within_limits(self, q: ArrayLike, tol: float = 0.0) -> bool:
        """True when q is inside every limit (within ``tol`` [rad or m])."""
        q = np.asarray(q, dtype=float)
        if np.any(q < self.lower - tol) or np.any(q > self.upper + tol):
            return False
        return all(
            np.linalg.norm(q[j.index : j.index + 3]) <= j.cone + tol  # type: ignore[operator]
            for j in self.joints
            if j.kind is JointKind.BALL
        )

    def random(self, rng: np.random.Generator, size: int | None = None) -> NDArray[np.float64]:
        """A random q within the limits, shape (n,) (or ``size`` of them, shape (size, n)): uniform
        per limited coordinate; unlimited hinges in [-pi, pi], unlimited slides in [-1, 1] m; ball
        joints uniform in their cone's ball."""
        if size is None:
            q = self._sample_lo + self._sample_span * rng.random(self.n)
            for j in self._balls:
                v = rng.normal(size=3)
                q[j.index : j.index + 3] = v * (j.cone * rng.random() ** (1.0 / 3.0) / np.linalg.norm(v))  # type: ignore[operator]
            return q
        q = self._sample_lo + self._sample_span * rng.random((size, self.n))
        for j in self._balls:
            v = rng.normal(size=(size, 3))
            r = j.cone * rng.random(size) ** (1.0 / 3.0) / np.linalg.norm(v, axis=1)  # type: ignore[operator]
            q[:, j.index : j.index + 3] = v * r[:, None]
        return q

    def qpos(self, q: ArrayLike, qpos: ArrayLike | None = None) -> NDArray[np.float64]:
        """MuJoCo qpos, shape (model.nq,): ``qpos`` (default the model's qpos0) with the chain's joints set to q."""
        q = np.asarray(self.check_q(q))
        out = np.array(self.model.qpos0 if qpos is None else qpos, dtype=float)
        for link in self._links:
            j, a = link.joint, link.qposadr
            if j.kind is JointKind.BALL:
                mujoco.mju_axisAngle2Quat(out[a : a + 4], *_axis_angle(q[j.index : j.index + 3]))
            else:
                out[a] = q[j.index]
        return out

    def q_from_qpos(self, qpos: ArrayLike) -> NDArray[np.float64]:
        """The chain's q, shape (n,), from a MuJoCo qpos, shape (model.nq,)."""
        qpos = np.asarray(qpos, dtype=float)
        q = np.empty(self.n)
        for link in self._links:
            j, a = link.joint, link.qposadr
            if j.kind is JointKind.BALL:
                quat = qpos[a : a + 4] / np.linalg.norm(qpos[a : a + 4])
                if quat[0] < 0:  # same rotation, angle <= pi
                    quat = -quat
                r = np.empty(3)
                mujoco.mju_quat2Vel(r, quat, 1.0)
                q[j.index : j.index + 3] = r
            else:
                q[j.index] = qpos[a]
        return q

    def __repr__(self) -> str:
        return f"Chain(base={self.base or 'world'!r}, tips={self.tips!r}, joints={self.joint_names!r})"



def _axis_angle(r: NDArray[np.float64]) -> tuple[NDArray[np.float64], float]:
    angle = float(np.linalg.norm(r))
    return (r / angle if angle > 0.0 else np.array([1.0, 0.0, 0.0])), angle


