"""Shared test fixtures and options.

External arm models (MuJoCo Menagerie arms, not part of this project) are
looked up in ``$ARMCTL_SHARED_ARMS`` or ``../shared/arms`` beside the checkout;
tests that need them skip cleanly where neither exists.
"""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest

from armctl import models
from armctl.controller.kinematics import Chain
from benchmarks.ik import MENAGERIE, shared_arms_dir

# (file, tip) of the external arms the tests use: the IK benchmark's arms.
MENAGERIE_ARMS = {name: (file, tip) for name, (file, tip, _) in MENAGERIE.items()}


@pytest.fixture(scope="session")
def shared_arms() -> Path:
    path = shared_arms_dir()
    if path is None:
        pytest.skip("external arm models not found (set ARMCTL_SHARED_ARMS or place them in ../shared/arms)")
    return path


def shipped(name: str) -> tuple[Path, str, str | None, list[float]]:
    """(MJCF path, tip, base or None, tool axis) of a shipped arm, read from its arm.toml."""
    folder = models.arm_dir(name)
    arm = tomllib.loads((folder / "arm.toml").read_text())["arm"]
    return folder / arm["mjcf"], arm["tip"], arm.get("base") or None, arm.get("tool_axis", [0.0, 0.0, 1.0])


def arm_cases() -> list:
    """Parameters of ``ik_arm``: every shipped arm, then the Menagerie arms."""
    cases = [pytest.param(("shipped", name), id=name) for name in models.available()]
    cases += [pytest.param(("shared", name), id=name) for name in MENAGERIE_ARMS]
    return cases


@pytest.fixture(params=arm_cases())
def ik_arm(request: pytest.FixtureRequest) -> tuple[Chain, np.ndarray]:
    """(chain, tool axis in the tip frame) of a shipped arm or a Menagerie arm (the IK tests' arms)."""
    where, name = request.param
    if where == "shipped":
        path, tip, base, tool = shipped(name)
        return Chain.from_mjcf(path, tip, base), np.array(tool)
    file, tip, tool = MENAGERIE[name]
    return Chain.from_mjcf(request.getfixturevalue("shared_arms") / file, tip), np.array(tool)


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--port", default=None, help="serial port of a real arm (hardware tests)")
    parser.addoption("--arm", default="so101", help="arm model for hardware tests")


# Tests whose verdict rests on time (deadlines in ms, smooth stops, signals mid-move, latencies, the
# loop's grid, bus time-outs under injected faults, the SDKs' own short packet time-outs against the
# virtual bus in test_bus_dynamixel / test_bus_feetech): marked ``serial``. README's test command runs the
# rest on two workers (pytest-xdist) and these afterwards, one at a time, so no other test's processes
# compete with theirs for the two cores.
SERIAL_MODULES = frozenset({
    "test_bus_benchmark_smoke", "test_bus_dynamixel", "test_bus_feetech", "test_bus_wire", "test_drivers",
    "test_faults_bus", "test_faults_cli", "test_faults_confirm", "test_follow", "test_invariants", "test_jog",
    "test_loop", "test_program_arms", "test_recovery_cli", "test_session", "test_sim_bus_cli", "test_teleop",
    "test_ui", "test_usb_latency", "test_watchdog",
})


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        if item.module is not None and item.module.__name__.rsplit(".", 1)[-1] in SERIAL_MODULES:
            item.add_marker(pytest.mark.serial)
    if config.getoption("--port") and "hardware" in (config.getoption("-m") or ""):
        return
    skip = pytest.mark.skip(reason="hardware test: run with -m hardware --port PORT --arm ARM")
    for item in items:
        if "hardware" in item.keywords:
            item.add_marker(skip)
