"""Bad input to ``armctl``: one clear line on stderr, the right exit code, and nothing on the wire.

Every case runs ``armctl`` in its own process with ``--port`` on a virtual bus
(``armctl sim-bus``), and the bus's goal log must not grow: a bad target,
option, arm.toml, calibration or MJCF is refused before a single goal packet
(torque on writes one, goal = present) goes out. Exit codes: 2 for usage and
configuration errors, 1 for a target out of reach.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path

import pytest

from benchmarks.armctl_cli import run_armctl
from armctl.controller.config import load_arm
from armctl.sim.launch import BusHandle, start_bus

SO101 = load_arm("so101")


@pytest.fixture(scope="module")
def buses() -> Iterator[dict[str, BusHandle]]:
    with start_bus("so101") as so101, start_bus("koch") as koch:
        yield {"so101": so101, "koch": koch}


def refused(buses: dict[str, BusHandle], arm: str, args: list[str], config: Path, *, code: int, says: list[str]) -> str:
    bus = buses[arm]
    mark = len(bus.goals())
    r = run_armctl(*args, "--port", bus.port, config=config)
    lines = r.stderr.splitlines()
    assert r.returncode == code, (r.returncode, r.stdout, r.stderr)
    assert len(lines) == 1 and lines[0].startswith("armctl"), f"expected one line on stderr, got {lines!r}"
    for word in says:
        assert word in lines[0], (word, lines[0])
    assert bus.goals(mark) == [], "goal packets went out for a refused command"
    assert not any(bus.truth()["torque_enabled"])
    return lines[0]


# ------------------------------------------------------------------ targets and options
TARGETS = [
    ("so101", ["move", "nan", "0", "0.1"], 2, ["target", "finite", "nan"]),
    ("so101", ["move", "0.2", "inf", "0.1"], 2, ["target", "finite", "inf"]),
    ("koch", ["move", "0.1", "0", "inf", "--arm", "koch"], 2, ["target", "finite", "inf"]),
    ("so101", ["move", "0.2", "0.1"], 2, ["required", "Z"]),
    ("so101", ["move", "0.2", "0", "0.1", "0.3"], 2, ["unrecognized", "0.3"]),
    ("so101", ["move", "0.2", "0", "x"], 2, ["invalid float value", "'x'"]),
    ("so101", ["move", "0.2", "0", "0.15", "--rpy", "nan", "0", "0"], 2, ["--rpy", "finite"]),
    ("so101", ["move", "0.2", "0", "0.15", "--quat", "1", "0", "0"], 2, ["--quat"]),
    ("so101", ["move", "0.2", "0", "0.15", "--quat", "0", "0", "0", "0"], 2, ["--quat", "zero"]),
    ("koch", ["move", "0.1", "0", "0.1", "--arm", "koch", "--axis", "0", "0", "0"], 2, ["--axis", "zero"]),
    ("so101", ["move", "0.2", "0", "0.15", "--rpy", "0", "0", "0", "--axis", "0", "0", "1"], 2, ["not allowed"]),
    ("so101", ["move", "0.2", "0", "0.15", "--speed", "0"], 2, ["--speed"]),
    ("so101", ["move", "0.2", "0", "0.15", "--speed", "nan"], 2, ["--speed", "nan"]),
    ("so101", ["move", "0.2", "0", "0.15", "--rate", "0"], 2, ["--rate"]),
    ("koch", ["move", "0.1", "0", "0.1", "--arm", "koch", "--rate", "nan"], 2, ["--rate", "nan"]),
    ("so101", ["move", "0.2", "0", "0.15", "--tolerance", "nan"], 2, ["--tolerance", "nan"]),
    ("so101", ["move", "0.2", "0", "0.15", "--tolerance", "-1"], 2, ["--tolerance"]),
    ("so101", ["home", "--speed", "0"], 2, ["--speed"]),
    ("koch", ["rest", "--arm", "koch", "--rate", "-5"], 2, ["--rate"]),
    # the control rate is bounded: 10..1000 Hz for every command that takes it
    ("so101", ["move", "0.2", "0", "0.15", "--rate", "5"], 2, ["--rate", "10..1000 Hz", "got 5 Hz"]),
    ("so101", ["move", "0.2", "0", "0.15", "--rate", "1e9"], 2, ["--rate", "10..1000 Hz", "1e+09"]),
    ("koch", ["move", "0.1", "0", "0.1", "--arm", "koch", "--rate", "9.9"], 2, ["--rate", "9.9"]),
    ("so101", ["home", "--rate", "5"], 2, ["--rate", "10..1000 Hz"]),
    ("koch", ["rest", "--arm", "koch", "--rate", "1001"], 2, ["--rate", "1001"]),
    # a negative first coordinate is a number, not an option
    ("so101", ["move", "-inf", "0", "0.1"], 2, ["target", "finite", "-inf"]),
    ("so101", ["move", "-nan", "0", "0.1"], 2, ["target", "finite", "nan"]),
    ("so101", ["move", "-1e308", "0", "0.1"], 1, ["out of reach", "closest reachable"]),
    # the gantry's ball joint "wrist" has no servo: named in arm.toml's terms, before the bus opens
    ("so101", ["move", "0.2", "0.05", "0.15", "--arm", "gantry"], 2, ["arm.toml", "'wrist'", "ball joint", "[[joint]]"]),
    ("so101", ["--arm", "gantry", "move", "0.2", "0.05", "0.15"], 2, ["arm.toml", "'wrist'", "[[joint]]"]),
    ("so101", ["reboot", "300"], 2, ["servo id 300"]),
    ("koch", ["reboot", "9", "--arm", "koch"], 2, ["servo id 9", "not configured"]),
    # out of reach: exit 1, with how far the closest reachable point is
    ("so101", ["move", "5", "0", "0.1"], 1, ["out of reach", "closest reachable"]),
    ("so101", ["move", "0.2", "0", "-0.3"], 1, ["out of reach"]),
    ("koch", ["move", "0", "0", "2", "--arm", "koch"], 1, ["out of reach", "closest reachable"]),
]


@pytest.mark.parametrize("arm,args,code,says", TARGETS, ids=[" ".join(c[1]) for c in TARGETS])
def test_bad_target_or_option(buses, arm: str, args: list[str], code: int, says: list[str], tmp_path: Path) -> None:
    refused(buses, arm, args, tmp_path / "none.toml", code=code, says=says)


# ------------------------------------------------------------------ arm.toml
def arm_toml(tmp_path: Path, edit) -> Path:
    """A copy of the SO-101's arm.toml (MJCF by absolute path) changed by ``edit(text) -> text``."""
    text = SO101.path.read_text().replace('mjcf = "so101.xml"', f'mjcf = "{SO101.mjcf.as_posix()}"')
    changed = edit(text)
    assert changed != text, "the edit did not apply"
    path = tmp_path / "arm.toml"
    path.write_text(changed)
    return path


def _joint(name: str, old: str, new: str):
    """Replace ``old`` by ``new`` in the [[joint]] table of ``name`` only."""

    def edit(text: str) -> str:
        head, sep, tail = text.partition(f'name = "{name}"')
        return head + sep + tail.replace(old, new, 1)

    return edit


ARM_CASES = {
    "not TOML": (lambda t: "this is [not toml", ["not valid TOML"]),
    "missing [arm]": (lambda t: t[t.index("[[joint]]"):], ["missing table [arm]"]),
    "missing key tip": (lambda t: t.replace('tip = "gripperframe"\n', ""), ["missing key 'tip'"]),
    "missing key id": (_joint("wrist_flex", "id = 4\n", ""), ["'wrist_flex'", "missing key 'id'"]),
    "no joints": (lambda t: t[: t.index("[[joint]]")], ["[[joint]]"]),
    "unknown key": (lambda t: t.replace("[arm]\n", "[arm]\ncolour = 'red'\n"), ["unknown key 'colour'"]),
    "baud is a string": (lambda t: t.replace("baud = 1000000", 'baud = "fast"'), ["'baud'", "'fast'"]),
    "id out of range": (_joint("elbow_flex", "id = 3", "id = 300"), ["'elbow_flex'", "'id'", "300", "0..252"]),
    "negative id": (_joint("elbow_flex", "id = 3", "id = -1"), ["'id'", "-1"]),
    "id is a float": (_joint("elbow_flex", "id = 3", "id = 3.0"), ["'id'", "expected an integer"]),
    "duplicate id": (_joint("elbow_flex", "id = 3", "id = 2"), ["duplicate id 2", "'shoulder_lift'"]),
    "duplicate joint": (lambda t: t.replace('name = "elbow_flex"', 'name = "shoulder_lift"'), ["listed twice"]),
    "zero_ticks a float": (_joint("gripper", "zero_ticks = 2048", "zero_ticks = 2048.5"), ["'zero_ticks'", "2048.5"]),
    "zero_ticks beyond a turn": (_joint("gripper", "zero_ticks = 2048", "zero_ticks = 4096"), ["'zero_ticks'", "4096"]),
    "direction 2": (_joint("gripper", "direction = 1", "direction = 2"), ["'direction'", "got 2"]),
    "unknown servo": (_joint("gripper", 'servo = "sts3215"', 'servo = "sts9999"'), ["unknown servo model 'sts9999'"]),
    "servo of another vendor": (_joint("gripper", 'servo = "sts3215"', 'servo = "xl430-w250"'), ["dynamixel servo"]),
    "no such MJCF joint": (lambda t: t.replace('name = "gripper"', 'name = "claw"'), ["no joint 'claw'"]),
    "lower above upper": (
        _joint("gripper", "zero_ticks = 2048\n", "zero_ticks = 2048\nlower = 1.0\nupper = -1.0\n"), ["lower < upper"]),
    "limit not finite": (_joint("gripper", "zero_ticks = 2048\n", "zero_ticks = 2048\nlower = nan\n"), ["'lower'", "finite"]),
    "tool axis of two numbers": (
        lambda t: t.replace("tool_axis = [1.0, 0.0, 0.0]", "tool_axis = [1.0, 0.0]"), ["'tool_axis'", "3 numbers"]),
    "MJCF lacks the tip": (
        lambda t: t.replace('tip = "gripperframe"', 'tip = "no_such_site"'), ["'tip'", "no site or body 'no_such_site'"]),
    "no such keyframe": (lambda t: t.replace('home = "home"', 'home = "dance"'), ["no keyframe 'dance'"]),
    "MJCF missing": (lambda t: t.replace(SO101.mjcf.as_posix(), "missing-arm.xml"), ["missing-arm.xml", "does not exist"]),
}


@pytest.mark.parametrize("case", list(ARM_CASES))
def test_malformed_arm_toml(buses, case: str, tmp_path: Path) -> None:
    edit, says = ARM_CASES[case]
    path = arm_toml(tmp_path, edit)
    line = refused(buses, "so101", ["move", "0.2", "0", "0.15", "--arm", str(path)], tmp_path / "none.toml",
                   code=2, says=says)
    assert str(path) in line  # the file is named


@pytest.mark.parametrize(
    "content,says",
    [
        (b"\xff\xfe[\x00a\x00r\x00m\x00]\x00", ["not a UTF-8 text file", "byte 0xff"]),  # UTF-16
        ("[arm]\nname = \"s\xf6\"\n".encode("latin-1"), ["not a UTF-8 text file", "byte 0xf6"]),
        (bytes(range(256)) * 4, ["not"]),  # binary: not UTF-8 (or not TOML)
        (b"\x7fELF\x02\x01\x01\x00" + bytes(64), ["not valid TOML"]),  # binary that is valid UTF-8
    ],
    ids=["UTF-16", "latin-1", "binary", "ELF header"],
)
def test_binary_or_non_utf8_arm_toml_names_its_file(buses, content: bytes, says: list[str], tmp_path: Path) -> None:
    """``armctl move 0.2 0 0.15 --arm /tmp/x/arm.toml`` on a file that is not UTF-8 text: one line naming it."""
    path = tmp_path / "x" / "arm.toml"
    path.parent.mkdir()
    path.write_bytes(content)
    line = refused(buses, "so101", ["move", "0.2", "0", "0.15", "--arm", str(path)], tmp_path / "none.toml",
                   code=2, says=says)
    assert str(path) in line


def test_non_utf8_user_config_names_its_file(buses, tmp_path: Path) -> None:
    """``armctl move 0.2 0 0.15 --config so101.toml`` on a latin-1 file: one line naming it."""
    path = tmp_path / "so101.toml"
    path.write_bytes('[settings]\nport = "/dev/ttyACM\xf6"\n'.encode("latin-1"))
    line = refused(buses, "so101", ["move", "0.2", "0", "0.15", "--config", str(path)], tmp_path / "none.toml",
                   code=2, says=["not a UTF-8 text file"])
    assert str(path) in line


def test_huge_coordinates_are_out_of_reach_in_one_short_line(buses, tmp_path: Path) -> None:
    """``armctl move 1e308 0 0``: out of reach (exit 1), no 300-digit number, no "inf mm"."""
    for xyz in (["1e308", "0", "0"], ["1e308", "1e308", "1e308"], ["0", "-1.7e308", "1e300"]):
        line = refused(buses, "so101", ["move", *xyz], tmp_path / "none.toml", code=1, says=["out of reach"])
        assert "inf" not in line and "nan" not in line, line
        assert not re.search(r"\d{12}", line), line
        assert len(line) < 300, line


@pytest.mark.parametrize(
    "xml,says",
    [
        ("<mujoco><worldbody><body></mujoco>", ["broken.xml", "MuJoCo cannot load this MJCF"]),
        ("not xml at all", ["broken.xml", "MuJoCo cannot load this MJCF"]),
        ("<mujoco><worldbody/></mujoco>", ["no site or body 'gripperframe'"]),  # loads, but has no tip
    ],
    ids=["unclosed element", "not XML", "an empty world"],
)
def test_mjcf_that_does_not_load_or_lacks_the_tip(buses, xml: str, says: list[str], tmp_path: Path) -> None:
    (tmp_path / "broken.xml").write_text(xml)
    path = arm_toml(tmp_path, lambda t: t.replace(SO101.mjcf.as_posix(), (tmp_path / "broken.xml").as_posix()))
    refused(buses, "so101", ["move", "0.2", "0", "0.15", "--arm", str(path)], tmp_path / "none.toml", code=2, says=says)


# ------------------------------------------------------------------ the user's calibration
CALIBRATIONS = {
    "not TOML": ("arm = so101", ["not valid TOML"]),
    "another arm's file": ('arm = "koch"\n', ["for arm 'koch'"]),
    "unknown joint": ("[calibration.elbow]\nzero_ticks = 2000\n", ["joint 'elbow'"]),
    "unknown key": ("[calibration.elbow_flex]\nzero = 2000\n", ["unknown key 'zero'"]),
    "zero_ticks a string": ('[calibration.elbow_flex]\nzero_ticks = "2000"\n', ["'zero_ticks'", "a string"]),
    "zero_ticks beyond a turn": ("[calibration.elbow_flex]\nzero_ticks = 5000\n", ["'zero_ticks'", "5000", "0..4095"]),
    "negative zero_ticks": ("[calibration.elbow_flex]\nzero_ticks = -3\n", ["'zero_ticks'", "-3"]),
    "direction 0": ("[calibration.elbow_flex]\ndirection = 0\n", ["'direction'", "got 0"]),
    "duplicate joint table": (
        "[calibration.elbow_flex]\nzero_ticks = 2000\n[calibration.elbow_flex]\nzero_ticks = 2001\n", ["twice"]),
    "duplicate key": ("[calibration.elbow_flex]\nzero_ticks = 2000\nzero_ticks = 2001\n", ["not valid TOML"]),
    "joint is a number": ("[calibration]\nelbow_flex = 5\n", ["[calibration.elbow_flex]", "expected a table"]),
    "lower above upper": ("[calibration.elbow_flex]\nlower = 1.0\nupper = 0.5\n", ["lower < upper"]),
    "limit beyond the model": ("[calibration.elbow_flex]\nlower = -3.0\n", ["beyond the model's range"]),
    "limit not finite": ("[calibration.elbow_flex]\nupper = inf\n", ["'upper'", "finite"]),
    "range across the encoder wrap": ("[calibration.elbow_flex]\nzero_ticks = 10\n", ["encoder wrap"]),
    "unknown exit policy": ('[settings]\nexit_policy = "explode"\n', ["'exit_policy'", "'explode'"]),
    "rate too low": ("[settings]\nrate_hz = 5.0\n", ["'rate_hz'", "10..1000 Hz"]),
    "rate too high": ("[settings]\nrate_hz = 1e9\n", ["'rate_hz'", "10..1000 Hz"]),
    "orientation tolerance zero": ("[settings]\norientation_tolerance_deg = 0\n", ["'orientation_tolerance_deg'"]),
    "orientation tolerance past 180": ("[settings]\norientation_tolerance_deg = 200\n", ["'orientation_tolerance_deg'", "180"]),
}


@pytest.mark.parametrize("case", list(CALIBRATIONS))
def test_malformed_calibration(buses, case: str, tmp_path: Path) -> None:
    text, says = CALIBRATIONS[case]
    path = tmp_path / "so101.toml"
    path.write_text(text)
    line = refused(buses, "so101", ["move", "0.2", "0", "0.15"], path, code=2, says=says)
    assert str(path) in line  # the file is named
