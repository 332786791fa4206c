"""Calibration records: tick <-> rad conversions, encodings, LeRobot calibration import; and ``armctl
calibrate`` on the virtual bus: its messages and README's walk-through, the arm posed by ``armctl sim-bus --hand``."""

from __future__ import annotations

import json
import math
import re
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from armctl.drivers.calibration import (
    JointCalibration,
    from_lerobot,
    read_lerobot,
)
from armctl.models.errors import ConfigError, LimitError
from armctl.drivers.tables import (
    DYNAMIXEL_MODELS,
    FEETECH_MODELS,
    Reg,
    decode,
    encode,
    from_raw,
    servo_model,
    to_raw,
)

TICK = 2 * math.pi / 4096


# ------------------------------------------------------------------ tick <-> rad
@st.composite
def calibrations(draw: st.DrawFn) -> JointCalibration:
    tpt = draw(st.sampled_from([4096, 1024]))
    zero = draw(st.integers(min_value=0, max_value=tpt - 1))
    direction = draw(st.sampled_from([1, -1]))
    step = 2 * math.pi / tpt
    # a range of whole ticks that stays inside 0..tpt-1 on the encoder
    span_lo = draw(st.integers(min_value=0, max_value=zero))
    span_hi = draw(st.integers(min_value=zero, max_value=tpt - 1))
    if span_hi - span_lo < 2:
        span_lo, span_hi = max(0, zero - 1), min(tpt - 1, zero + 1)
    ends = sorted(direction * (t - zero) * step for t in (span_lo, span_hi))
    return JointCalibration(zero_ticks=zero, direction=direction, lower=ends[0], upper=ends[1], ticks_per_turn=tpt)


@settings(max_examples=300, deadline=None)
@given(cal=calibrations(), frac=st.floats(min_value=0.0, max_value=1.0))
def test_rad_to_ticks_round_trip_is_within_half_a_tick(cal: JointCalibration, frac: float) -> None:
    q = cal.lower + frac * (cal.upper - cal.lower)
    ticks = cal.rad_to_ticks(q)
    assert 0 <= ticks < cal.ticks_per_turn
    assert abs(cal.ticks_to_rad(ticks) - q) <= 0.5 * cal.rad_per_tick + 1e-12


@settings(max_examples=300, deadline=None)
@given(cal=calibrations(), data=st.data())
def test_ticks_to_rad_round_trip_is_exact_on_whole_ticks(cal: JointCalibration, data: st.DataObject) -> None:
    lo, hi = sorted(cal.zero_ticks + cal.direction * round(v / cal.rad_per_tick) for v in (cal.lower, cal.upper))
    ticks = data.draw(st.integers(min_value=lo, max_value=hi))
    assert cal.rad_to_ticks(cal.ticks_to_rad(ticks)) == ticks


def test_round_trip_seeded_rng_across_many_joints() -> None:
    rng = np.random.default_rng(7)
    cals = [
        JointCalibration(int(z), int(d), -1.2, 1.3)
        for z, d in zip(rng.integers(900, 3200, size=50), rng.choice([1, -1], size=50))
    ]
    q = rng.uniform(-1.2, 1.3, size=50)
    back = np.array([c.ticks_to_rad(c.rad_to_ticks(v)) for c, v in zip(cals, q)])
    assert np.max(np.abs(back - q)) <= 0.5 * TICK + 1e-12


def test_rounds_never_truncates() -> None:
    cal = JointCalibration(2048, 1, -1.0, 1.0)
    assert cal.rad_to_ticks(0.9 * TICK) == 2049  # int() would give 2048
    assert cal.rad_to_ticks(-0.9 * TICK) == 2047


def test_reversed_joint_with_offset() -> None:
    cal = JointCalibration(zero_ticks=1000, direction=-1, lower=-1.0, upper=1.0)
    assert cal.rad_to_ticks(0.5) == round(1000 - 0.5 / TICK)
    assert cal.ticks_to_rad(1000 - 100) == pytest.approx(100 * TICK)


def test_out_of_range_angle_is_refused_not_wrapped() -> None:
    cal = JointCalibration(2048, 1, -1.0, 1.0)
    with pytest.raises(LimitError, match="outside the limits"):
        cal.rad_to_ticks(1.2)
    with pytest.raises(LimitError, match="finite"):
        cal.rad_to_ticks(math.nan)
    near_wrap = JointCalibration(100, 1, -1.0, 1.0)  # -1 rad is 652 ticks below 100: past the encoder's 0
    with pytest.raises(LimitError, match="encoder wrap"):
        near_wrap.rad_to_ticks(-1.0)


def test_wrap_is_resolved_towards_the_calibrated_range() -> None:
    cal = JointCalibration(4000, 1, -0.5, 0.5)
    # a joint range that crosses the encoder's 4095 -> 0 wrap reads continuously
    assert cal.ticks_to_rad(10) == pytest.approx((4096 + 10 - 4000) * TICK)
    assert cal.ticks_to_rad(3990) == pytest.approx(-10 * TICK)


# ------------------------------------------------------------------ register encodings
@pytest.mark.parametrize(
    ("sign_bit", "value", "raw"),
    [(11, -100, 0x0864), (11, 100, 0x0064), (15, -1, 0x8001), (15, 4095, 0x0FFF), (10, -1000, 0x07E8)],
)
def test_sign_magnitude(sign_bit: int, value: int, raw: int) -> None:
    model = servo_model("sts3215")
    reg = {11: Reg.HOMING_OFFSET, 15: Reg.PRESENT_POSITION, 10: Reg.PRESENT_LOAD}[sign_bit]
    r = model.reg(reg)
    assert to_raw(r, value) == raw
    assert from_raw(r, raw) == value


def test_sign_magnitude_range_is_checked() -> None:
    r = servo_model("sts3215").reg(Reg.HOMING_OFFSET)
    with pytest.raises(ValueError, match="sign-magnitude"):
        to_raw(r, 2048)


def test_byte_order_per_series() -> None:
    sts, scs = servo_model("sts3215"), servo_model("scs0009")
    assert encode(sts, sts.reg(Reg.GOAL_POSITION), 0x0123) == b"\x23\x01"
    assert encode(scs, scs.reg(Reg.GOAL_POSITION), 0x0123) == b"\x01\x23"
    assert decode(scs, scs.reg(Reg.GOAL_POSITION), b"\x81\x00") == -256  # bit 15 set: negative


def test_dynamixel_twos_complement_and_model_numbers() -> None:
    xl = servo_model("xl430-w250")
    assert encode(xl, xl.reg(Reg.PRESENT_VELOCITY), -2) == b"\xfe\xff\xff\xff"
    assert decode(xl, xl.reg(Reg.PRESENT_VELOCITY), b"\xfe\xff\xff\xff") == -2
    assert {k: m.model_number for k, m in DYNAMIXEL_MODELS.items()}["xl330-m288"] == 1200
    assert FEETECH_MODELS["sts3215"].model_number == 777


def test_error_bits_decode_to_words() -> None:
    assert servo_model("xl430-w250").decode_errors(0b100100) == ("overheating", "overload")
    assert servo_model("sts3215").decode_errors(0b100001) == ("input_voltage", "overload")


def test_unknown_model_lists_the_known_ones() -> None:
    with pytest.raises(ConfigError, match="known: .*sts3215"):
        servo_model("sts9999")


# ------------------------------------------------------------------ LeRobot import
LEROBOT = {
    "shoulder_pan": {"id": 1, "drive_mode": 0, "homing_offset": -1035, "range_min": 800, "range_max": 3300},
    "shoulder_lift": {"id": 2, "drive_mode": 0, "homing_offset": 912, "range_min": 756, "range_max": 3353},
    "elbow_flex": {"id": 3, "drive_mode": 1, "homing_offset": -311, "range_min": 868, "range_max": 3061},
}


@pytest.fixture()
def lerobot_file(tmp_path: Path) -> Path:
    path = tmp_path / "follower.json"
    path.write_text(json.dumps(LEROBOT))
    return path


def test_lerobot_file_gives_the_same_radians_as_the_armctl_calibration(lerobot_file: Path) -> None:
    joints = ["shoulder_pan", "shoulder_lift", "elbow_flex"]
    cals = from_lerobot(lerobot_file, joints, directions=[1, -1, 1])
    # the equivalent armctl calibrations: q = 0 where LeRobot's homing offset made present read 2047
    expected = {
        "shoulder_pan": JointCalibration(2047, 1, (800 - 2047) * TICK, (3300 - 2047) * TICK),
        "shoulder_lift": JointCalibration(2047, -1, -(3353 - 2047) * TICK, -(756 - 2047) * TICK),
        "elbow_flex": JointCalibration(2047, -1, -(3061 - 2047) * TICK, -(868 - 2047) * TICK),  # drive_mode 1
    }
    rng = np.random.default_rng(3)
    for name in joints:
        entry = LEROBOT[name]
        ticks = rng.integers(entry["range_min"], entry["range_max"] + 1, size=200)
        got = [cals[name].ticks_to_rad(int(t)) for t in ticks]
        want = [expected[name].ticks_to_rad(int(t)) for t in ticks]
        assert got == pytest.approx(want, abs=1e-12)
        assert (cals[name].lower, cals[name].upper) == pytest.approx((expected[name].lower, expected[name].upper))
        assert cals[name].ticks_to_rad(2047) == 0.0


def test_lerobot_limits_are_intersected_with_the_model_limits(lerobot_file: Path) -> None:
    cals = from_lerobot(lerobot_file, ["shoulder_pan"], lower={"shoulder_pan": -1.0}, upper={"shoulder_pan": 3.0})
    assert cals["shoulder_pan"].lower == -1.0
    assert cals["shoulder_pan"].upper == pytest.approx((3300 - 2047) * TICK)


def test_lerobot_range_mid_zero(lerobot_file: Path) -> None:
    cal = from_lerobot(lerobot_file, ["shoulder_pan"], zero="range_mid")["shoulder_pan"]
    assert cal.zero_ticks == 2050
    assert cal.ticks_to_rad(2050) == 0.0


def test_lerobot_drive_mode_applied_by_the_servo_is_not_applied_twice(lerobot_file: Path) -> None:
    cal = from_lerobot(lerobot_file, ["elbow_flex"], drive_mode_in_servo=True)["elbow_flex"]
    assert cal.direction == 1


def test_lerobot_names_can_be_mapped(lerobot_file: Path) -> None:
    cals = from_lerobot(lerobot_file, {"Rotation": "shoulder_pan"})
    assert set(cals) == {"Rotation"}


def test_lerobot_missing_motor_is_named(lerobot_file: Path) -> None:
    with pytest.raises(ConfigError, match="no motor 'wrist_roll'.*it has 'shoulder_pan'"):
        from_lerobot(lerobot_file, ["shoulder_pan", "wrist_roll"])


@pytest.mark.parametrize(
    ("patch", "message"),
    [
        ({"range_min": 3400}, "range_min 3400 >= range_max 3300"),
        ({"id": "1"}, "key 'id' must be an integer, got '1'"),
        ({"drive_mode": 2}, "drive_mode must be 0 or 1, got 2"),
    ],
)
def test_lerobot_bad_entries_say_what_is_wrong(tmp_path: Path, patch: dict, message: str) -> None:
    path = tmp_path / "bad.json"
    path.write_text(json.dumps({"shoulder_pan": {**LEROBOT["shoulder_pan"], **patch}}))
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(")", r"\)")):
        read_lerobot(path)


def test_lerobot_not_json(tmp_path: Path) -> None:
    path = tmp_path / "x.json"
    path.write_text("{not json")
    with pytest.raises(ConfigError, match="not valid JSON"):
        read_lerobot(path)


# ------------------------------------------------------------------ armctl calibrate on the virtual bus
def _one_line(text: str) -> str:
    lines = [ln for ln in text.splitlines() if ln.strip()]
    assert len(lines) == 1, f"expected one line, got {lines!r}"
    return lines[0]


def _seed_with_a_reversed_servo_whose_range_wraps(arm: str) -> tuple[int, str]:
    """A seed for ``--factory-zeros random`` giving one servo a mount sign against arm.toml's direction such
    that, taken with arm.toml's direction, its range crosses the encoder wrap; and that joint."""
    import armctl.sim.bus as simbus
    from armctl.sim.tables import table
    from armctl.sim.world import World

    entry = simbus.load_arm(arm)
    ranges = np.asarray(World(entry.mjcf, [j.name for j in entry.joints], [j.servo for j in entry.joints]).joint_range)
    tables = [table(j.servo) for j in entry.joints]
    for seed in range(1000):
        zeros = simbus.random_zeros(ranges, [t.ticks_per_turn for t in tables], [t.position_max for t in tables],
                                    [j.travel_per_turn for j in entry.joints], seed)
        for (zero, sign), j, (lo, hi), t in zip(zeros, entry.joints, ranges, tables):
            ends = [zero + j.direction * q * t.ticks_per_turn / (2 * math.pi) for q in (lo, hi)]
            if sign != j.direction and not 0 <= min(ends) <= max(ends) <= t.ticks_per_turn - 1:
                return seed, j.name
    raise AssertionError("no such seed")


def _calibrate_env(home: Path) -> dict[str, str]:
    """A user's shell: no $ARMCTL_CONFIG, $HOME a folder of the test's own."""
    from benchmarks.armctl_cli import armctl_env

    env = armctl_env(home / "unused.toml")
    for key in ("ARMCTL_CONFIG", "XDG_CONFIG_HOME"):
        env.pop(key, None)
    env["HOME"] = str(home)
    return env


def test_a_joint_never_moved_in_the_direction_step_is_tried_three_times_then_stops(tmp_path: Path) -> None:
    """``armctl calibrate --port P --directions``, Enter pressed without moving shoulder_pan: "try 2 of 3",
    "try 3 of 3" (never "try 4 of 3"), then one line on stderr naming the joint, exit 1, nothing written."""
    from benchmarks.armctl_cli import run_armctl
    from armctl.sim.launch import start_bus

    out = tmp_path / "so101.toml"
    with start_bus("so101", factory_zeros="random", seed=5) as bus:  # limp at rest: shoulder_pan stays put
        r = run_armctl("calibrate", "--port", bus.port, "--directions", "--out", str(out),
                       config=tmp_path / "none.toml", stdin="\n" * 10, timeout=60)
    assert r.returncode == 1, r.stderr
    assert re.findall(r"shoulder_pan moved only [-+]\d+\.\d degrees; move it further \(try (\d) of (\d)\)",
                      r.stdout) == [("2", "3"), ("3", "3")]
    assert "of 3)" not in r.stdout.split("try 3 of 3")[-1]
    line = _one_line(r.stderr)
    assert "shoulder_pan moved only" in line and "in each of 3 tries" in line and "nothing was written" in line
    assert r.stdout.count("Move shoulder_pan by 10-30 degrees") == 3
    assert not out.exists()


def test_a_servo_mounted_the_other_way_round_is_sent_to_calibrate_directions(tmp_path: Path) -> None:
    """``armctl calibrate --port P --no-ranges`` (no ``--directions``) on a bus whose servo turns against
    arm.toml's direction so that its range crosses the encoder wrap: exit 2, one line naming the joint
    and ``armctl calibrate --directions`` (not re-mounting the horn), nothing written."""
    from benchmarks.armctl_cli import run_armctl
    from clihelp import Hand
    from armctl.sim.launch import start_bus

    seed, joint = _seed_with_a_reversed_servo_whose_range_wraps("so101")
    out = tmp_path / "so101.toml"
    with start_bus("so101", factory_zeros="random", seed=seed, extra_args=["--hand"]) as bus:
        assert Hand.type(bus, "zero") == "hand: holding the arm in its zero pose"
        r = run_armctl("calibrate", "--port", bus.port, "--no-ranges", "--out", str(out),
                       config=tmp_path / "none.toml", stdin="\n", timeout=60)
        reg = bus.request("registers", joint=joint)
    assert reg["mount_sign"] == -1  # arm.toml says +1: the case this message is for
    assert r.returncode == 2, r.stdout + r.stderr
    line = _one_line(r.stderr)
    assert f"{joint} turns the other way from arm.toml's direction" in line
    assert "`armctl calibrate --directions`" in line and "re-mount" not in line
    assert not out.exists()


def test_readme_calibration_walk_through_runs_on_the_virtual_bus(tmp_path: Path) -> None:
    """README's calibration walk-through on the virtual bus, only documented commands, two terminals:

        armctl sim-bus --arm so101 --factory-zeros random --hand     (types: zero, JOINT 15 ..., sweep, let go)
        armctl calibrate --port P --directions --out sim-so101.toml  (Enter at each prompt)
        armctl torque on --port P --config sim-so101.toml
        armctl move 0.2 0.0 0.15 --port P --config sim-so101.toml

    The calibration written to sim-so101.toml matches the servos' factory zeros and mount
    signs (their registers) and the joints' whole ranges; the move ends at the target in the physics."""
    import subprocess
    import tomllib

    from benchmarks.armctl_cli import TipFK, armctl_command
    from clihelp import Hand, calibrate_by_hand
    from armctl.sim.launch import start_bus

    home = tmp_path / "home"
    home.mkdir()
    env = _calibrate_env(home)
    seed, reversed_joint = _seed_with_a_reversed_servo_whose_range_wraps("so101")  # --directions is needed
    with start_bus("so101", factory_zeros="random", seed=seed, extra_args=["--hand"]) as bus:
        rc, seen, replies, stderr = calibrate_by_hand(
            armctl_command("calibrate", "--port", bus.port, "--directions", "--out", "sim-so101.toml"), bus,
            cwd=tmp_path, env=env)
        assert rc == 0, stderr + "\n".join(seen)
        assert not any("could not" in r or "short" in r for r in replies), "\n".join(replies)
        assert len(replies) == 1 + 6 + 1

        path = tmp_path / "sim-so101.toml"
        assert "calibration of the so101 written to sim-so101.toml:" in seen
        assert not (home / ".config").exists()  # nothing of the user's own calibration was touched
        with open(path, "rb") as f:
            cal = tomllib.load(f)["calibration"]
        truth = bus.truth()
        from armctl.controller.config import load_arm
        from armctl.controller.gripper import jaw_geometry

        jaws = jaw_geometry(load_arm("so101"))
        for name, (lo, hi) in zip(truth["joints"], truth["range"]):
            reg = bus.request("registers", joint=name)
            assert abs(cal[name]["zero_ticks"] - reg["factory_zero"]) <= 4, name
            assert cal[name]["direction"] == reg["mount_sign"], name
            if name == jaws.joint:  # the jaws meet (and press a little into each other) before the joint's limit
                assert lo - math.radians(1.0) <= cal[name]["lower"] <= jaws.closed + math.radians(1.0), name
            else:
                assert cal[name]["lower"] == pytest.approx(lo, abs=math.radians(1.0)), name
            assert cal[name]["upper"] == pytest.approx(hi, abs=math.radians(1.0)), name
        assert cal[reversed_joint]["direction"] == -1

        def armctl(*args: str) -> subprocess.CompletedProcess[str]:
            return subprocess.run(armctl_command(*args), cwd=str(tmp_path), env=env, text=True, capture_output=True,
                                  timeout=120)

        r = armctl("torque", "on", "--port", bus.port, "--config", "sim-so101.toml")
        assert r.returncode == 0, r.stderr
        assert Hand.type(bus, "let go") == "hand: let go of the arm"
        r = armctl("move", "0.2", "0.0", "0.15", "--port", bus.port, "--config", "sim-so101.toml")
        assert r.returncode == 0, r.stdout + r.stderr
        time.sleep(0.2)
        tip = TipFK("so101")(bus.q())
    assert np.linalg.norm(tip - np.array([0.2, 0.0, 0.15])) < 0.002
