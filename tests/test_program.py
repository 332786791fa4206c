"""`armctl run FILE.toml`: a program planned and checked whole, then run; judged from the physics.

`armctl run examples/pick_place.toml --scene cube --json` moves the scene's cube by contact and friction;
the cube's final position is the simulation's own (the world's free body), not what the program meant.
A program with a step that cannot be done is refused before anything moves (no goal on the virtual
bus's wire), naming the step.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from benchmarks.armctl_cli import run_armctl
from clihelp import REPO
from armctl.sim.launch import start_bus

PICK_PLACE = REPO / "examples" / "pick_place.toml"
PLACE = np.array([0.20, -0.06])  # [m] where pick_place.toml puts the cube (its header says so)
CUBE_HALF = 0.0125  # [m] half the shipped cube's edge: its centre's height on the table


def test_pick_and_place_moves_the_cube_to_the_place_spot(tmp_path: Path) -> None:
    """`armctl run examples/pick_place.toml --scene cube --json`"""
    none = tmp_path / "none.toml"
    none.touch()
    r = run_armctl("run", str(PICK_PLACE), "--scene", "cube", "--json", config=none, timeout=180)
    assert r.returncode == 0, r.stderr
    data = json.loads(r.stdout)
    cube = np.array(data["bodies"]["scene/cube"])
    assert np.linalg.norm(cube[:2] - PLACE) < 0.010, cube
    assert abs(cube[2] - CUBE_HALF) < 0.002, f"the cube is not resting on the table: {cube}"
    assert len(data["results"]) == data["steps"] == 11
    grips = [s for s in data["results"] if s["what"] == "grip close"]
    assert grips and grips[0]["holding"] and 0.020 < grips[0]["width"] < 0.032, grips


def test_a_step_that_cannot_be_done_refuses_the_program_before_anything_moves(tmp_path: Path) -> None:
    """`armctl run prog.toml --port P` with step 3 out of reach: exit 1 naming step 3; no goal on the wire."""
    prog = tmp_path / "prog.toml"
    prog.write_text('[[step]]\nmove = [0.2, 0.0, 0.15]\n[[step]]\ngrip = "open"\n[[step]]\nmove = [0.9, 0.0, 0.1]\n')
    none = tmp_path / "none.toml"
    none.touch()
    with start_bus("so101") as bus:
        mark = len(bus.goals())
        r = run_armctl("run", str(prog), "--port", bus.port, config=none)
        goals = bus.goals(mark)
    assert r.returncode == 1, (r.stdout, r.stderr)
    assert "step 3" in r.stderr and "nothing was moved" in r.stderr and r.stderr.count("\n") == 1, r.stderr
    assert goals == [], f"{len(goals)} goals went out"


def test_dry_run_prints_the_plan_and_moves_nothing(tmp_path: Path) -> None:
    """`armctl run examples/pick_place.toml --dry-run --port P`"""
    none = tmp_path / "none.toml"
    none.touch()
    with start_bus("so101") as bus:
        mark = len(bus.goals())
        r = run_armctl("run", str(PICK_PLACE), "--dry-run", "--port", bus.port, config=none)
        goals = bus.goals(mark)
    assert r.returncode == 0, r.stderr
    assert "11 steps planned and checked" in r.stdout and "dry run: nothing moved" in r.stdout, r.stdout
    assert goals == []


def test_a_malformed_program_is_one_line_naming_the_step_and_exit_2(tmp_path: Path) -> None:
    none = tmp_path / "none.toml"
    none.touch()
    cases = {
        '[[step]]\ngo = "home"\n[[step]]\nmove = [0.2, 0.0]\n': "step 2: move takes 3 numbers",
        '[[step]]\nmove = [0.2, 0.0, 0.1]\nwait = 1\n': "step 1: needs exactly one of",
        '[[step]]\ngrip = "tight"\n': "step 1: grip takes",
        '[[step]]\nmove = [0.2, 0.0, 0.1]\nspeeed = 1\n': "does not take 'speeed'",
        'arm = "koch"\n[[step]]\ngo = "home"\n': "written for the koch",
        "repeat = 0\n[[step]]\nwait = 0\n": "repeat must be",
    }
    for text, words in cases.items():
        prog = tmp_path / "bad.toml"
        prog.write_text(text)
        r = run_armctl("run", str(prog), config=none)
        assert r.returncode == 2 and words in r.stderr and r.stderr.count("\n") == 1, (text, r.stderr)
