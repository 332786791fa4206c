"""Input checks that moved the arm wrongly or not at all (issue 10, section 6), run as a user runs
armctl: the console script over ``armctl sim-bus``, judged from the bus's physics. (The one-line
refusals of bad input are in test_bad_input.py.)

- a negative first coordinate (``move -1e-2 0.2 0.1``) is a number, and the arm goes there;
- ``rest`` / ``home`` whose keyframe the calibrated ranges clip say which joint, by how much, and
  exit 1; the arm goes to the nearest pose inside the limits and no goal passes them.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np

from benchmarks.armctl_cli import TipFK, run_armctl
from armctl.controller.config import load_arm
from armctl.sim.launch import start_bus

SO101 = load_arm("so101")


def test_negative_first_coordinate_moves_there(tmp_path: Path) -> None:
    """``armctl move -1e-2 0.2 0.1 --port P``: argparse took "-1e-2" for an option; the tip ends there."""
    fk = TipFK("so101")
    with start_bus("so101") as bus:
        r = run_armctl("move", "-1e-2", "0.2", "0.1", "--port", bus.port, config=tmp_path / "user.toml")
        assert r.returncode == 0, r.stderr
        assert np.linalg.norm(fk(bus.q()) - [-0.01, 0.2, 0.1]) < 0.002


def test_rest_clipped_by_the_calibrated_range_says_so_and_exits_1(tmp_path: Path) -> None:
    """``armctl rest --port P`` with wrist_flex calibrated to stop at 0.8 rad (rest asks +51.6 deg):
    exit 1 naming wrist_flex and the 5.8 deg it was clipped by; the wrist stops at the limit."""
    i = SO101.joint_names.index("wrist_flex")
    rest, home = SO101.keyframe(SO101.rest), SO101.keyframe(SO101.home)
    upper = 0.8
    assert rest[i] > upper + math.radians(5) and home[i] < upper  # rest lies beyond the calibrated limit
    config = tmp_path / "user.toml"
    config.write_text(f"[calibration.wrist_flex]\nupper = {upper}\n")
    with start_bus("so101", keyframe="home") as bus:
        mark = len(bus.goals())
        r = run_armctl("rest", "--port", bus.port, config=config)
        assert r.returncode == 1, (r.stdout, r.stderr)
        line = r.stderr.strip()
        assert len(r.stderr.splitlines()) == 1, r.stderr
        m = re.search(r"wrist_flex by ([0-9.]+) deg to ([-+][0-9.]+) deg", line)
        assert m, line
        assert abs(float(m.group(1)) - math.degrees(rest[i] - upper)) < 0.05, line
        assert abs(float(m.group(2)) - math.degrees(upper)) < 0.05, line
        assert "not reached as asked" in line and str(config) in line, line
        assert "rest pose reached" not in r.stdout, r.stdout
        # physics: at the limit, not at the keyframe; no goal on the wire beyond the limit
        q = bus.q()
        assert abs(q[i] - upper) < math.radians(1.5), math.degrees(q[i])
        tick = 2 * math.pi / 4096
        sent = [g for g in bus.goals(mark) if g["joint"] == i]
        assert sent and max(g["q"] for g in sent) <= upper + tick
        # the other joints did reach the keyframe
        others = [k for k in range(len(rest)) if k != i]
        assert np.max(np.abs(q[others] - rest[others])) < math.radians(2)
        # home is inside the calibrated range: reached, exit 0
        h = run_armctl("home", "--port", bus.port, config=config)
        assert h.returncode == 0 and "home pose reached" in h.stdout, (h.stdout, h.stderr)
