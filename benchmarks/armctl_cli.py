"""Run ``armctl`` as a user does, for the benchmarks and the tests; the tip position from physics.

``run_armctl(*args, config=PATH)`` runs the ``armctl`` console script that
README's install put beside this interpreter, as a user runs it: from a
folder outside the repository (the config's), with nothing added to
``PYTHONPATH``, and ``$ARMCTL_CONFIG`` pointing at ``config`` so no user file
is read or written elsewhere. A ``config`` that does not exist yet is created
empty (nothing calibrated): armctl refuses a ``$ARMCTL_CONFIG`` that names no
file. A test of that passes ``env={"ARMCTL_CONFIG": ...}`` or ``--config``.

``TipFK(arm)`` gives the tip position p_WE [m] from the physics joint angles
the bus reports (``BusHandle.truth()["q"]``, :mod:`sim.launch`).
"""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from armctl.controller.config import load_arm
from armctl.controller.kinematics import Chain

# the console script of the install under test (`pip install '.[test]'` puts it beside python)
ARMCTL = Path(sys.executable).with_name("armctl")


def armctl_command(*args: str) -> list[str]:
    """The command line of ``armctl ARGS`` as a user types it (the installed console script)."""
    if not ARMCTL.is_file():
        raise RuntimeError(f"no armctl console script beside {sys.executable}: install first (README's test command)")
    return [str(ARMCTL), *args]


def armctl_env(config: Path, env: dict[str, str] | None = None) -> dict[str, str]:
    """The environment a user's shell would give armctl: ``$ARMCTL_CONFIG`` set (the file created
    empty if missing), no display, no PYTHONPATH."""
    config = Path(config)
    if not config.exists():
        config.parent.mkdir(parents=True, exist_ok=True)
        config.touch()
    e = dict(os.environ)
    e["ARMCTL_CONFIG"] = str(config)
    e.pop("DISPLAY", None)
    e.pop("WAYLAND_DISPLAY", None)
    e.pop("PYTHONPATH", None)
    e["PYTHONUNBUFFERED"] = "1"
    if env:
        e.update(env)
    return e


def outside(config: Path) -> str:
    """A working folder outside the repository: the config file's folder (a pytest tmp_path)."""
    folder = Path(config).parent
    folder.mkdir(parents=True, exist_ok=True)
    return str(folder)


def run_armctl(*args: str, config: Path, env: dict[str, str] | None = None, timeout: float = 120.0,
               stdin: str | None = None) -> subprocess.CompletedProcess[str]:
    """``armctl ARGS`` (the console script, outside the repository); returns the completed process."""
    return subprocess.run(armctl_command(*args), cwd=outside(config), env=armctl_env(config, env), text=True,
                          capture_output=True, timeout=timeout, input=stdin)


def popen_armctl(*args: str, config: Path) -> subprocess.Popen[str]:
    """``armctl ARGS`` with pipes for stdin/stdout (line-buffered text) and stderr."""
    return subprocess.Popen(armctl_command(*args), cwd=outside(config), env=armctl_env(config), text=True,
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, bufsize=1)


class TipFK:
    """The tip position p_WE [m] of an arm from physics joint angles in arm.toml order [rad]."""

    def __init__(self, arm: str) -> None:
        self.config = load_arm(arm)
        self.chain = Chain.from_mjcf(self.config.mjcf, self.config.tip, self.config.base or None)
        names = list(self.config.joint_names)
        self.index = np.array([names.index(j) for j in self.chain.joint_names])

    def __call__(self, q: Sequence[float]) -> np.ndarray:
        return self.chain.fk(np.asarray(q, dtype=float)[self.index])[:3, 3]
