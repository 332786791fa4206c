"""Checks of values read from TOML files, each failure one line naming the file, the table and the key.

Shared by the arm.toml schema (``controller.config``) and the user's file
(``controller.userconfig``); ``read_toml`` is the project's one TOML reader
(``armctl.models.armtoml.read``) with its error as a ``ConfigError``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from armctl.models.errors import ConfigError
from armctl.models import armtoml


def read_toml(path: Path) -> dict[str, Any]:
    """A TOML file's tables; ConfigError naming the file when it cannot be read or is not UTF-8 TOML."""
    try:
        return armtoml.read(path)
    except armtoml.TomlFileError as e:
        raise ConfigError(str(e)) from e


def in_file(file: str | Path, section: str) -> str:
    """``section`` is the table as written: "[arm]", "[[joint]] 'elbow_flex'", "[settings]"."""
    return f"{file}: {section}"


def type_name(v: object) -> str:
    return {bool: "a boolean", int: "an integer", float: "a number", str: "a string", list: "a list", dict: "a table"}.get(
        type(v), type(v).__name__
    )


def check_number(file: str | Path, section: str, key: str, v: object, *, positive: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ConfigError(f"{in_file(file, section)} key {key!r}: expected a number, got {type_name(v)} {v!r}")
    if not math.isfinite(v):
        raise ConfigError(f"{in_file(file, section)} key {key!r}: expected a finite number, got {v!r}")
    if positive and not v > 0:
        raise ConfigError(f"{in_file(file, section)} key {key!r}: expected a positive number, got {v!r}")
    return float(v)


def check_int(file: str | Path, section: str, key: str, v: object, lo: int, hi: int) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise ConfigError(f"{in_file(file, section)} key {key!r}: expected an integer, got {type_name(v)} {v!r}")
    if not lo <= v <= hi:
        raise ConfigError(f"{in_file(file, section)} key {key!r}: {v} is outside {lo}..{hi}")
    return v


def check_str(file: str | Path, section: str, key: str, v: object, choices: tuple[str, ...] | None = None) -> str:
    if not isinstance(v, str):
        raise ConfigError(f"{in_file(file, section)} key {key!r}: expected a string, got {type_name(v)} {v!r}")
    if choices is not None and v not in choices:
        raise ConfigError(f"{in_file(file, section)} key {key!r}: expected one of {', '.join(map(repr, choices))}, got {v!r}")
    return v


def check_direction(file: str | Path, section: str, v: object) -> int:
    if isinstance(v, bool) or v not in (1, -1) or not isinstance(v, int):
        raise ConfigError(f"{in_file(file, section)} key 'direction': expected 1 or -1, got {v!r}")
    return int(v)


def check_vector(file: str | Path, section: str, key: str, v: object, *, unit: bool) -> tuple[float, float, float]:
    if not isinstance(v, list) or len(v) != 3 or any(isinstance(x, bool) or not isinstance(x, (int, float)) for x in v):
        raise ConfigError(f"{in_file(file, section)} key {key!r}: expected a list of 3 numbers, got {v!r}")
    a = np.array(v, dtype=float)
    if not np.all(np.isfinite(a)):
        raise ConfigError(f"{in_file(file, section)} key {key!r}: expected finite numbers, got {v!r}")
    if unit:
        n = float(np.linalg.norm(a))
        if n < 1e-9:
            raise ConfigError(f"{in_file(file, section)} key {key!r}: a direction must not be zero, got {v!r}")
        a = a / n
    return (float(a[0]), float(a[1]), float(a[2]))


def check_keys(file: str | Path, section: str, table: object, allowed: tuple[str, ...], required: tuple[str, ...] = (),
               renamed: Mapping[str, str] | None = None) -> dict:
    """``table`` if it is a table of ``allowed`` keys holding every ``required`` one; ConfigError naming the
    first that is not. ``renamed``: old key -> the key it is now, said in the error."""
    if not isinstance(table, dict):
        raise ConfigError(f"{in_file(file, section)}: expected a table, got {type_name(table)} {table!r}")
    for key in table:
        if key not in allowed:
            new = (renamed or {}).get(key)
            if new is not None:
                raise ConfigError(f"{in_file(file, section)}: key {key!r} is now called {new!r}: rename it")
            raise ConfigError(f"{in_file(file, section)}: unknown key {key!r}; allowed keys: {', '.join(allowed)}")
    for key in required:
        if key not in table:
            raise ConfigError(f"{in_file(file, section)}: missing key {key!r}")
    return table

