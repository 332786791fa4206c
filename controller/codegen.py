"""Straight-line Python code generation for the float kernels of ``controller.chain_kernel``
and ``controller.residuals``.

For chains of n <= 7 coordinates a handful of numpy calls costs more than the
arithmetic itself, so kinematics and the IK's error terms are written out as sums
of products over local variables, with the constants of the model folded in
(the fixed transforms of real arms are mostly axis permutations whose zero terms
vanish at generation time). An entry is a float (known at generation time) or the
name of a local variable of the generated function.
"""

from __future__ import annotations

import keyword
import re
from collections.abc import Iterable, Sequence

__all__ = ["Emitter", "Entry", "fmt", "prune"]

Entry = float | str  # a constant, or the name of a local variable

_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


class Emitter:
    """Writes straight-line Python for sums of products, folding constants.

    An entry is a float (known at compile time) or the name of a local variable.
    """

    def __init__(self) -> None:
        self.lines: list[str] = []
        self._count = 0

    def sum(self, terms: list[tuple[float, tuple[str, ...]]], const: float = 0.0) -> float | str:
        terms = [(c, v) for c, v in terms if c != 0.0]
        if not terms:
            return const
        if const == 0.0 and len(terms) == 1 and terms[0][0] == 1.0 and len(terms[0][1]) == 1:
            return terms[0][1][0]
        parts = [f"{const!r}"] if const != 0.0 else []
        for c, names in terms:
            prod = "*".join(names)
            parts.append(f"+{prod}" if c == 1.0 else f"-{prod}" if c == -1.0 else f"{c:+.17g}*{prod}")
        expr = " ".join(parts).lstrip("+")
        name = f"v{self._count}"
        self._count += 1
        self.lines.append(f"    {name} = {expr}")
        return name

    def lin(self, items: Sequence[tuple], const: float = 0.0) -> float | str:
        """Emit const + sum of k*a*b over items (a, b) or (a, b, k) of entries a, b and a float k."""
        terms: list[tuple[float, tuple[str, ...]]] = []
        for item in items:
            a, b = item[0], item[1]
            k = item[2] if len(item) > 2 else 1.0
            if isinstance(a, float) and isinstance(b, float):
                const += k * a * b
            elif isinstance(a, float):
                terms.append((k * a, (b,)))
            elif isinstance(b, float):
                terms.append((k * b, (a,)))
            else:
                terms.append((k, (a, b)))
        return self.sum(terms, const)

    def compose(self, T: list[float | str], X: Sequence[float]) -> list[float | str]:
        """T @ X for a symbolic T and a constant X (12-entry layout)."""
        R = [self.lin([(T[3 * i + k], X[3 * k + j]) for k in range(3)]) for i in range(3) for j in range(3)]
        p = [self.lin([(T[3 * i + k], X[9 + k]) for k in range(3)] + [(T[9 + i], 1.0)]) for i in range(3)]
        return R + p

    def rotate_z(self, T: list[float | str], c: str, s: str) -> list[float | str]:
        """T @ Rz(angle) given c = cos(angle), s = sin(angle): only the x and y columns change."""
        out = list(T)
        for i in range(3):
            x, y = T[3 * i], T[3 * i + 1]
            out[3 * i] = self.lin([(c, x), (s, y)])
            out[3 * i + 1] = self.lin([(c, y), (s, x, -1.0)])
        return out

    def cross(self, w: Sequence[float | str], d: Sequence[float | str]) -> list[float | str]:
        """w x d."""
        return [self.lin([(w[(r + 1) % 3], d[(r + 2) % 3]), (w[(r + 2) % 3], d[(r + 1) % 3], -1.0)]) for r in range(3)]

    def matmul_vars(self, T: list[float | str], Rv: Sequence[str]) -> list[float | str]:
        """T @ R for a symbolic 3x3 R given by 9 variable names (ball joints)."""
        R = [self.lin([(T[3 * i + k], Rv[3 * k + j]) for k in range(3)]) for i in range(3) for j in range(3)]
        return R + list(T[9:])


def fmt(entry: float | str) -> str:
    return repr(entry) if isinstance(entry, float) else entry


def prune(lines: Sequence[str], outputs: Iterable[str]) -> list[str]:
    """Drop the assignments of ``lines`` that nothing in ``outputs`` (expressions) depends on.

    Every line must be ``    a, b = expr`` or several such statements joined by ``; ``,
    each assigning names only (what ``Emitter`` writes)."""
    used = {m for text in outputs for m in _NAME.findall(text)}
    kept: list[str] = []
    for line in reversed(lines):
        statements = [st for st in line.strip().split("; ") if _assigned(st) & used]
        if not statements:
            continue
        for st in statements:
            used |= set(_NAME.findall(st.split(" = ", 1)[1]))
        kept.append("    " + "; ".join(statements))
    return kept[::-1]


def _assigned(statement: str) -> set[str]:
    target = statement.split(" = ", 1)[0]
    return {name for name in _NAME.findall(target) if not keyword.iskeyword(name)}
