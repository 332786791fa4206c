"""Servo facts, typed from the vendors' manuals, against both copies armctl holds.

The drivers' table (``drivers/tables.py``) is the one the controller and the drivers use;
the simulation's (``sim/tables.py``, ``sim/firmware.py``) is kept apart on purpose as the
independent oracle the drivers are tested against. If the two agreed with each other but
not with the manual, the virtual bus would hide the error from every other test: so each
is checked here against the manual's figures, not against the other.

A wrong resolution or span would move a real arm by the wrong angle: an SCS0009 taken as
1024 steps per whole turn instead of 1024 over 300 deg moves 300/360 = 83 % of what
``armctl move`` asked, and no bus test would see it (the bus would share the mistake).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import pytest

from armctl.drivers import tables as drv
from armctl.drivers.calibration import for_servo
from armctl.models.errors import LimitError
from armctl.sim import firmware
from armctl.sim import tables as sim


@dataclass(frozen=True)
class Fact:
    model_number: int
    positions: int  # raw positions the servo reports
    span_deg: float  # the angle those positions cover [deg]
    addresses: dict[str, int]  # register -> address (names as in the drivers' Reg)


# ROBOTIS e-Manual, X series (emanual.robotis.com/docs/en/dxl/x/<model>/): "Resolution 4096
# [pulse/rev]", "Position Control Mode (0 ~ 360 [°])"; control table: Model Number (0), Homing
# Offset (20), Torque Enable (64), Goal Position (116), Present Position (132).
_X_SERIES = {"MODEL_NUMBER": 0, "HOMING_OFFSET": 20, "TORQUE_ENABLE": 64, "GOAL_POSITION": 116, "PRESENT_POSITION": 132}
# Feetech STS/SMS memory table (STS3215 memory table, Feetech; also LeRobot's feetech tables): Model (3),
# Homing Offset "Position Correction" (31), Torque Enable (40), Goal Position (42), Lock (55),
# Present Position (56); a 12-bit magnetic encoder, 0..4095 over 360 deg.
_STS = {"MODEL_NUMBER": 3, "HOMING_OFFSET": 31, "TORQUE_ENABLE": 40, "GOAL_POSITION": 42, "LOCK": 55, "PRESENT_POSITION": 56}
# Feetech SCS memory table (SCS0009): the same addresses but Lock at 48 and no homing offset.
_SCS = {"MODEL_NUMBER": 3, "TORQUE_ENABLE": 40, "GOAL_POSITION": 42, "LOCK": 48, "PRESENT_POSITION": 56}

FACTS: dict[str, Fact] = {
    # Model numbers: e-Manual "Model Number" initial value (XL330-M288 1200, XL430-W250 1060, XM430-W350 1020).
    "xl330-m288": Fact(1200, 4096, 360.0, _X_SERIES),
    "xl430-w250": Fact(1060, 4096, 360.0, _X_SERIES),
    "xm430-w350": Fact(1020, 4096, 360.0, _X_SERIES),
    # Feetech model numbers as the servos report them at address 3 (scservo_sdk / LeRobot's
    # feetech model table: STS3215 777, STS3250 2825, SCS0009 1284).
    "sts3215": Fact(777, 4096, 360.0, _STS),
    "sts3250": Fact(2825, 4096, 360.0, _STS),
    # Feetech SCS0009 datasheet: "0-300 deg, 1024 steps" (a potentiometer, not a whole turn).
    "scs0009": Fact(1284, 1024, 300.0, _SCS),
}
MODELS = sorted(FACTS)


@pytest.mark.parametrize("key", MODELS)
def test_the_drivers_table_says_what_the_manual_says(key: str) -> None:
    fact, m = FACTS[key], drv.servo_model(key)
    assert m.model_number == fact.model_number
    assert (m.positions, m.span_deg) == (fact.positions, fact.span_deg)
    assert m.ticks_per_turn == pytest.approx(fact.positions * 360.0 / fact.span_deg)
    for name, address in fact.addresses.items():
        assert m.reg(drv.Reg[name]).address == address, name
    if "HOMING_OFFSET" not in fact.addresses:
        assert not m.has(drv.Reg.HOMING_OFFSET)


@pytest.mark.parametrize("key", MODELS)
def test_the_simulations_tables_say_what_the_manual_says(key: str) -> None:
    fact, t = FACTS[key], sim.table(key)
    assert t.model_number == fact.model_number
    assert t.position_max + 1 == fact.positions
    assert (t.position_max + 1) * 360.0 / t.ticks_per_turn == pytest.approx(fact.span_deg)
    assert firmware.motor_spec(key).ticks_per_turn == pytest.approx(t.ticks_per_turn)
    for name, address in fact.addresses.items():
        assert t.spec(sim.Reg[name]).address == address, name
    if "HOMING_OFFSET" not in fact.addresses:
        assert sim.Reg.HOMING_OFFSET not in t


@pytest.mark.parametrize("key", MODELS)
def test_a_calibration_turns_the_manuals_span_into_radians(key: str) -> None:
    """The raw range a calibration accepts is the servo's own: its last position is the span's
    end, and one past it is refused (an SCS0009 has no position 1024..1228)."""
    fact = FACTS[key]
    span = math.radians(fact.span_deg)
    last = span * (fact.positions - 1) / fact.positions  # [rad] of the last raw position from 0
    c = for_servo(key, 0, 1, 0.0, last)
    assert c.ticks_to_rad(fact.positions - 1) == pytest.approx(last)
    assert c.rad_to_ticks(last) == fact.positions - 1
    with pytest.raises(LimitError, match=f"outside 0..{fact.positions - 1}:"):
        for_servo(key, 0, 1, 0.0, span).rad_to_ticks(span)
