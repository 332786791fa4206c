"""The Dynamixel Bus Watchdog armctl arms while it streams goals, judged from the physics.

``armctl move`` on the Koch (Dynamixel XL430/XL330 over ``armctl sim-bus --arm koch``), killed
mid-move (SIGKILL: no exit path runs): the servos stop where they are about the watchdog time
after the last packet (e-Manual "Bus Watchdog(98)") instead of driving on to the last goal they
were sent. A move that ends normally still ends holding its goal, with the watchdog off.
"""

from __future__ import annotations

import signal
import time
from pathlib import Path

import numpy as np
import pytest

from benchmarks.armctl_cli import run_armctl
from armctl.drivers.dynamixel import WATCHDOG_MS, WATCHDOG_UNIT_MS
from armctl.sim.tables import Reg, table
from armctl.sim.launch import BusHandle, start_bus
from test_faults_cli import FAR, Armctl, wait_for_goals

ADDR_WATCHDOG = table("xl430-w250").spec(Reg.BUS_WATCHDOG).address
PAN = 0  # shoulder_pan (XL430-W250, id 1): a vertical axis, no gravity on it
LOAD = 0.5  # [N·m] against the pan's motion: it lags its goals by about LOAD / kp = 0.1 rad (kp 5.2 N·m/rad)


@pytest.fixture
def none(tmp_path: Path) -> Path:
    return tmp_path / "none.toml"  # no user file: the nominal calibration, which the virtual bus matches


def last_goals(bus: BusHandle) -> np.ndarray:
    """The last goal written on the wire to each joint [rad] (physics angle it means)."""
    last: dict[int, float] = {}
    for g in bus.goals():
        last[g["joint"]] = g["q"]
    return np.array([last[j] for j in range(len(bus.ids))])


def watchdogs(bus: BusHandle) -> list[int]:
    return [int.from_bytes(bus.registers(i)[ADDR_WATCHDOG : ADDR_WATCHDOG + 1], "little", signed=True)
            for i in bus.ids]


def test_killed_armctl_leaves_the_dynamixel_servos_stopped_not_driving_on_to_the_last_goal(none: Path) -> None:
    """``armctl move 0.15 0.05 0.05 --arm koch --port PTY --speed 0.3``, SIGKILLed mid-move.

    The pan joint is held back by a load while the move streams, so its last goal lies ahead of it;
    once the load comes off after the kill, a servo still obeying that goal would drive on to it.
    """
    with start_bus("koch") as bus:
        cli = Armctl("move", *FAR["koch"], "--arm", "koch", "--port", bus.port, "--speed", "0.3", config=none)
        try:
            wait_for_goals(bus, 6 * 20, cli)  # streaming
            q = bus.q()
            time.sleep(0.1)
            direction = np.sign(bus.q()[PAN] - q[PAN]) or 1.0
            bus.set_load(bus.ids[PAN], -direction * LOAD)
            time.sleep(0.4)
            end = time.monotonic() + 2.0
            while watchdogs(bus) != [WATCHDOG_MS // WATCHDOG_UNIT_MS] * len(bus.ids):  # armed while streaming
                assert cli.proc.poll() is None, f"armctl ended before it was killed: {cli.stderr}"
                assert time.monotonic() < end, "the watchdog was never armed while the move streamed"
                time.sleep(0.005)
            cli.proc.send_signal(signal.SIGKILL)
            q_kill = bus.q()
        finally:
            if cli.proc.poll() is None:
                cli.proc.kill()
            cli.wait()
        time.sleep(0.5)  # well past the watchdog time
        assert watchdogs(bus) == [-1] * len(bus.ids)  # every servo stopped on its watchdog
        goals = last_goals(bus)
        lag = direction * (goals[PAN] - q_kill[PAN])
        assert lag > 0.05, f"the test needs the pan behind its last goal at the kill (lag {lag:.3f} rad)"
        bus.set_load(bus.ids[PAN], 0.0)
        time.sleep(1.0)
        q_end = bus.q()
        # stopped about where it was killed (the watchdog's 0.1 s at the pan's ~0.1 rad/s), not at its last goal
        assert abs(q_end[PAN] - q_kill[PAN]) < 0.03, (q_kill[PAN], q_end[PAN], goals[PAN])
        assert direction * (goals[PAN] - q_end[PAN]) > lag - 0.03
        assert all(bus.truth()["torque_enabled"])  # stopped, not dropped: the watchdog keeps torque on
        # the next armctl finds the servos stopped by their watchdog and works as usual
        r = run_armctl("home", "--arm", "koch", "--port", bus.port, config=none)
        assert r.returncode == 0, r.stderr
        assert watchdogs(bus) == [0] * len(bus.ids)


def test_a_move_that_ends_normally_holds_its_goal_with_the_watchdog_off(none: Path) -> None:
    """``armctl move 0.15 0.05 0.05 --arm koch --port PTY --speed 0.3``: exit 0, and afterwards the arm holds
    where the move left it (torque on, the default hold exit policy) with every Bus Watchdog off."""
    with start_bus("koch") as bus:
        r = run_armctl("move", *FAR["koch"], "--arm", "koch", "--port", bus.port, "--speed", "0.3", config=none)
        assert r.returncode == 0, r.stderr
        q_done = bus.q()
        assert watchdogs(bus) == [0] * len(bus.ids)
        time.sleep(1.0)  # ten watchdog times with nothing on the bus
        t = bus.truth()
        assert all(t["torque_enabled"]) and not any(t["errors"])
        assert np.abs(np.array(t["q"]) - q_done).max() < 0.005  # held where the move ended (exit 0: reached)
        assert watchdogs(bus) == [0] * len(bus.ids)
