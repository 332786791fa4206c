"""Test layer over :mod:`sim.launch` (which starts the virtual servo bus, ``armctl sim-bus``, in its own
process): the ``sim_bus`` fixture that stops every bus a test started.

Start a bus with :func:`armctl.sim.launch.start_bus` (its docstring lists the
options and what the handle answers)::

    from armctl.sim.launch import start_bus

    def test_something():
        with start_bus("so101") as bus:   # Feetech STS3215 x6 on a pty
            ...
            assert all(g["q_applied"] is not None for g in bus.goals())

or with the fixture (import it into your test module, pytest finds it there)::

    from simbus import sim_bus  # noqa: F401

    def test_other(sim_bus):
        bus = sim_bus("koch", factory_zeros="random", seed=3)   # stopped after the test
        ...
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

import pytest

from armctl.sim.launch import BusHandle, start_bus


@pytest.fixture
def sim_bus() -> Iterator[Callable[..., BusHandle]]:
    """Factory fixture: ``sim_bus(arm, **options)`` starts a bus; all are stopped after the test."""
    started: list[BusHandle] = []

    def factory(arm: str = "so101", **kw: Any) -> BusHandle:
        h = start_bus(arm, **kw)
        started.append(h)
        return h

    yield factory
    for h in started:
        h.stop()
