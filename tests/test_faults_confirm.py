"""A hardware error stops a move only when a second read of the servo's error register confirms it.

A reply can pass its checksum and still be garbage (Feetech's checksum is one
byte: a garbled frame passes one time in 256), and its status byte then names
an error the servo does not have. The drivers read the error register again
before they raise (``SerialServoBus._confirm_faults``): a one-off error bit
costs a read, a latched error stops the move and is named.

The one-off bit is forged on the virtual bus by the ``errbit`` fault
(:mod:`sim.faults`): the status byte of a state reply says overload, with a
valid checksum/CRC, while the servo itself is fine. Judged from the physics
(``BusHandle.q()``) and armctl's exit code and stderr.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest

from armctl.sim.launch import start_bus
from benchmarks.armctl_cli import TipFK, run_armctl

FAR = {"so101": ("0.25", "0.1", "0.1"), "koch": ("0.15", "0.05", "0.05")}  # 2-3 s at --speed 0.3


@pytest.mark.parametrize("arm", ["so101", "koch"])
def test_a_one_off_error_bit_does_not_stop_a_move_a_latched_error_does(arm: str, tmp_path: Path) -> None:
    """``armctl move X Y Z --arm ARM --port P --speed 0.3`` over ``armctl sim-bus --fault
    errbit:id=3:packet=sync_read:p=0.05:seed=1``: the move completes at the target; the same move after
    ``--fault hwerror:id=3:error=overheating`` exits 3 naming servo 3 (elbow_flex) and overheating."""
    none = tmp_path / "none.toml"  # no user file: the nominal calibration, which the virtual bus matches
    fk = TipFK(arm)
    with start_bus(arm, faults=("errbit:id=3:packet=sync_read:p=0.05:seed=1",)) as bus:
        r = run_armctl("move", *FAR[arm], "--arm", arm, "--port", bus.port, "--speed", "0.3", "--json", config=none)
        forged = next(f["applied"] for f in bus.faults() if f["kind"] == "errbit")
        assert r.returncode == 0, r.stderr
        assert forged >= 2, forged  # error bits came, on replies the move used
        assert json.loads(r.stdout)["reached"]
        time.sleep(0.2)
        assert np.linalg.norm(fk(bus.q()) - np.array(FAR[arm], dtype=float)) < 0.002

        home = run_armctl("home", "--arm", arm, "--port", bus.port, config=none)
        assert home.returncode == 0, home.stderr
        bus.inject("hwerror:id=3:error=overheating")  # latched in the servo: its register says so too
        mark = len(bus.goals())
        r = run_armctl("move", *FAR[arm], "--arm", arm, "--port", bus.port, "--speed", "0.3", config=none)
        assert r.returncode == 3, (r.stdout, r.stderr)
        lines = r.stderr.splitlines()
        assert len(lines) == 1 and "servo 3 (elbow_flex)" in lines[0] and "overheating" in lines[0], r.stderr
        assert bus.goals(mark) == []  # refused before anything moved
