"""Programs for two arms: ``[arms]`` with a port each, steps per arm and ``together`` blocks.

Run as a user runs them (``armctl run prog.toml``) over two ``armctl sim-bus``; judged from each bus's
physics (the tips by forward kinematics of the joint angles) and from the goals on each wire, timed by
the host's clock that both buses stamp them with.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from armctl.sim.launch import BusHandle, start_bus
from benchmarks.armctl_cli import TipFK, run_armctl

LEFT = (0.20, 0.05, 0.15)  # [m] the SO-101's target
RIGHT = (0.15, -0.03, 0.10)  # [m] the Koch's
# Two moves released together and planned to one duration pass their midpoints within this [s] of each
# other: the loops start a period apart at most (10 ms at 100 Hz), plus the hosts' scheduling.
TOGETHER_S = 0.04


def crossing(bus: BusHandle, since: int, share: float) -> float:
    """Host time [s] at which the goal of the joint that moves most first passes ``share`` of its way."""
    goals = bus.goals(since)
    by_joint: dict[str, list[tuple[float, float]]] = {}
    for g in goals:
        by_joint.setdefault(g["joint"], []).append((g["wall"], g["q"]))
    joint = max(by_joint, key=lambda j: abs(by_joint[j][-1][1] - by_joint[j][0][1]))
    track = by_joint[joint]
    q0, q1 = track[0][1], track[-1][1]
    for wall, q in track:
        if (q - q0) / (q1 - q0) >= share:
            return wall
    raise AssertionError(f"{joint}'s goal never passed {share:.0%} of its way")


def test_a_together_block_moves_two_arms_that_start_and_end_together(tmp_path: Path) -> None:
    """``armctl run two.toml --json`` with ``[arms] left = {arm = "so101", port = P1}``, ``right = {arm =
    "koch", port = P2}`` and one ``together`` step: both tips end within 1 mm of their targets (physics),
    and the two moves pass their midpoints and their 90 % points at the same time on the two wires."""
    cfg = tmp_path / "c.toml"
    with start_bus("so101") as left, start_bus("koch") as right:
        prog = tmp_path / "two.toml"
        prog.write_text(f'[arms]\nleft = {{arm = "so101", port = "{left.port}"}}\n'
                        f'right = {{arm = "koch", port = "{right.port}"}}\n\n'
                        f'[[step]]\ntogether = [{{arm = "left", move = {list(LEFT)}}}, {{arm = "right", move = {list(RIGHT)}}}]\n')
        marks = len(left.goals()), len(right.goals())
        r = run_armctl("run", str(prog), "--json", config=cfg)
        assert r.returncode == 0, r.stderr
        out = json.loads(r.stdout)
        tips = TipFK("so101")(left.truth()["q"]), TipFK("koch")(right.truth()["q"])
        times = [(crossing(left, marks[0], s), crossing(right, marks[1], s)) for s in (0.5, 0.9)]
    assert out["arms"] == {"left": "so101", "right": "koch"}, out
    assert np.linalg.norm(tips[0] - LEFT) < 1e-3 and np.linalg.norm(tips[1] - RIGHT) < 1e-3, tips
    for a, b in times:
        assert abs(a - b) < TOGETHER_S, times


@pytest.mark.parametrize(("text", "words"), [
    ('[arms]\nleft = {arm = "so101"}\nright = {arm = "koch"}\n[[step]]\ngo = "home"\n', "step 1: which arm?"),
    ('[arms]\nleft = {arm = "so101"}\nright = {arm = "koch"}\n[[step]]\ntogether = [{arm = "left", go = "home"}, '
     '{arm = "left", go = "rest"}]\n', "together moves each arm once"),
    ('[arms]\nleft = {arm = "so101"}\n[[step]]\narm = "right"\ngo = "home"\n', "arm 'right' is not in [arms]"),
    ('[arms]\nleft = {arm = "so101"}\nright = {arm = "koch"}\n[[step]]\ntogether = [{arm = "left", grip = "open"}, '
     '{arm = "right", go = "home"}]\n', "together move 1: needs exactly one of move, joints, go"),
    ('[arms]\nleft = {arm = "so101", port = "/dev/x"}\nright = {arm = "koch", port = "/dev/x"}\n[[step]]\nwait = 0\n',
     "two arms on one port"),
])
def test_a_malformed_two_arm_program_is_one_line_and_exit_2(text: str, words: str, tmp_path: Path) -> None:
    """``armctl run bad.toml``: one line naming what is wrong, exit 2, before any bus opens."""
    prog = tmp_path / "bad.toml"
    prog.write_text(text)
    r = run_armctl("run", str(prog), config=tmp_path / "c.toml")
    assert r.returncode == 2 and words in r.stderr and r.stderr.count("\n") == 1, r.stderr


def test_port_on_the_command_line_is_refused_for_a_program_that_names_its_arms(tmp_path: Path) -> None:
    """``armctl run two.toml --port P``: the program's [arms] give the ports; exit 2, one line."""
    prog = tmp_path / "two.toml"
    prog.write_text('[arms]\nleft = {arm = "so101"}\nright = {arm = "koch"}\n[[step]]\nwait = 0\n')
    r = run_armctl("run", str(prog), "--port", "/dev/pts/5", config=tmp_path / "c.toml")
    assert r.returncode == 2 and "[arms]" in r.stderr and "--port" in r.stderr, r.stderr
