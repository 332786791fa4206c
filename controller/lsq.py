"""Damped least squares for the IK's small systems: unrolled normal equations and an SVD fallback.

``normal_solver(m, n)`` returns a generated function for m Jacobian rows of n
columns (both <= 7 in practice) written out in full: for such sizes the
interpreter's loop overhead, or numpy's call overhead, costs more than the
arithmetic. ``svd_step`` is the robust step for near-singular systems.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np

__all__ = ["SVD_DAMP", "SVD_EPS", "NormalStep", "normal_solver", "svd_step"]

SVD_EPS = 1e-2  # singular values below this fraction of the largest one are damped ...
SVD_DAMP = 1e-1  # ... with up to this fraction of the largest one

#: f(rows, e, lam) -> (dq, smallest/largest Cholesky pivot) or None when a pivot is not positive.
NormalStep = Callable[[Sequence[tuple[float, ...]], Sequence[float], float], "tuple[tuple[float, ...], float] | None"]
_SOLVERS: dict[tuple[int, int], NormalStep] = {}


def normal_solver(m: int, n: int) -> NormalStep:
    """Unrolled damped least squares for m rows of n columns: f(rows, e, lam) -> (dq, pivot ratio) | None.

    Solves (J J^T + lam I) y = e, dq = J^T y when m <= n, else (J^T J + lam I) dq = J^T e
    (the same step), by Cholesky; the ratio of the smallest to the largest pivot
    tells how well conditioned the system is. None when a pivot is not positive.
    Written out in full because for k <= 7 the interpreter's loop overhead would
    cost more than the arithmetic.
    """
    if (m, n) in _SOLVERS:
        return _SOLVERS[(m, n)]
    k = min(m, n)
    src = ["def solve(rows, e, lam):"]
    src += [f"    ({', '.join(f'a{i}_{c}' for c in range(n))},) = rows[{i}]" for i in range(m)]
    src.append(f"    ({', '.join(f'e{i}' for i in range(m))},) = e")
    if m <= n:
        A = {(i, j): " + ".join(f"a{i}_{c}*a{j}_{c}" for c in range(n)) for i in range(k) for j in range(i + 1)}
        b = [f"e{i}" for i in range(k)]
    else:
        A = {(i, j): " + ".join(f"a{r}_{i}*a{r}_{j}" for r in range(m)) for i in range(k) for j in range(i + 1)}
        b = [" + ".join(f"a{r}_{i}*e{r}" for r in range(m)) for i in range(k)]
    for i in range(k):
        for j in range(i):
            sub = "".join(f" - L{i}_{t}*L{j}_{t}" for t in range(j))
            src.append(f"    L{i}_{j} = ({A[i, j]}{sub})*i{j}")
        src.append(f"    D{i} = {A[i, i]} + lam")
        src.append(f"    d{i} = D{i}{''.join(f' - L{i}_{t}*L{i}_{t}' for t in range(i))}")
        src.append(f"    if d{i} <= 0.0:\n        return None")
        src.append(f"    L{i}_{i} = sqrt(d{i}); i{i} = 1.0/L{i}_{i}")
    for i in range(k):
        src.append(f"    z{i} = ({b[i]}{''.join(f' - L{i}_{j}*z{j}' for j in range(i))})*i{i}")
    for i in reversed(range(k)):
        src.append(f"    y{i} = (z{i}{''.join(f' - L{j}_{i}*y{j}' for j in range(i + 1, k))})*i{i}")
    if m <= n:
        dq = [" + ".join(f"a{i}_{c}*y{i}" for i in range(k)) for c in range(n)]
    else:
        dq = [f"y{i}" for i in range(k)]
    ratio = f"min(({', '.join(f'd{i}' for i in range(k))},))/max(({', '.join(f'D{i}' for i in range(k))},))"
    src.append(f"    return ({', '.join(dq)},), {ratio}")
    namespace: dict[str, object] = {"sqrt": math.sqrt}
    exec(compile("\n".join(src) + "\n", f"<dls {m}x{n}>", "exec"), namespace)
    _SOLVERS[(m, n)] = namespace["solve"]  # type: ignore[assignment]
    return _SOLVERS[(m, n)]


def svd_step(rows: Sequence[tuple[float, ...]], e: list[float], lam: float, cost: float) -> list[float]:
    """Damped least squares on the SVD, for systems too ill-conditioned for the normal equations:
    gain sigma / (sigma^2 + lam + lam_s) per singular value, where lam_s grows smoothly from 0 as
    the smallest singular value drops below SVD_EPS * sigma_max, and shrinks with the cost so that
    a solution at a near-singular configuration is still reached."""
    J = np.array(rows)
    U, S, Vt = np.linalg.svd(J, full_matrices=False)
    if S[0] <= 0.0:
        return [0.0] * J.shape[1]
    lam_s = (1.0 - min(S[-1] / (SVD_EPS * S[0]), 1.0) ** 2) * min((SVD_DAMP * S[0]) ** 2, cost)
    gain = S / (S * S + lam + lam_s)
    return (Vt.T @ (gain * (U.T @ np.asarray(e)))).tolist()
