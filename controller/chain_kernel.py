"""The compiled kernel of a chain: forward kinematics and the Jacobian as straight-line Python.

``source(links, tip_frames, n)`` writes ``fk(q)`` (per tip 12 floats: R_BE
row-major, then p_BE) and ``fkjac(q)`` (per tip those 12 and the 6 Jacobian rows
of n floats, linear rows first, B-aligned); ``emit_chain`` and ``emit_tip``
emit the forward pass and one tip's pose and Jacobian columns into an
``Emitter``, for kernels built on top (``controller.residuals``). For n <= 7 a
handful of numpy calls costs more than the arithmetic itself, and the fixed
transforms of real arms are mostly axis permutations whose zero terms the
``Emitter`` drops at compile time. Frames as in ``controller.kinematics``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from armctl.controller.chain_model import JointKind, Link
from armctl.controller.codegen import Emitter, Entry, fmt, prune

__all__ = ["emit_chain", "emit_tip", "rotvec_terms", "source"]


def rotvec_terms(x: float, y: float, z: float) -> tuple[float, ...]:
    """R(r) and the left Jacobian J_l(r) of a rotation vector r = (x, y, z) [rad].

    Returns 18 floats: R row-major (9), then J_l row-major (9), where
    R = I + a[r] + b[r]^2, J_l = I + b[r] + c[r]^2 with a = sin t/t,
    b = (1 - cos t)/t^2, c = (t - sin t)/t^3, t = |r|; series near t = 0.
    """
    t2 = x * x + y * y + z * z
    if t2 < 1e-8:
        a = 1.0 - t2 / 6.0
        b = 0.5 - t2 / 24.0
        c = 1.0 / 6.0 - t2 / 120.0
    else:
        t = math.sqrt(t2)
        s = math.sin(t)
        a = s / t
        b = (1.0 - math.cos(t)) / t2
        c = (t - s) / (t2 * t)
    xx, yy, zz, xy, xz, yz = x * x - t2, y * y - t2, z * z - t2, x * y, x * z, y * z
    return (
        1.0 + b * xx, b * xy - a * z, b * xz + a * y,
        b * xy + a * z, 1.0 + b * yy, b * yz - a * x,
        b * xz - a * y, b * yz + a * x, 1.0 + b * zz,
        1.0 + c * xx, c * xy - b * z, c * xz + b * y,
        c * xy + b * z, 1.0 + c * yy, c * yz - b * x,
        c * xz - b * y, c * yz + b * x, 1.0 + c * zz,
    )  # fmt: skip


def emit_chain(em: Emitter, links: Sequence[Link], n: int) -> tuple[list[list[Entry]], list[list[Entry]], dict[int, list[str]]]:
    """Emit the forward pass: per link its joint frame X_BJ and moved frame (12 entries each),
    and the left-Jacobian names of ball joints."""
    identity: list[Entry] = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]
    qn = [f"q{i}" for i in range(n)]
    em.lines.append(f"    {', '.join(qn)}{',' if n == 1 else ''} = q")
    moved: list[list[Entry]] = []
    frames: list[list[Entry]] = []  # joint frames X_BJ (before the joint's motion)
    ball_jl: dict[int, list[str]] = {}
    for i, link in enumerate(links):
        parent = identity if link.parent < 0 else moved[link.parent]
        X_BJ = em.compose(parent, link.X_PJ)
        frames.append(X_BJ)
        j = link.joint
        if j.kind is JointKind.HINGE:
            c, s = f"c{i}", f"s{i}"
            em.lines.append(f"    {c} = cos({qn[j.index]}); {s} = sin({qn[j.index]})")
            moved.append(em.rotate_z(X_BJ, c, s))
        elif j.kind is JointKind.SLIDE:
            d = qn[j.index]
            moved.append(X_BJ[:9] + [em.lin([(d, X_BJ[3 * r + 2]), (X_BJ[9 + r], 1.0)]) for r in range(3)])
        else:
            names = [f"b{i}_{k}" for k in range(18)]
            em.lines.append(f"    {', '.join(names)} = rotvec_terms({', '.join(qn[j.index:j.index + 3])})")
            moved.append(em.matmul_vars(X_BJ, names[:9]))
            ball_jl[i] = names[9:]
    return moved, frames, ball_jl

def emit_tip(em: Emitter, links: Sequence[Link], tip_frames: Sequence[tuple[int, tuple[float, ...]]], n: int, t: int,
             moved: list[list[Entry]], frames: list[list[Entry]], ball_jl: dict[int, list[str]],
             jacobian: bool = True) -> tuple[list[Entry], list[list[Entry]]]:  # fmt: skip
    """Emit tip t's pose (12 entries) and, with ``jacobian``, its Jacobian columns (n x 6 entries)."""
    identity: list[Entry] = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]
    parent, X = tip_frames[t]
    E = em.compose(identity if parent < 0 else moved[parent], X)
    cols: list[list[Entry]] = [[0.0] * 6 for _ in range(n)]
    link = parent if jacobian else -1
    while link >= 0:
        J, j = frames[link], links[link].joint
        if j.kind is JointKind.SLIDE:
            cols[j.index] = [J[2], J[5], J[8], 0.0, 0.0, 0.0]
        else:
            d = [em.lin([(E[9 + r], 1.0), (J[9 + r], -1.0)]) for r in range(3)]  # p_BE - p_BJ
            if j.kind is JointKind.HINGE:
                axes = [[J[2], J[5], J[8]]]
            else:  # angular columns R_BJ @ J_l(r)
                Jl = ball_jl[link]
                axes = [[em.lin([(J[3 * r + k], Jl[3 * k + c]) for k in range(3)]) for r in range(3)]
                        for c in range(3)]  # fmt: skip
            for k, w in enumerate(axes):
                cols[j.index + k] = em.cross(w, d) + w
        link = links[link].parent
    return E, cols


def source(links: Sequence[Link], tip_frames: Sequence[tuple[int, tuple[float, ...]]], n: int) -> str:
    """Python source of ``fk(q)`` and ``fkjac(q)`` for the chain of ``links`` and ``tip_frames`` (see ``controller.kinematics``)."""
    em = Emitter()
    moved, frames, ball_jl = emit_chain(em, links, n)
    chain_lines = list(em.lines)
    tips = [emit_tip(em, links, tip_frames, n, t, moved, frames, ball_jl, jacobian=False)[0] for t in range(len(tip_frames))]
    ret = "    return (" + "".join("(" + ", ".join(fmt(e) for e in T) + "), " for T in tips) + ")"
    fk_src = ["def fk(q):"] + prune(em.lines, [ret]) + [ret]
    # fkjac repeats the forward pass and adds the Jacobian columns per tip.
    em.lines = chain_lines
    outs = []
    for t in range(len(tip_frames)):
        E, cols = emit_tip(em, links, tip_frames, n, t, moved, frames, ball_jl)
        rows = "(" + ", ".join("(" + ", ".join(fmt(cols[c][r]) for c in range(n)) + ",)" for r in range(6)) + ")"
        outs.append("((" + ", ".join(fmt(e) for e in E) + "), " + rows + ")")
    ret = "    return (" + ", ".join(outs) + ",)"
    jac_src = ["def fkjac(q):"] + prune(em.lines, [ret]) + [ret]
    return "\n".join(fk_src + [""] + jac_src) + "\n"
