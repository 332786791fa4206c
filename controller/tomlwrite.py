"""Writing TOML files: ``tomli-w`` renders the data, the file is replaced atomically.

The one TOML writer of the controller (the user's calibration, settings and
saved poses). Values must be plain TOML data (str, int, float, bool, tables);
non-finite numbers are refused: a file armctl writes must read back as the
numbers it holds.
"""

from __future__ import annotations

import math
import os
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import tomli_w

from armctl.models.errors import ConfigError


def _check_finite(data: Mapping[str, Any]) -> None:
    for v in data.values():
        if isinstance(v, Mapping):
            _check_finite(v)
        elif isinstance(v, float) and not math.isfinite(v):
            raise ConfigError(f"cannot write a non-finite number {v!r}")


def write_toml(path: str | Path, data: Mapping[str, Any], *, header: str = "") -> Path:
    """Write ``data`` as TOML to ``path`` atomically (temporary file + fsync + rename; makes the
    folder), ``header`` as a comment line first. Returns the path."""
    _check_finite(data)
    text = (f"# {header}\n" if header else "") + tomli_w.dumps(data)
    p = Path(path).expanduser()
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=p.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, p)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    return p
