"""The one reader of ``arm.toml`` files: where an arm's file is, and its tables as plain data.

Nothing here validates: ``read`` returns what the file says (``tomllib``'s
dicts, lists, numbers and strings), and each user checks what it needs on top
(``armctl.controller.config`` validates every key with one-line messages; the
simulation takes the file as it is). A file that cannot be read, is not UTF-8
or is not TOML is one ``TomlFileError`` naming the file. Also used for the
user's own TOML files (the same rules for reading them).

This module imports nothing of the project but ``armctl.models`` itself, so
every layer (controller, drivers, sim) may use it.
"""

from __future__ import annotations

import os
import tomllib
from pathlib import Path
from typing import Any

from armctl.models import arm_dir


class TomlFileError(ValueError):
    """A TOML file cannot be read, is not UTF-8 text or is not valid TOML (the message names the file)."""


def locate(name_or_path: str | Path) -> Path:
    """The ``arm.toml`` of a shipped arm's name (``models.available()``), or of a path to any
    ``arm.toml`` (or its folder). ``FileNotFoundError`` for a path that has no file, ``KeyError``
    listing the shipped arms for an unknown name."""
    p = Path(name_or_path)
    if isinstance(name_or_path, Path) or p.suffix == ".toml" or os.sep in str(name_or_path) or p.is_dir():
        p = p / "arm.toml" if p.is_dir() else p
        if not p.is_file():
            raise FileNotFoundError(f"arm file {p} does not exist")
        return p
    return arm_dir(str(name_or_path)) / "arm.toml"


def read(path: str | Path) -> dict[str, Any]:
    """A TOML file's tables as plain data; ``TomlFileError`` naming the file when it cannot be read,
    is not UTF-8 text or is not valid TOML."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except OSError as e:
        raise TomlFileError(f"cannot read {path}: {e.strerror or e}") from e
    except tomllib.TOMLDecodeError as e:
        raise TomlFileError(f"{path}: not valid TOML: {' '.join(str(e).split())}") from e
    except UnicodeDecodeError as e:  # tomllib decodes the whole file as UTF-8 first
        raise TomlFileError(
            f"{path}: not a UTF-8 text file (byte 0x{e.object[e.start]:02x} at offset {e.start}): "
            "a TOML file must be UTF-8 text"
        ) from e
