"""Calibration that cannot be silently missing (issue 10, section 4, first two items), run as a user
runs armctl: the console script, over ``armctl sim-bus``.

- a user file named by ``--config`` or ``$ARMCTL_CONFIG`` that does not exist is an error (exit 2,
  one line naming it), not an empty calibration; the default place may be empty; ``calibrate``
  may create the file it writes;
- servos that read outside the model's range (a bus with random factory zeros, not calibrated):
  ``where`` and ``move`` say the arm looks uncalibrated and name ``armctl calibrate``, in degrees.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from benchmarks.armctl_cli import run_armctl
from armctl.controller.config import load_arm
from armctl.controller.userconfig import load_user_config
from armctl.sim.launch import start_bus


def one_line(text: str) -> str:
    lines = [ln for ln in text.splitlines() if ln.strip()]
    assert len(lines) == 1, f"expected one line, got {lines!r}"
    return lines[0]


# ------------------------------------------------------------------ a named user file must exist
def test_missing_config_option_is_an_error_and_nothing_moves(tmp_path: Path) -> None:
    """``armctl move 0.2 0 0.15 --port P --config /tmp/.../typo.toml``: exit 2, one line naming the
    file, no goal on the wire, torque off."""
    typo = tmp_path / "typo.toml"
    with start_bus("so101") as bus:
        mark = len(bus.goals())
        r = run_armctl("move", "0.2", "0", "0.15", "--port", bus.port, "--config", str(typo),
                       config=tmp_path / "user.toml")
        assert r.returncode == 2, (r.stdout, r.stderr)
        line = one_line(r.stderr)
        assert str(typo) in line and "does not exist" in line and "--config" in line, line
        assert bus.goals(mark) == [] and not any(bus.truth()["torque_enabled"])


def test_missing_armctl_config_is_an_error(tmp_path: Path) -> None:
    """``ARMCTL_CONFIG=/tmp/.../gone.toml armctl where``: exit 2, one line naming the file."""
    gone = tmp_path / "gone.toml"
    r = run_armctl("where", config=tmp_path / "user.toml", env={"ARMCTL_CONFIG": str(gone)})
    assert r.returncode == 2, (r.stdout, r.stderr)
    line = one_line(r.stderr)
    assert str(gone) in line and "ARMCTL_CONFIG" in line, line
    assert r.stdout == ""


def test_missing_file_at_the_default_place_is_fine(tmp_path: Path) -> None:
    """``armctl where`` with no ``$ARMCTL_CONFIG`` and no ~/.config/armctl/so101.toml: the nominal calibration."""
    home = tmp_path / "home"
    home.mkdir()
    env = {"HOME": str(home), "XDG_CONFIG_HOME": str(home / ".config")}
    r = run_armctl("where", config=tmp_path / "user.toml", env={**env, "ARMCTL_CONFIG": ""})
    assert r.returncode == 0, r.stderr
    assert "tip gripperframe at" in r.stdout


def test_calibrate_may_create_the_file_armctl_config_names(tmp_path: Path) -> None:
    """``ARMCTL_CONFIG=/tmp/.../new.toml armctl calibrate --from-lerobot F``: writes the new file
    (calibrate is the command that creates it); ``armctl where`` then reads it."""
    cfg = load_arm("so101")
    lerobot = {n: {"id": j.id, "drive_mode": 0, "homing_offset": 0, "range_min": 1000, "range_max": 3000}
               for n, j in zip(cfg.joint_names, cfg.joints)}
    src = tmp_path / "follower.json"
    src.write_text(json.dumps(lerobot))
    new = tmp_path / "sub" / "new.toml"
    r = run_armctl("calibrate", "--from-lerobot", str(src), config=tmp_path / "user.toml",
                   env={"ARMCTL_CONFIG": str(new)})
    assert r.returncode == 0, r.stderr
    assert len(load_user_config("so101", new).calibration) == len(cfg.joints)
    assert run_armctl("where", config=new).returncode == 0


def test_calibrate_out_does_not_excuse_a_missing_config(tmp_path: Path) -> None:
    """``armctl calibrate --from-lerobot F --out OUT --config /tmp/.../typo.toml``: the file read for
    settings must exist (only the file calibrate writes may be new): exit 2, nothing written."""
    src = tmp_path / "follower.json"
    src.write_text("{}")
    out = tmp_path / "out.toml"
    r = run_armctl("calibrate", "--from-lerobot", str(src), "--out", str(out), "--config", str(tmp_path / "typo.toml"),
                   config=tmp_path / "user.toml")
    assert r.returncode == 2 and "typo.toml" in one_line(r.stderr), r.stderr
    assert not out.exists()


# ------------------------------------------------------------------ readings outside the model's range
UNCALIBRATED = [("so101", 3), ("koch", 3)]  # (arm, --seed of --factory-zeros random)


def outside_the_model(arm: str, joints: dict[str, float]) -> dict[str, float]:
    """The joints whose reading [rad] lies outside the model's range (arm.toml / MJCF), more than 3 deg."""
    cfg = load_arm(arm)
    return {j.name: joints[j.name] for j in cfg.joints
            if joints[j.name] < j.lower - math.radians(3) or joints[j.name] > j.upper + math.radians(3)}


@pytest.mark.parametrize("arm,seed", UNCALIBRATED)
def test_where_and_move_say_the_arm_looks_uncalibrated(arm: str, seed: int, tmp_path: Path) -> None:
    """``armctl sim-bus --arm ARM --factory-zeros random``, then ``armctl where --port P`` and
    ``armctl move X Y Z --port P``: both say the arm looks uncalibrated, name ``armctl calibrate``
    and the joints in degrees; where still prints the pose (exit 0), move refuses (exit 2, nothing sent)."""
    config = tmp_path / "user.toml"
    target = [str(v) for v in load_arm(arm).example_target]
    with start_bus(arm, factory_zeros="random", seed=seed) as bus:
        w = run_armctl("where", "--arm", arm, "--port", bus.port, "--json", config=config)
        assert w.returncode == 0, w.stderr
        joints = json.loads(w.stdout)["joints"]
        off = outside_the_model(arm, joints)
        assert off, f"seed {seed} must leave a joint outside the model's range: {joints}"
        for line in (one_line(w.stderr), json.loads(w.stdout)["warning"]):
            assert "looks uncalibrated" in line and "armctl calibrate" in line, line
            for name, q in off.items():
                # the joint, its reading in degrees (to 0.5 deg: the arm is limp and may settle)
                m = re.search(rf"{name} reads ([-+][0-9.]+) deg", line)
                assert m and abs(float(m.group(1)) - math.degrees(q)) < 0.5, (name, line)
        plain = run_armctl("where", "--arm", arm, "--port", bus.port, config=config)
        assert plain.returncode == 0 and "joints [deg]" in plain.stdout
        assert "looks uncalibrated" in one_line(plain.stderr)

        mark = len(bus.goals())
        m = run_armctl("move", *target, "--arm", arm, "--port", bus.port, config=config)
        assert m.returncode == 2, (m.stdout, m.stderr)
        line = one_line(m.stderr)
        assert "looks uncalibrated" in line and "armctl calibrate" in line and " deg" in line, line
        assert all(name in line for name in off), line
        assert "moving to" not in m.stdout
        assert bus.goals(mark) == [] and not any(bus.truth()["torque_enabled"])


def test_a_calibrated_arm_on_the_same_bus_is_not_called_uncalibrated(tmp_path: Path) -> None:
    """``armctl where --port P`` on the nominal bus (servos as arm.toml says): no warning at all."""
    with start_bus("so101") as bus:
        r = run_armctl("where", "--port", bus.port, config=tmp_path / "user.toml")
        assert r.returncode == 0 and r.stderr == "", r.stderr
        q = np.array(bus.q())
        assert not outside_the_model("so101", dict(zip(load_arm("so101").joint_names, q)))


def test_where_gives_a_slide_in_mm(tmp_path: Path) -> None:
    """``armctl where --arm gantry --port P``: the gantry's slide "lift" in mm (it printed metres as
    degrees), its hinges in degrees, as the physics has them."""
    names = load_arm("gantry").joint_names
    with start_bus("gantry") as bus:
        r = run_armctl("where", "--arm", "gantry", "--port", bus.port, config=tmp_path / "user.toml")
        assert r.returncode == 0, r.stderr
        q = dict(zip(names, bus.q()))
    assert "joints [deg, mm for slides]" in r.stdout, r.stdout
    m = re.search(r"^\s+lift\s+([-+][0-9.]+) mm$", r.stdout, re.MULTILINE)
    assert m and abs(float(m.group(1)) - q["lift"] * 1000) < 0.5, (r.stdout, q["lift"])
    m = re.search(r"^\s+elbow\s+([-+][0-9.]+)$", r.stdout, re.MULTILINE)
    assert m and abs(float(m.group(1)) - math.degrees(q["elbow"])) < 0.5, (r.stdout, q["elbow"])


def test_uncalibrated_slide_is_named_in_mm(tmp_path: Path) -> None:
    """The uncalibrated message for a slide reading off its range gives mm (no bus: the gantry's
    random factory zeros stay within the driver's 50 mm margin, so this is checked on the Arm)."""
    from armctl.controller.arm import Arm
    from armctl.controller.userconfig import Calibration, Settings, UserConfig

    arm = Arm(load_arm("gantry"), UserConfig(Calibration(), Settings(), tmp_path / "none.toml"))
    q = arm.config.keyframe(arm.config.home).copy()
    i = arm.joint_names.index("lift")
    q[i] = 0.25  # [m]: the lift travels +-60 mm
    line = arm.uncalibrated(q, margin=0.05)
    assert line is not None and "lift reads +250.0 mm (range -60.0 to +60.0 mm)" in line and "armctl calibrate" in line
    q[i] = 0.0
    assert arm.uncalibrated(q, margin=0.05) is None
