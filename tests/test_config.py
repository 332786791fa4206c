"""controller/config.py: arm.toml + MJCF limits + the user's calibration and settings."""

from __future__ import annotations

import math
import re
from pathlib import Path

import mujoco
import numpy as np
import pytest

from armctl import models
from armctl.controller import config, userconfig
from armctl.controller.config import load_arm
from armctl.controller.userconfig import (
    Calibration,
    JointOverride,
    Settings,
    load_user_config,
    user_config_path,
    write_calibration,
    write_user_config,
)
from armctl.drivers.base import ExitPolicy
from armctl.drivers.calibration import JointCalibration, SlideCalibration
from armctl.models.errors import ConfigError
from armctl.drivers.tables import servo_model

SO101_XML = models.arm_dir("so101") / "so101.xml"
GANTRY_XML = models.arm_dir("gantry") / "gantry.xml"


# ------------------------------------------------------------------ helpers
def arm_toml(arm_extra: str = "", joints: str | None = None, mjcf: Path = SO101_XML, arm_lines: str | None = None) -> str:
    """An so101-like arm.toml; ``joints`` replaces the [[joint]] tables."""
    head = arm_lines if arm_lines is not None else f"""
name = "test"
mjcf = "{mjcf.as_posix()}"
tip = "gripperframe"
vendor = "feetech"
protocol = "sts"
baud = 1000000
ik_mode = "axis"
home = "home"
rest = "rest"
"""
    if joints is None:
        names = ["shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper"]
        joints = "".join(
            f'\n[[joint]]\nname = "{n}"\nid = {i + 1}\nservo = "sts3215"\ndirection = 1\nzero_ticks = 2048\n'
            for i, n in enumerate(names)
        )
    return f"[arm]{head}{arm_extra}\n{joints}"


def one_joint(**fields: object) -> str:
    base = {"name": "shoulder_pan", "id": 1, "servo": "sts3215", "direction": 1, "zero_ticks": 2048}
    base.update(fields)
    def toml(v: object) -> str:
        return ("true" if v else "false") if isinstance(v, bool) else repr(v).replace("'", '"')

    body = "".join(f"{k} = {toml(v)}\n" for k, v in base.items() if v is not None)
    return "\n[[joint]]\n" + body


def write(tmp_path: Path, text: str, name: str = "arm.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def raises(path: Path, *fragments: str):
    """Assert load_arm(path) raises one ConfigError line containing every fragment."""
    with pytest.raises(ConfigError) as e:
        load_arm(path)
    msg = str(e.value)
    assert "\n" not in msg
    for f in fragments:
        assert f in msg, (f, msg)
    return msg


# ------------------------------------------------------------------ shipped arms
@pytest.mark.parametrize("arm", models.available())
def test_every_shipped_arm_loads_with_consistent_servo_specs(arm):
    a = load_arm(arm)
    assert a.name == arm
    assert a.path == (models.arm_dir(arm) / "arm.toml").resolve()
    assert a.mjcf.is_file()
    m = mujoco.MjModel.from_xml_path(str(a.mjcf))
    specs = a.servo_specs()
    assert [s.joint for s in specs] == list(a.joint_names)
    assert len({s.id for s in specs}) == len(specs)
    for s, j in zip(specs, a.joints):
        model = servo_model(s.model)
        assert model.vendor == a.vendor
        jid = m.joint(s.joint).id
        assert int(m.jnt_type[jid]) in (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE))
        assert (s.calibration.lower, s.calibration.upper) == pytest.approx(tuple(m.jnt_range[jid]))
        assert s.calibration.ticks_per_turn == model.ticks_per_turn
        # both limits map to raw positions inside one encoder turn
        lo, hi = s.calibration.rad_to_ticks(s.calibration.lower), s.calibration.rad_to_ticks(s.calibration.upper)
        assert 0 <= min(lo, hi) and max(lo, hi) < model.ticks_per_turn
        # defaults from the datasheet: 80 % of no-load speed, reached in 0.2 s
        per_turn = 2 * math.pi if j.metres_per_turn is None else j.metres_per_turn
        assert j.max_velocity == pytest.approx(0.8 * model.no_load_speed * per_turn / (2 * math.pi))
        assert j.max_acceleration == pytest.approx(j.max_velocity / 0.2)
    lower, upper = (np.array([getattr(s.calibration, k) for s in specs]) for k in ("lower", "upper"))
    for key in (a.home, a.rest):
        q = a.keyframe(key)
        assert np.all(q >= lower) and np.all(q <= upper)
    assert np.linalg.norm(a.tool_axis) == pytest.approx(1.0)
    assert np.linalg.norm(a.approach) == pytest.approx(1.0)


def test_so101_config_facts():
    a = load_arm("so101")
    assert (a.vendor, a.protocol, a.baud, a.tip, a.ik_mode) == ("feetech", "sts", 1_000_000, "gripperframe", "axis")
    assert a.example_target == (0.2, 0.0, 0.15)
    assert [j.id for j in a.joints] == [1, 2, 3, 4, 5, 6]
    assert a.joint("wrist_roll").servo == "sts3215"
    assert a.max_velocity == pytest.approx(np.full(6, 0.8 * 45 * 2 * math.pi / 60))


def test_koch_servo_mix():
    a = load_arm("koch")
    assert [j.servo for j in a.joints] == ["xl430-w250"] * 2 + ["xl330-m288"] * 4
    assert (a.vendor, a.protocol) == ("dynamixel", "2.0")


def test_gantry_slide_joint_maps_ticks_to_metres():
    a = load_arm("gantry")
    lift = a.joint("lift")
    assert lift.is_slide and lift.metres_per_turn == 0.15
    assert "wrist" not in a.joint_names  # the ball joint is kinematic-only
    (spec,) = [s for s in a.servo_specs() if s.joint == "lift"]
    c = spec.calibration
    assert isinstance(c, SlideCalibration) and isinstance(c, JointCalibration)
    assert c.ticks_per_turn == 4096  # the servo's own resolution
    assert c.rad_to_ticks(0.15 * 100 / 4096) == 2148
    assert c.ticks_to_rad(2048 - 1000) == pytest.approx(-1000 * 0.15 / 4096)
    for q in np.linspace(c.lower, c.upper, 37):
        assert abs(c.ticks_to_rad(c.rad_to_ticks(q)) - q) <= 0.5 * 0.15 / 4096 + 1e-12
    assert lift.max_velocity == pytest.approx(0.8 * 45 / 60 * 0.15)  # [m/s]


def test_load_by_path_and_by_folder(tmp_path):
    p = write(tmp_path, arm_toml())
    assert load_arm(p).name == "test"
    assert load_arm(str(p)).name == "test"
    assert load_arm(tmp_path).path == p.resolve()


def test_relative_mjcf_is_relative_to_arm_toml(tmp_path):
    (tmp_path / "so101.xml").write_text(SO101_XML.read_text())
    p = write(tmp_path, arm_toml(mjcf=Path("so101.xml")))
    assert load_arm(p).mjcf == (tmp_path / "so101.xml").resolve()


def test_unknown_arm_lists_the_known_arms():
    with pytest.raises(ConfigError, match=r"unknown arm 'so100'; known arms: gantry, koch, planar2, so101"):
        load_arm("so100")


def test_missing_arm_file(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_arm(tmp_path / "nope.toml")


# ------------------------------------------------------------------ validation
def test_unknown_servo_model(tmp_path):
    p = write(tmp_path, arm_toml(joints=one_joint(servo="sts9999")))
    raises(p, str(p), "[[joint]] 'shoulder_pan'", "'servo'", "'sts9999'", "known: scs0009, sts3215")


def test_servo_of_the_other_vendor(tmp_path):
    p = write(tmp_path, arm_toml(joints=one_joint(servo="xl430-w250")))
    raises(p, str(p), "'servo'", "'xl430-w250' is a dynamixel servo", "vendor is 'feetech'")


def test_servo_of_the_other_feetech_protocol(tmp_path):
    p = write(tmp_path, arm_toml(joints=one_joint(servo="scs0009")))
    raises(p, "'scs0009' speaks protocol 'scs'", "protocol is 'sts'")


def test_duplicate_id(tmp_path):
    p = write(tmp_path, arm_toml(joints=one_joint() + one_joint(name="shoulder_lift", id=1)))
    raises(p, str(p), "[[joint]] 'shoulder_lift'", "'id'", "duplicate id 1", "'shoulder_pan'")


def test_duplicate_joint(tmp_path):
    p = write(tmp_path, arm_toml(joints=one_joint() + one_joint(id=2)))
    raises(p, str(p), "'shoulder_pan' is listed twice")


@pytest.mark.parametrize("bad", [253, -1, 1000])
def test_id_out_of_range(tmp_path, bad):
    p = write(tmp_path, arm_toml(joints=one_joint(id=bad)))
    raises(p, str(p), "'id'", f"{bad} is outside 0..252")


@pytest.mark.parametrize(
    "field, value, expected",
    [
        ("id", "1", "key 'id': expected an integer, got a string '1'"),
        ("id", 1.0, "key 'id': expected an integer, got a number 1.0"),
        ("zero_ticks", True, "key 'zero_ticks': expected an integer, got a boolean True"),
        ("servo", 3215, "key 'servo': expected a string, got an integer 3215"),
        ("max_velocity", "fast", "key 'max_velocity': expected a number, got a string 'fast'"),
        ("max_velocity", -1.0, "key 'max_velocity': expected a positive number, got -1.0"),
        ("lower", "low", "key 'lower': expected a number, got a string 'low'"),
    ],
)
def test_wrong_type(tmp_path, field, value, expected):
    p = write(tmp_path, arm_toml(joints=one_joint(**{field: value})))
    raises(p, str(p), "[[joint]] 'shoulder_pan'", expected)


def test_wrong_type_in_arm_table(tmp_path):
    p = write(tmp_path, arm_toml(arm_extra='tool_axis = [1, 0]\n'))
    raises(p, str(p), "[arm] key 'tool_axis': expected a list of 3 numbers, got [1, 0]")
    p = write(tmp_path, arm_toml(arm_extra='approach = [0, 0, 0]\n'))
    raises(p, "[arm] key 'approach': a direction must not be zero")
    text = arm_toml().replace("baud = 1000000", 'baud = "1M"')
    raises(write(tmp_path, text), str(tmp_path / "arm.toml"), "[arm] key 'baud': '1M' is not a feetech baud rate")
    text = arm_toml().replace("baud = 1000000", "baud = 123456")
    raises(write(tmp_path, text), "[arm] key 'baud': 123456 is not a feetech baud rate; one of 1000000")


def test_bad_choice_values(tmp_path):
    raises(write(tmp_path, arm_toml().replace('ik_mode = "axis"', 'ik_mode = "fast"')),
           "[arm] key 'ik_mode': expected one of 'position', 'axis', 'pose', got 'fast'")
    raises(write(tmp_path, arm_toml().replace('vendor = "feetech"', 'vendor = "robotis"')),
           "[arm] key 'vendor': expected one of 'feetech', 'dynamixel', got 'robotis'")
    raises(write(tmp_path, arm_toml().replace('protocol = "sts"', 'protocol = "2.0"')),
           "[arm] key 'protocol': expected one of 'sts', 'scs', got '2.0'")


def test_missing_key(tmp_path):
    p = write(tmp_path, arm_toml(joints=one_joint(zero_ticks=None)))
    raises(p, str(p), "[[joint]] 'shoulder_pan'", "missing key 'zero_ticks'")
    p = write(tmp_path, arm_toml().replace('tip = "gripperframe"\n', ""))
    raises(p, str(p), "[arm]", "missing key 'tip'")
    p = write(tmp_path, arm_toml(joints=""))
    raises(p, str(p), "at least one [[joint]]")
    p = write(tmp_path, '[[joint]]\nname = "x"\n')
    raises(p, str(p), "missing table [arm]")


def test_unknown_key_lists_the_allowed_keys(tmp_path):
    p = write(tmp_path, arm_toml(joints=one_joint(offset=3)))
    msg = raises(p, str(p), "[[joint]] 'shoulder_pan'", "unknown key 'offset'", "allowed keys: name, id, servo, direction")
    assert "metres_per_turn" in msg
    p = write(tmp_path, arm_toml(arm_extra="colour = 'red'\n"))
    raises(p, str(p), "[arm]", "unknown key 'colour'", "allowed keys: name, mjcf, tip")
    p = write(tmp_path, arm_toml() + "\n[servo]\nx = 1\n")
    raises(p, str(p), "unknown key 'servo'; allowed keys: arm, joint")


def test_joint_not_in_the_mjcf(tmp_path):
    p = write(tmp_path, arm_toml(joints=one_joint(name="elbow")))
    raises(p, str(p), "[[joint]] 'elbow'", "key 'name'", "no joint 'elbow' in so101.xml", "joints there: shoulder_pan, shoulder_lift")


@pytest.mark.parametrize("bad", [0, 2, -2])
def test_direction_not_plus_minus_one(tmp_path, bad):
    p = write(tmp_path, arm_toml(joints=one_joint(direction=bad)))
    raises(p, str(p), "[[joint]] 'shoulder_pan'", f"key 'direction': expected 1 or -1, got {bad}")


def test_zero_ticks_outside_the_encoder(tmp_path):
    p = write(tmp_path, arm_toml(joints=one_joint(zero_ticks=4096)))
    raises(p, "key 'zero_ticks': 4096 is outside 0..4095")


def test_range_crossing_the_encoder_wrap(tmp_path):
    p = write(tmp_path, arm_toml(joints=one_joint(zero_ticks=100)))
    raises(p, str(p), "[[joint]] 'shoulder_pan'", "limit -1.91986 maps to raw position", "crosses the encoder wrap")


def test_limits_beyond_the_model(tmp_path):
    p = write(tmp_path, arm_toml(joints=one_joint(lower=-2.5)))
    raises(p, str(p), "limits [-2.5, 1.91986] go beyond the range [-1.91986, 1.91986] of 'shoulder_pan' in so101.xml")
    p = write(tmp_path, arm_toml(joints=one_joint(lower=1.0, upper=0.5)))
    raises(p, "needs lower < upper, got lower = 1.0, upper = 0.5")


def test_narrower_limits_and_speeds_are_taken(tmp_path):
    p = write(tmp_path, arm_toml(joints=one_joint(lower=-1.0, upper=1.5, max_velocity=2.0)))
    j = load_arm(p).joint("shoulder_pan")
    assert (j.lower, j.upper, j.max_velocity, j.max_acceleration) == (-1.0, 1.5, 2.0, 10.0)


def test_mjcf_that_does_not_load_names_the_file(tmp_path):
    bad = tmp_path / "broken.xml"
    bad.write_text("<mujoco><worldbody><body><joint type='hinge'/></body>")
    p = write(tmp_path, arm_toml(mjcf=bad))
    raises(p, str(bad), "MuJoCo cannot load this MJCF")
    p = write(tmp_path, arm_toml(mjcf=tmp_path / "missing.xml"))
    raises(p, str(p), "[arm] key 'mjcf'", "missing.xml does not exist")


def test_tip_base_and_keyframes_must_exist(tmp_path):
    raises(write(tmp_path, arm_toml().replace('tip = "gripperframe"', 'tip = "hand"')),
           "[arm] key 'tip': no site or body 'hand' in so101.xml")
    raises(write(tmp_path, arm_toml(arm_extra='base = "table"\n')), "[arm] key 'base': no body 'table' in so101.xml")
    raises(write(tmp_path, arm_toml().replace('rest = "rest"', 'rest = "sleep"')),
           "[arm] key 'rest': no keyframe 'sleep' in so101.xml; keyframes: home, rest")


def test_invalid_toml(tmp_path):
    p = write(tmp_path, "[arm\nname = 1")
    raises(p, str(p), "not valid TOML")


def gantry_toml(lift: str) -> str:
    head = f"""
name = "g"
mjcf = "{GANTRY_XML.as_posix()}"
tip = "tip"
vendor = "feetech"
protocol = "sts"
baud = 1000000
home = "home"
rest = "rest"
"""
    return arm_toml(arm_lines=head, joints=lift)


def test_ball_joint_cannot_have_a_servo(tmp_path):
    p = write(tmp_path, gantry_toml(one_joint(name="wrist")))
    raises(p, str(p), "[[joint]] 'wrist'", "'wrist' is a ball joint in gantry.xml", "hinge or slide joints only")


def test_slide_needs_metres_per_turn_and_hinge_refuses_it(tmp_path):
    p = write(tmp_path, gantry_toml(one_joint(name="lift")))
    raises(p, str(p), "[[joint]] 'lift'", "missing key 'metres_per_turn'", "slide joint")
    p = write(tmp_path, gantry_toml(one_joint(name="yaw", metres_per_turn=0.1)))
    raises(p, "[[joint]] 'yaw' key 'metres_per_turn': 'yaw' is a hinge joint")
    p = write(tmp_path, gantry_toml(one_joint(name="lift", metres_per_turn=0)))
    raises(p, "key 'metres_per_turn': expected a positive number, got 0")


# ------------------------------------------------------------------ user calibration
USER = """
arm = "so101"

[calibration.shoulder_pan]
zero_ticks = 2000
direction = -1
lower = -1.0
upper = 1.2

[calibration.gripper]
zero_ticks = 1500

[settings]
port = "/dev/ttyACM0"
exit_policy = "torque-off"
rate_hz = 50
real_time_factor = 2.0
"""


def test_user_calibration_overrides_zero_direction_and_limits(tmp_path):
    p = write(tmp_path, USER, "so101.toml")
    user = load_user_config("so101", p)
    assert user.path == p and user.exists
    assert user.settings == Settings(port="/dev/ttyACM0", exit_policy=ExitPolicy.TORQUE_OFF, rate_hz=50.0, real_time_factor=2.0)
    arm = load_arm("so101")
    specs = {s.joint: s for s in arm.servo_specs(user.calibration)}
    pan = specs["shoulder_pan"].calibration
    assert (pan.zero_ticks, pan.direction, pan.lower, pan.upper) == (2000, -1, -1.0, 1.2)
    # q = direction * (ticks - zero) * 2 pi / 4096
    assert pan.ticks_to_rad(2000 - 512) == pytest.approx(math.pi / 4)
    grip = specs["gripper"].calibration
    assert (grip.zero_ticks, grip.direction, grip.lower, grip.upper) == (1500, 1, -0.174533, 1.74533)
    lift = specs["shoulder_lift"].calibration
    assert (lift.zero_ticks, lift.direction) == (2048, 1)


def test_user_config_lookup_order(tmp_path, monkeypatch):
    monkeypatch.delenv("ARMCTL_CONFIG", raising=False)
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.delenv("XDG_CONFIG_HOME", raising=False)
    assert user_config_path("koch") == tmp_path / "home" / ".config" / "armctl" / "koch.toml"
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "xdg"))
    assert user_config_path("koch") == tmp_path / "xdg" / "armctl" / "koch.toml"
    (tmp_path / "xdg" / "armctl").mkdir(parents=True)
    write(tmp_path / "xdg" / "armctl", USER, "so101.toml")
    assert load_user_config("so101").calibration["shoulder_pan"].zero_ticks == 2000
    env_file = write(tmp_path, USER.replace("2000", "2100"), "mine.toml")
    monkeypatch.setenv("ARMCTL_CONFIG", str(env_file))
    assert user_config_path("so101") == env_file
    assert load_user_config("so101").calibration["shoulder_pan"].zero_ticks == 2100


def test_missing_user_file_is_an_empty_config(tmp_path, monkeypatch):
    monkeypatch.delenv("ARMCTL_CONFIG", raising=False)
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path))
    user = load_user_config("so101")
    assert not user.exists and len(user.calibration) == 0 and user.settings == Settings()
    assert user.path == tmp_path / "armctl" / "so101.toml"


@pytest.mark.parametrize(
    "text, expected",
    [
        ('arm = "koch"\n', "key 'arm': this file is for arm 'koch', not 'so101'"),
        ("[calibration.shoulder_pan]\ndirection = 0\n", "[calibration.shoulder_pan] key 'direction': expected 1 or -1, got 0"),
        ("[calibration.shoulder_pan]\nzero_ticks = 'a'\n", "[calibration.shoulder_pan] key 'zero_ticks': expected an integer"),
        ("[calibration.shoulder_pan]\nlower = true\n", "[calibration.shoulder_pan] key 'lower': expected a number, got a boolean"),
        ("[calibration.shoulder_pan]\noffset = 3\n", "[calibration.shoulder_pan]: unknown key 'offset'; allowed keys: zero_ticks, direction, lower, upper"),
        ("[settings]\nexit_policy = 'drop'\n", "[settings] key 'exit_policy': expected one of 'hold', 'torque-off', 'rest', got 'drop'"),
        ("[settings]\nrate_hz = 0\n", "[settings] key 'rate_hz': expected a positive number, got 0"),
        ("[settings]\nbaud = 57600\n", "[settings]: unknown key 'baud'; allowed keys: port, exit_policy, rate_hz, real_time_factor"),
        ("[settings]\nspeed = 2.0\n", "[settings]: key 'speed' is now called 'real_time_factor': rename it"),
        ("colour = 1\n", "unknown key 'colour'; allowed keys: arm, calibration, settings"),
        ("[settings\n", "not valid TOML"),
    ],
)
def test_user_file_validation(tmp_path, text, expected):
    p = write(tmp_path, text, "so101.toml")
    with pytest.raises(ConfigError) as e:
        load_user_config("so101", p)
    assert str(p) in str(e.value) and expected in str(e.value)


def test_calibration_checked_against_the_arm(tmp_path):
    arm = load_arm("so101")
    p = write(tmp_path, "[calibration.elbow]\nzero_ticks = 1\n", "so101.toml")
    with pytest.raises(ConfigError, match=re.escape(f"{p}: joint 'elbow' is not a servo joint of 'so101'; joints: shoulder_pan")):
        arm.servo_specs(load_user_config("so101", p).calibration)
    p = write(tmp_path, "[calibration.shoulder_pan]\nlower = -3.0\n", "so101.toml")
    with pytest.raises(ConfigError, match=re.escape(f"{p}: [calibration.shoulder_pan] limits [-3.0, 1.91986] go beyond the model's range")):
        arm.servo_specs(load_user_config("so101", p).calibration)
    p = write(tmp_path, "[calibration.shoulder_pan]\nzero_ticks = 4000\n", "so101.toml")
    with pytest.raises(ConfigError, match=re.escape(f"{p}: [calibration.shoulder_pan]: limit 1.91986 maps to raw position 5252")):
        arm.servo_specs(load_user_config("so101", p).calibration)


def test_calibration_from_joint_calibration_records():
    """What drivers.calibration.from_lerobot returns (joint -> JointCalibration) is accepted as is."""
    arm = load_arm("so101")
    imported = {"elbow_flex": JointCalibration(zero_ticks=2047, direction=-1, lower=-1.5, upper=1.6)}
    cal = Calibration(imported)
    assert cal["elbow_flex"] == JointOverride(2047, -1, -1.5, 1.6)
    (spec,) = [s for s in arm.servo_specs(imported) if s.joint == "elbow_flex"]
    assert spec.calibration == JointCalibration(2047, -1, -1.5, 1.6)


def test_write_then_load_round_trip(tmp_path):
    target = tmp_path / "new" / "dir" / "so101.toml"
    cal = Calibration(
        {
            "shoulder_pan": JointOverride(zero_ticks=2050, direction=-1, lower=-1.2345678901234567, upper=1.5),
            "wrist_roll": JointOverride(zero_ticks=2000),
            "gripper": JointOverride(lower=0.0, upper=1e-05 + 1.0),
        }
    )
    assert write_calibration(target, "so101", cal) == target
    assert sorted(p.name for p in target.parent.iterdir()) == ["so101.toml"]  # no temporary left
    back = load_user_config("so101", target)
    assert dict(back.calibration.joints) == dict(cal.joints)
    assert back.calibration.source == target
    load_arm("so101").servo_specs(back.calibration)


def test_rewriting_calibration_keeps_settings(tmp_path):
    p = write(tmp_path, USER, "so101.toml")
    write_calibration(p, "so101", {"elbow_flex": JointOverride(direction=-1)})
    user = load_user_config("so101", p)
    assert dict(user.calibration.joints) == {"elbow_flex": JointOverride(direction=-1)}
    assert user.settings.port == "/dev/ttyACM0" and user.settings.exit_policy is ExitPolicy.TORQUE_OFF


def test_write_refuses_another_arms_file(tmp_path):
    p = write(tmp_path, 'arm = "koch"\n', "x.toml")
    with pytest.raises(ConfigError, match="for arm 'koch', not 'so101'"):
        write_calibration(p, "so101", {})
    assert p.read_text() == 'arm = "koch"\n'


def test_joint_names_needing_quotes_round_trip(tmp_path):
    p = write_user_config(tmp_path / "a.toml", "odd", {"joint 1.a": JointOverride(zero_ticks=5)}, Settings(real_time_factor=0.5))
    user = load_user_config("odd", p)
    assert user.calibration["joint 1.a"].zero_ticks == 5 and user.settings.real_time_factor == 0.5


def test_config_modules_keep_lerobot_out():
    for module in (config, userconfig):
        source = Path(module.__file__).read_text()
        assert "lerobot" not in source.lower().replace("from_lerobot", "")


def test_a_named_user_file_must_exist(tmp_path, monkeypatch):
    """--config / $ARMCTL_CONFIG naming no file is an error (a typo must not drop the calibration);
    the writer of the file (calibrate) may name a new one."""
    monkeypatch.delenv("ARMCTL_CONFIG", raising=False)
    gone = tmp_path / "gone.toml"
    with pytest.raises(ConfigError, match=re.escape(f"user config file {gone} (--config) does not exist")):
        load_user_config("so101", gone)
    monkeypatch.setenv("ARMCTL_CONFIG", str(gone))
    with pytest.raises(ConfigError, match=re.escape(f"user config file {gone} ($ARMCTL_CONFIG) does not exist")):
        load_user_config("so101")
    user = load_user_config("so101", missing_ok=True)
    assert user.path == gone and not user.exists and len(user.calibration) == 0
    assert write_calibration(gone, "so101", {"elbow_flex": JointOverride(direction=-1)}) == gone


def test_settings_rate_and_orientation_tolerance(tmp_path):
    p = write(tmp_path, "[settings]\nrate_hz = 200.0\norientation_tolerance_deg = 0.5\n", "so101.toml")
    s = load_user_config("so101", p).settings
    assert s.rate_hz == 200.0 and s.orientation_tolerance == pytest.approx(math.radians(0.5))
    # written back in degrees, as the user wrote it
    write_calibration(p, "so101", {})
    assert "orientation_tolerance_deg = 0.5" in p.read_text()
    assert load_user_config("so101", p).settings == s
    for text, expected in [
        ("[settings]\nrate_hz = 5\n", "[settings] key 'rate_hz': 5 Hz is outside 10..1000 Hz"),
        ("[settings]\nrate_hz = 2000.0\n", "[settings] key 'rate_hz': 2000 Hz is outside 10..1000 Hz"),
        ("[settings]\norientation_tolerance_deg = 0\n", "[settings] key 'orientation_tolerance_deg': expected a positive number"),
        ("[settings]\norientation_tolerance_deg = 190\n", "[settings] key 'orientation_tolerance_deg': 190 deg is more than 180 deg"),
    ]:
        p = write(tmp_path, text, "bad.toml")
        with pytest.raises(ConfigError, match=re.escape(f"{p}: {expected}")):
            load_user_config("so101", p)


@pytest.mark.parametrize("content", [b"\xff\xfe[\x00a\x00", "[arm]\nname = 's\xf6'\n".encode("latin-1")])
def test_a_file_that_is_not_utf8_is_named(tmp_path, content):
    for path, load in ((tmp_path / "arm.toml", load_arm), (tmp_path / "so101.toml", lambda p: load_user_config("so101", p))):
        path.write_bytes(content)
        with pytest.raises(ConfigError, match=re.escape(f"{path.resolve() if load is load_arm else path}: not a UTF-8 text file")):
            load(path)
