"""models/armtoml.py: the one arm.toml reader, which the controller validates on and the simulation uses as is.

A file that cannot be read, is binary, is not UTF-8 or is not TOML is one error naming the file, from
``armctl move`` (the controller) and ``armctl sim-bus`` (the simulation) alike.
"""

from __future__ import annotations

import re

import pytest

from benchmarks.armctl_cli import run_armctl
from armctl import models
from armctl.controller.config import load_arm
from armctl.models.errors import ConfigError
from armctl.models import armtoml
from armctl.sim.bus import load_arm as sim_load_arm

BROKEN = {
    "binary": (b"\x00\x01\x02arm", "not valid TOML"),
    "latin-1": ("[arm]\nname = 's\xf6'\n".encode("latin-1"), "not a UTF-8 text file (byte 0xf6 at offset 15)"),
    "not TOML": (b"[arm\nname = 1\n", "not valid TOML"),
}


def test_a_shipped_arm_is_found_by_name_folder_or_path():
    path = models.arm_dir("koch") / "arm.toml"
    assert armtoml.locate("koch") == armtoml.locate(path.parent) == armtoml.locate(path) == path
    data = armtoml.read(path)
    assert data["arm"]["name"] == "koch" and [j["name"] for j in data["joint"]][0] == "shoulder_pan"


def test_an_unknown_arm_or_a_missing_file_is_named(tmp_path):
    with pytest.raises(KeyError, match="unknown arm 'so100'; known arms: gantry, koch, planar2, so101"):
        armtoml.locate("so100")
    with pytest.raises(FileNotFoundError, match=re.escape(f"arm file {tmp_path / 'arm.toml'} does not exist")):
        armtoml.locate(tmp_path / "arm.toml")
    with pytest.raises(armtoml.TomlFileError, match=re.escape(f"cannot read {tmp_path / 'gone.toml'}: No such file")):
        armtoml.read(tmp_path / "gone.toml")


@pytest.mark.parametrize("kind", sorted(BROKEN))
def test_a_broken_file_is_one_error_naming_it(tmp_path, kind):
    content, message = BROKEN[kind]
    path = tmp_path / "arm.toml"
    path.write_bytes(content)
    for read, error in ((armtoml.read, armtoml.TomlFileError), (load_arm, ConfigError), (sim_load_arm, ValueError)):
        with pytest.raises(error) as e:
            read(path)
        assert "\n" not in str(e.value) and f"{path.resolve() if read is load_arm else path}: {message}" in str(e.value)


@pytest.mark.parametrize("kind", sorted(BROKEN))
def test_armctl_sim_bus_names_a_broken_arm_file(tmp_path, kind):
    """``armctl sim-bus --arm broken/arm.toml``: one line naming the file and what is wrong, exit 2."""
    content, message = BROKEN[kind]
    path = tmp_path / "arm.toml"
    path.write_bytes(content)
    r = run_armctl("sim-bus", "--arm", str(path), config=tmp_path / "none.toml", timeout=60)
    assert r.returncode == 2 and r.stdout == ""
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith(f"armctl sim-bus: {path}: {message}"), r.stderr


def test_the_simulation_reads_zero_ticks_as_whole_ticks(tmp_path):
    """A joint without zero_ticks gets the middle of the turn as a whole number of ticks, as a servo counts."""
    text = (models.arm_dir("so101") / "arm.toml").read_text()
    text = text.replace('mjcf = "so101.xml"', f'mjcf = "{(models.arm_dir("so101") / "so101.xml").as_posix()}"')
    text = re.sub(r"(?m)^zero_ticks = .*\n", "", text)
    path = tmp_path / "arm.toml"
    path.write_text(text)
    zeros = [j.zero_ticks for j in sim_load_arm(path).joints]
    assert zeros == [2048] * 6 and all(type(z) is int for z in zeros)
