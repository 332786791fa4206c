"""The IK's error terms and their Jacobian rows, per task mode.

Frames as in ``controller.kinematics`` (B base, E tip, T target); errors are
B-aligned like the chain's Jacobian, so ``J dq = e`` is the Newton step:

- pose: position p_BT - p_BE [m] and the rotation vector log(R_BT R_BE^T)
  [rad] (the tip-frame error log(R_BT^T R_BE) rotated into B by R_BE and
  negated: it points from E to T);
- position: p_BT - p_BE [m];
- axis: the position, then the angle [rad] from the tip's tool axis
  a = R_BE @ tool to the target direction d as a 2-D error along u, the axis
  of the rotation taking a to d, and v = a x u (0 by construction): rotation
  about a itself is free, so the angular rows are projected onto u and v.

An ``Evaluation`` is (errors, Jacobian rows, cost = sum of squared errors,
position error [m], angle error [rad]). ``evaluator(chain, goals)`` returns
f(q) -> Evaluation; for one unweighted goal it is a kernel generated per chain,
tip and mode (kept by the caller: a ``controller.ik.Solver`` owns its chain's) (``controller.codegen``): forward kinematics, Jacobian and the
error in one straight-line function, with the model's zero terms folded away.
"""

from __future__ import annotations

import functools
import math
import operator
from collections.abc import Callable, MutableMapping, Sequence
from dataclasses import dataclass

from armctl.controller.chain_kernel import rotvec_terms
from armctl.controller.codegen import Emitter, fmt, prune
from armctl.controller.kinematics import Chain

__all__ = ["Evaluation", "Goal", "axis_frame", "evaluator", "fused", "fused_source", "log_rotation"]

Evaluation = tuple[list[float], Sequence[tuple[float, ...]], float, float, float]


@dataclass(frozen=True)
class Goal:
    """A task in the solver's float form (built and checked by ``controller.ik``)."""

    tip: int
    mode: str
    p: tuple[float, ...]  # p_BT [m]
    R: tuple[float, ...]  # R_BT row-major (pose) or the target direction (axis) or ()
    tool: tuple[float, ...]  # tool axis in the tip frame (axis mode)
    w: tuple[float, ...] | None  # square roots of the row weights, None = all 1


def log_rotation(m00: float, m01: float, m02: float, m10: float, m11: float, m12: float,
                 m20: float, m21: float, m22: float) -> tuple[float, float, float, float]:  # fmt: skip
    """Rotation vector (x, y, z) [rad] and angle [rad] of a rotation matrix (log map, robust at 0 and pi).
    Scalar code only: ``controller.ik_compiled`` compiles this very function."""
    vx, vy, vz = m21 - m12, m02 - m20, m10 - m01  # 2 sin(angle) * axis
    s = 0.5 * math.sqrt(vx * vx + vy * vy + vz * vz)
    c = 0.5 * (m00 + m11 + m22 - 1.0)
    angle = math.atan2(s, c)
    if s > 1e-4 or c > 0.0:
        k = 0.5 + angle * angle / 12.0 if s < 1e-6 else 0.5 * angle / s
        return vx * k, vy * k, vz * k, angle
    # near pi the axis comes from the symmetric part: (R + R^T)/2 - c I = (1 - c) a a^T, read from
    # its largest diagonal entry's row
    d0, d1, d2 = m00 - c, m11 - c, m22 - c
    one_c = 1.0 - c
    if d0 >= d1 and d0 >= d2:
        a0 = math.sqrt(max(d0, 0.0) / one_c)
        a1, a2 = 0.5 * (m01 + m10) / (one_c * a0), 0.5 * (m02 + m20) / (one_c * a0)
    elif d1 >= d2:
        a1 = math.sqrt(max(d1, 0.0) / one_c)
        a0, a2 = 0.5 * (m01 + m10) / (one_c * a1), 0.5 * (m12 + m21) / (one_c * a1)
    else:
        a2 = math.sqrt(max(d2, 0.0) / one_c)
        a0, a1 = 0.5 * (m02 + m20) / (one_c * a2), 0.5 * (m12 + m21) / (one_c * a2)
    if a0 * vx + a1 * vy + a2 * vz < 0.0:
        a0, a1, a2 = -a0, -a1, -a2
    return a0 * angle, a1 * angle, a2 * angle, angle


def _pose_rows(g: Goal, out: tuple) -> Evaluation:
    P, J = out[g.tip]
    r00, r01, r02, r10, r11, r12, r20, r21, r22, px, py, pz = P
    tx, ty, tz = g.p
    ex, ey, ez = tx - px, ty - py, tz - pz
    t00, t01, t02, t10, t11, t12, t20, t21, t22 = g.R
    wx, wy, wz, angle = log_rotation(  # R_BT R_BE^T: B-aligned like the Jacobian
        t00 * r00 + t01 * r01 + t02 * r02, t00 * r10 + t01 * r11 + t02 * r12, t00 * r20 + t01 * r21 + t02 * r22,
        t10 * r00 + t11 * r01 + t12 * r02, t10 * r10 + t11 * r11 + t12 * r12, t10 * r20 + t11 * r21 + t12 * r22,
        t20 * r00 + t21 * r01 + t22 * r02, t20 * r10 + t21 * r11 + t22 * r12, t20 * r20 + t21 * r21 + t22 * r22,
    )  # fmt: skip
    pp = ex * ex + ey * ey + ez * ez
    return [ex, ey, ez, wx, wy, wz], J, pp + wx * wx + wy * wy + wz * wz, math.sqrt(pp), angle


def _position_rows(g: Goal, out: tuple) -> Evaluation:
    P, J = out[g.tip]
    tx, ty, tz = g.p
    ex, ey, ez = tx - P[9], ty - P[10], tz - P[11]
    pp = ex * ex + ey * ey + ez * ez
    return [ex, ey, ez], J[:3], pp, math.sqrt(pp), 0.0


def axis_frame(ax: float, ay: float, az: float, dx: float, dy: float, dz: float) -> tuple[float, ...]:
    """Angle [rad] from the tool axis a to the target direction d (both unit), the unit axis u of
    the rotation taking a to d (normal to a) and v = a x u: (angle, ux, uy, uz, vx, vy, vz).
    Scalar code only: ``controller.ik_compiled`` compiles this very function."""
    cx, cy, cz = ay * dz - az * dy, az * dx - ax * dz, ax * dy - ay * dx  # a x d
    s = math.sqrt(cx * cx + cy * cy + cz * cz)
    angle = math.atan2(s, ax * dx + ay * dy + az * dz)
    if s < 1e-12:  # aligned or opposite: any direction normal to a (across its smallest component)
        if abs(ax) <= abs(ay) and abs(ax) <= abs(az):
            cx, cy, cz = 0.0, az, -ay
        elif abs(ay) <= abs(az):
            cx, cy, cz = -az, 0.0, ax
        else:
            cx, cy, cz = ay, -ax, 0.0
        s = math.sqrt(cx * cx + cy * cy + cz * cz)
    ux, uy, uz = cx / s, cy / s, cz / s
    return angle, ux, uy, uz, ay * uz - az * uy, az * ux - ax * uz, ax * uy - ay * ux


def _axis_rows(g: Goal, out: tuple) -> Evaluation:
    P, J = out[g.tip]
    r00, r01, r02, r10, r11, r12, r20, r21, r22, px, py, pz = P
    tx, ty, tz = g.p
    ex, ey, ez = tx - px, ty - py, tz - pz
    ux, uy, uz = g.tool
    ax, ay, az = r00 * ux + r01 * uy + r02 * uz, r10 * ux + r11 * uy + r12 * uz, r20 * ux + r21 * uy + r22 * uz
    angle, ux, uy, uz, vx, vy, vz = axis_frame(ax, ay, az, *g.R)
    Jx, Jy, Jz = J[3], J[4], J[5]
    # Rotation about the tool axis itself is free: project the angular rows onto u and v.
    rows = (J[0], J[1], J[2],
            tuple([ux * a + uy * b + uz * c for a, b, c in zip(Jx, Jy, Jz)]),
            tuple([vx * a + vy * b + vz * c for a, b, c in zip(Jx, Jy, Jz)]))  # fmt: skip
    pp = ex * ex + ey * ey + ez * ez
    return [ex, ey, ez, angle, 0.0], rows, pp + angle * angle, math.sqrt(pp), angle


_ROW_FUNCTIONS = {"pose": _pose_rows, "position": _position_rows, "axis": _axis_rows}


def evaluator(chain: Chain, goals: Sequence[Goal],
              kernels: MutableMapping[tuple[int, str], Callable[..., Evaluation]]) -> Callable[[Sequence[float]], Evaluation]:  # fmt: skip
    """f(q) -> (weighted errors, weighted rows, cost, max position error [m], max angle [rad]).

    One unweighted goal (the common case) runs a kernel generated for the chain, tip and mode,
    kept in ``kernels`` (by (tip, mode); the caller's, a ``controller.ik.Solver``'s, cache);
    several goals or weights combine the chain's ``kernel_fkjac`` with the functions above."""
    if len(goals) == 1 and goals[0].w is None:
        g = goals[0]
        kernel = kernels.get((g.tip, g.mode))
        if kernel is None:
            kernel = kernels[g.tip, g.mode] = fused(chain, g.tip, g.mode)
        return functools.partial(kernel, g.p + g.tool + g.R)
    fkjac = chain.kernel_fkjac

    def several(q: Sequence[float]) -> Evaluation:
        out = fkjac(q)
        e: list[float] = []
        rows: list[tuple[float, ...]] = []
        pe = re = 0.0
        for g in goals:
            ge, grows, _, gp, gr = _ROW_FUNCTIONS[g.mode](g, out)
            if g.w is not None:
                # an axis with weight 0 is free: it does not count towards convergence either
                gp = math.sqrt(sum(x * x for w, x in zip(g.w[:3], ge) if w > 0.0))
                if g.mode == "pose":
                    gr = math.sqrt(sum(x * x for w, x in zip(g.w[3:], ge[3:]) if w > 0.0))
                elif g.mode == "axis" and g.w[3] == 0.0:
                    gr = 0.0
                ge = [w * x for w, x in zip(g.w, ge)]
                grows = [tuple([w * x for x in row]) for w, row in zip(g.w, grows)]
            e += ge
            rows += grows
            pe, re = max(pe, gp), max(re, gr)
        return e, rows, sum(map(operator.mul, e, e)), pe, re

    return several


# ---- generated kernels ------------------------------------------------------------------------
def fused(chain: Chain, tip: int, mode: str) -> Callable[..., Evaluation]:
    """f(g, q) -> Evaluation for one tip and mode, g = p_BT + tool axis + (R_BT row-major or d),
    compiled from ``fused_source`` (a millisecond or so: keep it, as ``evaluator`` does)."""
    source = fused_source(chain, tip, mode)
    namespace: dict[str, object] = {"cos": math.cos, "sin": math.sin, "sqrt": math.sqrt, "log_rotation": log_rotation,
                                    "axis_frame": axis_frame, "rotvec_terms": rotvec_terms}  # fmt: skip
    exec(compile(source, f"<residual {mode} {chain.tips[tip]}>", "exec"), namespace)
    return namespace["evaluate"]  # type: ignore[return-value]


def fused_source(chain: Chain, tip: int, mode: str) -> str:
    """Python source of the generated ``evaluate(g, q)`` (see ``evaluator``)."""
    em = Emitter()
    E, cols = chain.kernel_symbols(tip, em)
    n = chain.n

    def row(r: int) -> str:
        return "(" + ", ".join(fmt(cols[c][r]) for c in range(n)) + ",)"

    em.lines += [f"    ex = tx - {fmt(E[9])}; ey = ty - {fmt(E[10])}; ez = tz - {fmt(E[11])}",
                 "    pp = ex*ex + ey*ey + ez*ez"]  # fmt: skip
    if mode == "pose":
        unpack = "    tx, ty, tz, t00, t01, t02, t10, t11, t12, t20, t21, t22 = g"
        # R_BT R_BE^T, entry (i, j) = sum_k R_BT[i, k] R_BE[j, k]
        m = [fmt(em.lin([(f"t{i}{k}", E[3 * j + k]) for k in range(3)])) for i in range(3) for j in range(3)]
        em.lines.append(f"    wx, wy, wz, angle = log_rotation({', '.join(m)})")
        ret = (f"    return [ex, ey, ez, wx, wy, wz], ({', '.join(row(r) for r in range(6))}), "
               "pp + wx*wx + wy*wy + wz*wz, sqrt(pp), angle")  # fmt: skip
    elif mode == "position":
        unpack = "    tx, ty, tz = g"
        ret = f"    return [ex, ey, ez], ({', '.join(row(r) for r in range(3))}), pp, sqrt(pp), 0.0"
    else:
        unpack = "    tx, ty, tz, ux, uy, uz, dx, dy, dz = g"
        a = [fmt(em.lin([(E[3 * i + k], u) for k, u in enumerate(("ux", "uy", "uz"))])) for i in range(3)]
        em.lines.append(f"    angle, nx, ny, nz, mx, my, mz = axis_frame({', '.join(a)}, dx, dy, dz)")
        # rotation about the tool axis itself is free: the angular rows projected onto u (n) and v (m)
        proj = ["(" + ", ".join(fmt(em.lin([(w, cols[c][3 + k]) for k, w in enumerate(axes)])) for c in range(n)) + ",)"
                for axes in (("nx", "ny", "nz"), ("mx", "my", "mz"))]  # fmt: skip
        ret = (f"    return [ex, ey, ez, angle, 0.0], ({row(0)}, {row(1)}, {row(2)}, {proj[0]}, {proj[1]}), "
               "pp + angle*angle, sqrt(pp), angle")  # fmt: skip
    return "\n".join(["def evaluate(g, q):", unpack] + prune(em.lines, [ret]) + [ret]) + "\n"
