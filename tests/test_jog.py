"""``armctl jog``: the tip jogged from the keyboard, judged by ``armctl where`` and the physics.

Under tmux (a real terminal: the keys act without Enter, the status line is drawn) over ``armctl
sim-bus``, as a user at a terminal or over SSH runs it; and from a pipe (each character a key) on the
in-process simulation, where the JSON's joints are the simulation's own.
"""

from __future__ import annotations

import json
import math
import os
import shlex
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from clihelp import TipFK, armctl_command, armctl_env, outside, run_armctl
from simbus import start_bus

STEP = 0.005  # the default step [m] (armctl.controller.jog.DEFAULT_STEP), as the user sees it in --help
# How far [m] the tip may end from the steps asked: the loop settles the tip within 0.5 mm of its goal
# on each side of the comparison.
TIP_TOLERANCE = 0.0015


class Tmux:
    """A tmux server of its own (``-L``), one window running a command; keys sent, the screen read."""

    def __init__(self, tmp: Path, command: list[str], env: dict[str, str]) -> None:
        self.name = f"armctl-test-{os.getpid()}-{time.monotonic_ns()}"
        shell = " ".join(shlex.quote(c) for c in command) + "; echo EXITED $?; sleep 60"
        exports = " ".join(f"{k}={shlex.quote(v)}" for k, v in env.items() if k in ("ARMCTL_CONFIG", "PATH", "HOME"))
        self._tmux("new-session", "-d", "-x", "160", "-y", "12", "-s", "jog", "-c", outside(tmp),
                   f"env {exports} PYTHONUNBUFFERED=1 sh -c {shlex.quote(shell)}")

    def _tmux(self, *args: str) -> str:
        return subprocess.run(["tmux", "-L", self.name, *args], check=True, capture_output=True, text=True,
                              timeout=10).stdout

    def screen(self) -> str:
        return self._tmux("capture-pane", "-p", "-t", "jog")

    def keys(self, *keys: str) -> None:
        self._tmux("send-keys", "-t", "jog", *keys)

    def wait_for(self, text: str, timeout: float = 30.0) -> str:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            s = self.screen()
            if text in s:
                return s
            time.sleep(0.1)
        raise AssertionError(f"{text!r} not on the screen after {timeout} s:\n{self.screen()}")

    def close(self) -> None:
        subprocess.run(["tmux", "-L", self.name, "kill-server"], capture_output=True, timeout=10)


def where(port: str, arm: str, config: Path) -> np.ndarray:
    r = run_armctl("where", "--port", port, "--arm", arm, "--json", config=config)
    assert r.returncode == 0, r.stderr
    return np.array(json.loads(r.stdout)["tip"])


@pytest.mark.skipif(shutil.which("tmux") is None, reason="tmux is not installed (Debian: apt-get install tmux)")
def test_three_presses_of_w_under_tmux_move_the_tip_three_steps_in_x(tmp_path: Path) -> None:
    """Under tmux: ``armctl jog --port P`` on ``armctl sim-bus --arm so101`` (after ``armctl go home``), ``w`` pressed three times, then
    ``q``: ``armctl where`` and the physics show the tip 3 x 5 mm further in +x, y and z unchanged; the
    status line showed the tip and the step; exit 0 with the arm held."""
    cfg = tmp_path / "c.toml"
    fk = TipFK("so101")
    with start_bus("so101", keyframe="home") as bus:
        r = run_armctl("go", "home", "--port", bus.port, "--arm", "so101", config=cfg)  # held there (torque on)
        assert r.returncode == 0, r.stderr
        before, physics_before = where(bus.port, "so101", cfg), fk(bus.truth()["q"])
        tmux = Tmux(tmp_path, armctl_command("jog", "--port", bus.port, "--arm", "so101"), armctl_env(cfg))
        try:
            tmux.wait_for("| step 5 mm base |")
            for _ in range(3):
                tmux.keys("w")
                time.sleep(0.4)
            screen = tmux.wait_for("+x 5 mm (base frame)")
            tmux.keys("q")
            screen = tmux.wait_for("EXITED")
        finally:
            tmux.close()
        assert "EXITED 0" in screen and "3 steps" in screen, screen
        after, physics_after = where(bus.port, "so101", cfg), fk(bus.truth()["q"])
        assert bus.truth()["torque"] == [True] * len(fk.config.joint_names)  # held where it stopped
    want = np.array([3 * STEP, 0.0, 0.0])
    np.testing.assert_allclose(after - before, want, atol=TIP_TOLERANCE)
    np.testing.assert_allclose(physics_after - physics_before, want, atol=TIP_TOLERANCE)


def jog_json(arm: str, keys: str, tmp_path: Path, *args: str) -> dict[str, object]:
    r = run_armctl("jog", "--arm", arm, "--json", *args, config=tmp_path / "c.toml", stdin=keys)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def test_keys_from_a_pipe_step_z_and_the_wrist_roll_on_the_koch(tmp_path: Path) -> None:
    """``printf 'rrj' | armctl jog --arm koch --json`` (the in-process simulation, which starts at home
    as ``armctl where`` there shows): the tip 10 mm up, the wrist rolled 5 deg, nothing refused."""
    r = run_armctl("where", "--arm", "koch", "--json", config=tmp_path / "c.toml")
    start = json.loads(r.stdout)
    out = jog_json("koch", "rrj", tmp_path)
    assert out["steps"] == 3 and out["refused"] == [] and out["settled"], out
    np.testing.assert_allclose(np.array(out["tip"]) - np.array(start["tip"]), [0.0, 0.0, 2 * STEP], atol=TIP_TOLERANCE)
    roll = out["joints"]["wrist_roll"] - start["joints"]["wrist_roll"]
    assert roll == pytest.approx(math.radians(5.0), abs=math.radians(0.5))


def test_a_step_below_the_floor_is_refused_with_its_reason_and_the_arm_stays_above(tmp_path: Path) -> None:
    """``armctl jog --step 50`` with ``f`` (-z) pressed until the table: each step that would collide is
    refused with the reason (a warning line from a pipe, the status line on a terminal), the arm never
    goes below the floor, and the command still ends 0 with the arm held."""
    r = run_armctl("jog", "--arm", "so101", "--step", "50", "--json", config=tmp_path / "c.toml", stdin="f" * 6)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["refused"] and all("-z 50 mm (base frame) refused" in m for m in out["refused"]), out
    assert "refused" in r.stderr
    assert out["steps"] + len(out["refused"]) == 6
    assert 0.0 < out["tip"][2] < 0.13 - out["steps"] * 0.05 + TIP_TOLERANCE, out  # the steps taken, no further


def test_bad_step_is_refused_before_the_arm_moves(tmp_path: Path) -> None:
    """``armctl jog --step 0``: one line naming --step, exit 2."""
    r = run_armctl("jog", "--step", "0", config=tmp_path / "c.toml", stdin="w")
    assert r.returncode == 2 and "--step" in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
