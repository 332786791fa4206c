"""The benchmarks' one JSON writer: strict JSON, so any JSON reader takes the file.

Python's ``json`` writes NaN and Infinity, which JSON does not have; a figure a run could not make
(a cell that failed, a peer not installed) is written as null instead. numpy scalars and arrays are
written as numbers and lists.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any


def finite(doc: Any) -> Any:
    """``doc`` with every NaN or infinite number replaced by None, numpy values by Python ones."""
    if isinstance(doc, dict):
        return {k: finite(v) for k, v in doc.items()}
    if isinstance(doc, (list, tuple)):
        return [finite(v) for v in doc]
    if hasattr(doc, "tolist"):  # numpy scalar or array
        return finite(doc.tolist())
    if isinstance(doc, float):
        return doc if math.isfinite(doc) else None
    return doc


def write_json(path: str | Path, doc: Any, *, indent: int = 2) -> None:
    """Write ``doc`` to ``path`` as strict JSON (see the module docstring)."""
    Path(path).write_text(json.dumps(finite(doc), indent=indent, allow_nan=False) + "\n")
