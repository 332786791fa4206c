"""``armctl grip open | close | WIDTH_MM``, as a user runs it, judged from the physics.

In the default simulation (each run starts at ``home``) and over ``armctl sim-bus`` for both arms
(so101: Feetech STS3215; koch: Dynamixel XL330 gripper). Widths are judged from the jaw angle the
physics reports (``BusHandle.q()``), through the jaws' geometry; a held object's width from the
object itself: a test-only peg (a cylinder on the fixed jaw, its axis along the gripper's hinge),
25 mm across, and the shipped scene's cube (``--scene cube``), gripped as a user would: moved to,
the jaws opened, down around it, closed. The bus tests run several commands each on the virtual
bus, so on a loaded machine a move may end in the bus time-out README's benchmarks report (exit 3).
"""

from __future__ import annotations

import json
import math
import re
import time
from pathlib import Path

import mujoco
import numpy as np
import pytest

from armctl.controller import gripper
from armctl.controller.config import load_arm
from armctl.models import arm_dir
from benchmarks.armctl_cli import TipFK, run_armctl
from armctl.sim.launch import start_bus

ARMS = ("so101", "koch")
PEG = 0.025  # [m] the test object's diameter
OPEN_AT_START = 1.0  # [rad] the jaw angle the peg scene starts at (wider than the peg on both arms)
# Width commands land within 1 mm: the jaw stops where the servo's P loop meets the joint's friction
# (STS3215: 0.052 N·m / 15.3 N·m/rad = 0.2 deg; XL330: 0.0092 / 1.2 = 0.45 deg), 0.3 mm at the
# jaws' 30-75 mm levers, plus the encoder's 0.09 deg steps.
WIDTH_TOLERANCE = 0.001
# The width is the gap at the grasp site's depth; a peg centred there on the fixed jaw touches a moving
# jaw at an angle a to the fixed one where that gap is r + r / cos a (peg_reading); the reading must
# match that within 0.5 mm (the rigid contact gives way < 0.1 mm, the encoder's 0.09 deg steps are
# 0.1 mm at the jaw), and the peg's diameter within that plus the V's share r (1/cos a - 1).
PEG_CLEARANCE = 0.0
PEG_TOLERANCE = 0.0005
# A rigid peg: MuJoCo's default contact (solref 0.02 s) gives way about 0.7 mm under a 10 N grip;
# a stiff one (on the peg's contact pair) keeps that near 0.1 mm, as printed plastic.
RIGID = 'solref="0.004 1" solimp="0.99 0.999 0.0005"'
HOLD_S = 4.0  # [s] longer than both servos' overload protection time (2 s)


def geometry(arm: str) -> gripper.JawGeometry:
    return gripper.jaw_geometry(load_arm(arm))


def gripper_q(bus) -> float:
    t = bus.truth()
    return float(t["q"][t["joints"].index("gripper")])


def jaw_angle(arm: str, q: float) -> float:
    """The angle [rad] between the two jaws' axes at gripper angle q."""
    cfg = load_arm(arm)
    m = mujoco.MjModel.from_xml_path(str(cfg.mjcf))
    d = mujoco.MjData(m)
    d.qpos[m.jnt_qposadr[m.joint(cfg.gripper.joint).id]] = q
    mujoco.mj_kinematics(m, d)
    z1, z2 = (d.geom_xmat[m.geom(name).id].reshape(3, 3)[:, 2] for name in (cfg.gripper.fixed_jaw, cfg.gripper.moving_jaw))
    return float(np.arccos(min(1.0, abs(np.dot(z1, z2)))))


def peg_reading(arm: str, q: float) -> float:
    """What the width at the grasp depth is when the jaw at q touches the peg of diameter PEG [m]."""
    return PEG_CLEARANCE + PEG / 2 * (1.0 + 1.0 / np.cos(jaw_angle(arm, q)))


def peg_scene(arm: str, folder: Path) -> Path:
    """A copy of the arm with a peg of diameter PEG on the fixed jaw, its centre at the grasp site's depth,
    the jaws open at home. The peg is part of the gripper (an object as held), so how the arm gives
    way under the grip cannot move it along the jaws; it collides with the moving jaw only."""
    cfg = load_arm(arm)
    g = cfg.gripper
    m = mujoco.MjModel.from_xml_path(str(cfg.mjcf))
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    fixed = m.geom(g.fixed_jaw).id
    body = int(m.geom_bodyid[fixed])
    c, z, half, r = d.geom_xpos[fixed], d.geom_xmat[fixed].reshape(3, 3)[:, 2], m.geom_size[fixed][1], m.geom_size[fixed][0]
    f0 = c - half * z
    site = d.site_xpos[m.site(g.grasp_site).id]
    p_f = f0 + float(np.dot(site - f0, z)) * z
    n = site - p_f
    n /= np.linalg.norm(n)  # from the fixed jaw towards the grasp site: where the moving jaw closes from
    centre_W = p_f + n * (r + PEG / 2 + PEG_CLEARANCE)
    axis_W = d.xaxis[m.joint(g.joint).id]
    R_WB = d.xmat[body].reshape(3, 3)
    centre_B = R_WB.T @ (centre_W - d.xpos[body])  # in the fixed jaw's body frame
    quat = np.zeros(4)
    mujoco.mju_quatZ2Vec(quat, R_WB.T @ axis_W)
    peg = (f'<geom name="test_peg" type="cylinder" size="{PEG / 2} 0.008" pos="{" ".join(map(str, centre_B))}" '
           f'quat="{" ".join(map(str, quat))}" mass="0.005" contype="0" conaffinity="0" rgba="0.2 0.4 0.9 1"/>')
    xml = cfg.mjcf.read_text(encoding="utf-8")
    anchor = re.search(rf'<geom name="{g.fixed_jaw}"[^>]*/>', xml)
    assert anchor, "the fixed jaw as the shipped models write it"
    xml = xml.replace(anchor.group(0), anchor.group(0) + "\n" + peg)
    xml = xml.replace("</contact>", f'  <pair geom1="test_peg" geom2="{g.moving_jaw}" condim="3" {RIGID}/>\n  </contact>')
    adr = m.jnt_qposadr[m.joint(g.joint).id]
    key = re.search(rf'<key name="{cfg.home}" qpos="([^"]*)" ctrl="([^"]*)"/>', xml)
    assert key, "the home keyframe as the shipped models write it"
    vals = key.group(1).split()
    vals[adr] = str(OPEN_AT_START)
    xml = xml.replace(key.group(0), f'<key name="{cfg.home}" qpos="{" ".join(vals)}" ctrl="{" ".join(vals)}"/>')
    (folder / "peg.xml").write_text(xml, encoding="utf-8")
    toml = (arm_dir(arm) / "arm.toml").read_text(encoding="utf-8").replace(f'mjcf = "{cfg.mjcf.name}"', 'mjcf = "peg.xml"')
    (folder / "arm.toml").write_text(toml, encoding="utf-8")
    return folder / "arm.toml"


@pytest.mark.parametrize("arm", ARMS)
def test_close_then_open_in_the_default_simulation(arm: str, tmp_path: Path) -> None:
    """``armctl grip close --json`` then ``armctl grip open --json`` (the default simulation): exit 0, closed on nothing, a gap of 0 mm or more."""
    cfg = tmp_path / "c.toml"
    r = run_armctl("grip", "close", "--arm", arm, "--json", config=cfg)
    assert r.returncode == 0, r.stderr
    closed, g = json.loads(r.stdout), geometry(arm)
    assert not closed["holding"] and 0.0 <= closed["width"] < g.width(g.closed) + gripper.HOLDING_MARGIN, closed  # never negative
    r = run_armctl("grip", "open", "--arm", arm, "--json", config=cfg)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["width"] == pytest.approx(g.widths[-1], abs=WIDTH_TOLERANCE)


@pytest.mark.parametrize("arm", ARMS)
def test_close_on_a_peg_reports_its_width_in_the_default_simulation(arm: str, tmp_path: Path) -> None:
    """``armctl grip close --arm ARM.toml`` with a 25 mm peg between the jaws: "holding an object about 25 mm wide"."""
    toml = peg_scene(arm, tmp_path)
    r = run_armctl("grip", "close", "--arm", str(toml), "--json", config=tmp_path / "c.toml")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["holding"] is True, out
    assert out["width"] == pytest.approx(peg_reading(arm, out["angle"]), abs=PEG_TOLERANCE), out
    assert out["width"] == pytest.approx(PEG, abs=PEG_TOLERANCE + peg_reading(arm, out["angle"]) - PEG), out
    assert out["result"] == f"holding an object about {out['width'] * 1000:.0f} mm wide"


@pytest.mark.parametrize("arm", ARMS)
def test_grip_over_the_bus_closes_opens_and_sets_widths(arm: str, tmp_path: Path) -> None:
    """On ``armctl sim-bus --arm ARM``: ``armctl grip close``, ``armctl grip 30``, ``armctl grip 15``,
    ``armctl grip open --port P``: exit 0, and the jaw angle in the physics gives each width asked."""
    g = geometry(arm)
    cfg = tmp_path / "c.toml"
    with start_bus(arm) as bus:
        r = run_armctl("grip", "close", "--arm", arm, "--port", bus.port, config=cfg)
        assert r.returncode == 0, r.stderr
        assert "closed on nothing" in r.stdout, r.stdout
        assert g.width(gripper_q(bus)) < g.width(g.closed) + gripper.HOLDING_MARGIN  # the koch's jaws stop 4.6 mm apart
        for mm in (30, 15):
            r = run_armctl("grip", str(mm), "--arm", arm, "--port", bus.port, config=cfg)
            assert r.returncode == 0, r.stderr
            assert g.width(gripper_q(bus)) == pytest.approx(mm / 1000, abs=WIDTH_TOLERANCE)
        r = run_armctl("grip", "open", "--arm", arm, "--port", bus.port, config=cfg)
        assert r.returncode == 0, r.stderr
        assert g.width(gripper_q(bus)) == pytest.approx(g.widths[-1], abs=WIDTH_TOLERANCE)
        assert not any(bus.truth()["errors"])


@pytest.mark.parametrize("arm", ARMS)
def test_grip_on_a_peg_over_the_bus_holds_without_overload(arm: str, tmp_path: Path) -> None:
    """On ``armctl sim-bus --arm ARM.toml`` with a 25 mm peg between the jaws: ``armctl grip close --port P``
    reports about 25 mm; the servo then holds it for longer than its overload time, with no error latched."""
    toml = peg_scene(arm, tmp_path)
    g = geometry(arm)
    with start_bus(str(toml), keyframe="home") as bus:
        r = run_armctl("grip", "close", "--arm", str(toml), "--port", bus.port, "--json", config=tmp_path / "c.toml")
        assert r.returncode == 0, r.stderr
        out = json.loads(r.stdout)
        assert out["holding"] is True, out
        # the Koch's XL330 grips in current-based position mode, as LeRobot runs it: Operating Mode(11) = 5
        assert out["current_limited"] is (arm == "koch")
        if arm == "koch":
            assert bus.registers("gripper")[11] == 5
        q = gripper_q(bus)
        held = g.width(q)
        assert held == pytest.approx(peg_reading(arm, q), abs=PEG_TOLERANCE)
        assert out["width"] == pytest.approx(held, abs=0.0005)
        time.sleep(HOLD_S)
        t = bus.truth()
        k = t["joints"].index("gripper")
        assert t["errors"][k] == [] and t["torque_enabled"][k], t
        assert g.width(float(t["q"][k])) == pytest.approx(held, abs=0.0005)  # still pressing on the peg
        effort = abs(t["effort"][k]) / load_stall(arm)
        assert 0.1 < effort <= gripper.MAX_GRIP_FRACTION  # gripping it, well below the overload threshold
        # the next command's handshake takes the gripper as it holds (torque on, in its grip mode)
        r = run_armctl("where", "--arm", str(toml), "--port", bus.port, config=tmp_path / "c.toml")
        assert r.returncode == 0, r.stderr
        assert g.width(gripper_q(bus)) == pytest.approx(held, abs=0.0005)


@pytest.mark.parametrize("arm", ARMS)
def test_a_plain_closing_goal_on_the_peg_latches_overload(arm: str, tmp_path: Path) -> None:
    """The control for the test above: the gripper's goal simply set to closed, with the peg between the jaws,
    stalls the servo and its overload protection latches within a few seconds (what ``grip`` avoids)."""
    from armctl.controller.arm import Arm

    (tmp_path / "empty.toml").touch()  # nothing calibrated: the nominal arm
    a = Arm.load(str(peg_scene(arm, tmp_path)), tmp_path / "empty.toml")
    with a.open_bus(None) as bus:
        bus.torque(True)
        k = list(bus.joint_names).index("gripper")
        goals = np.clip(bus.held_goals(), bus.lower, bus.upper)
        goals[k] = bus.lower[k]
        bus.write_goals(goals)
        deadline = time.monotonic() + HOLD_S
        while time.monotonic() < deadline and not bus.status()[k].errors:
            time.sleep(0.1)
        assert "overload" in bus.status()[k].errors


def load_stall(arm: str) -> float:
    from armctl.drivers.tables import servo_model

    cfg = load_arm(arm)
    return servo_model(cfg.joint(cfg.gripper.joint).servo).stall_torque


# ------------------------------------------------------------------ bad input
@pytest.fixture(scope="module")
def buses():
    with start_bus("so101") as so101, start_bus("koch") as koch:
        yield {"so101": so101, "koch": koch}


BAD = [
    ("so101", ["grip", "200"], ["gripper width must be within", "got 200 mm"]),
    ("so101", ["grip", "-5"], ["gripper width", "got -5 mm"]),
    ("koch", ["grip", "nan", "--arm", "koch"], ["gripper width must be within", "got nan mm"]),
    ("so101", ["grip", "wide"], ["open, close or a width in mm", "'wide'"]),
    ("so101", ["grip"], ["required", "open|close|WIDTH_MM"]),
    ("so101", ["grip", "close", "--force", "0"], ["--force", "got 0 N"]),
    ("koch", ["grip", "close", "--arm", "koch", "--force", "100"], ["--force must be within", "N for the koch's gripper", "got 100 N"]),
    ("so101", ["grip", "close", "--force", "nan"], ["--force", "nan"]),
    ("koch", ["grip", "open", "--arm", "planar2"], ["has no [gripper] table"]),
    ("so101", ["grip", "open", "--scene", "nope"], ["--scene", "unknown scene 'nope'", "cube"]),
    ("koch", ["grip", "open", "--arm", "koch", "--scene", "cube"], ["--scene is for the simulation",
                                                                   "armctl sim-bus --scene cube"]),
]


@pytest.mark.parametrize("arm,args,says", BAD, ids=[" ".join(c[1]) for c in BAD])
def test_bad_grip_input_is_refused_before_anything_moves(buses, arm: str, args: list[str], says: list[str],
                                                         tmp_path: Path) -> None:
    """``armctl grip 200 --port P`` and the like: one line on stderr, exit 2, no goal on the wire, torque off."""
    bus = buses[arm]
    mark = len(bus.goals())
    r = run_armctl(*args, "--port", bus.port, config=tmp_path / "none.toml")
    lines = r.stderr.splitlines()
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert len(lines) == 1 and lines[0].startswith("armctl"), lines
    for word in says:
        assert word in lines[0], (word, lines[0])
    assert bus.goals(mark) == []
    assert not any(bus.truth()["torque_enabled"])


@pytest.mark.parametrize("change,says", [
    ('fixed_jaw = "nope"', "key 'fixed_jaw': no geom 'nope'"),
    ('moving_jaw = "base_plate"', "key 'moving_jaw': geom 'base_plate' in so101.xml is not a capsule"),
    ('moving_jaw = "fixed_jaw"', "must be on the body 'gripper' turns"),
    ('joint = "gripper_x"', "key 'joint': 'gripper_x' is not a servo joint"),
    ('grasp_site = "nowhere"', "key 'grasp_site': no site 'nowhere'"),
    ('force = 3', "unknown key 'force'"),
])
def test_a_bad_gripper_table_names_file_and_key(change: str, says: str, tmp_path: Path) -> None:
    """A wrong ``[gripper]`` in arm.toml: a ConfigError naming the file, the table and the key."""
    from armctl.models.errors import ConfigError

    src = arm_dir("so101")
    key = change.split(" = ")[0]
    lines = [ln for ln in (src / "arm.toml").read_text(encoding="utf-8").splitlines() if not ln.startswith(f"{key} = ")]
    at = lines.index("[gripper]")
    lines.insert(at + 1, change)
    (tmp_path / "arm.toml").write_text("\n".join(lines) + "\n", encoding="utf-8")
    (tmp_path / "so101.xml").write_text((src / "so101.xml").read_text(encoding="utf-8"), encoding="utf-8")
    with pytest.raises(ConfigError) as e:
        load_arm(tmp_path / "arm.toml")
    assert str(tmp_path / "arm.toml") in str(e.value) and "[gripper]" in str(e.value) and says in str(e.value), str(e.value)


# ------------------------------------------------------------------ the cube scene
def scene_model(arm: str) -> mujoco.MjModel:
    from armctl.models import scene_path
    from armctl.sim.mjcf import load_model

    return load_model(load_arm(arm).mjcf, scene_path("cube"))


def opening(s: float) -> float:
    """How wide [m] the jaws open to come down around a cube of side s: its diagonal and 5 mm each side
    (the jaws' closing line meets the cube's faces at whatever angle IK's wrist roll gives)."""
    return s * math.sqrt(2.0) + 0.010


def grasp_offset(arm: str, q: np.ndarray) -> tuple[np.ndarray, float, float]:
    """At the arm's pose q (arm.toml's joint order): where the cube's centre must be relative to the tip
    site for it to sit midway between the jaws opened to ``opening``, shape (3,) [m, world]; how far the
    fixed jaw reaches below the site [m]; and the angle between the jaws [rad]."""
    cfg = load_arm(arm)
    m = mujoco.MjModel.from_xml_path(str(cfg.mjcf))
    d = mujoco.MjData(m)
    for name, v in zip(cfg.joint_names, q):
        d.qpos[m.jnt_qposadr[m.joint(name).id]] = v
    mujoco.mj_kinematics(m, d)
    g = cfg.gripper
    fixed = m.geom(g.fixed_jaw).id
    c, z, half, r = d.geom_xpos[fixed], d.geom_xmat[fixed].reshape(3, 3)[:, 2], m.geom_size[fixed][1], m.geom_size[fixed][0]
    site = d.site_xpos[m.site(g.grasp_site).id]
    p_f = c + float(np.dot(site - c, z)) * z
    n = site - p_f
    across = float(np.linalg.norm(n))
    n /= across
    s = float(scene_model(arm).geom("scene/cube").size[0]) * 2
    below = max(float(np.dot(c + half * z - site, [0, 0, -1])), float(np.dot(c - half * z - site, [0, 0, -1]))) + r
    return n * (r + opening(s) / 2 - across), below, jaw_angle(arm, float(q[cfg.joint_names.index(g.joint)]))


# One arm in the suite (18 s a run): the Koch's grip over the bus is the peg and width tests' (CI's budget)
@pytest.mark.parametrize("arm", ["so101"])
def test_closing_on_the_scenes_cube_over_the_bus_reports_its_width(arm: str, tmp_path: Path) -> None:
    """On ``armctl sim-bus --arm ARM --scene cube``: ``armctl move X Y Z --axis 0 0 -1`` above the cube,
    ``armctl grip 45``, down with ``--linear`` around it, ``armctl grip close --json``: "holding an object
    about 25 mm wide", the cube (physics) between the jaws and held there still for twice the overload time."""
    cfg = tmp_path / "c.toml"
    s = float(scene_model(arm).geom("scene/cube").size[0]) * 2
    with start_bus(arm, extra_args=["--scene", "cube"]) as bus:
        cube0 = np.array(bus.request("bodies")["bodies"]["scene/cube"]["pos"])

        def move(p: np.ndarray, *extra: str) -> None:
            r = run_armctl("move", *(f"{v:.4f}" for v in p), "--axis", "0", "0", "-1", "--arm", arm, "--port", bus.port,
                           *extra, config=cfg)
            assert r.returncode == 0, r.stderr

        move(cube0 + [0, 0, 0.06])
        offset, below, _ = grasp_offset(arm, bus.q())
        grasp = cube0 - offset
        grasp[2] = max(cube0[2], below + 0.003)  # the jaws' tips clear of the table
        move(grasp + [0, 0, 0.05])
        r = run_armctl("grip", f"{opening(s) * 1000:.1f}", "--arm", arm, "--port", bus.port, config=cfg)
        assert r.returncode == 0, r.stderr
        move(grasp, "--linear")
        cube1 = np.array(bus.request("bodies")["bodies"]["scene/cube"]["pos"])
        # around it, not on it: a jaw landing on the cube shoves it aside by half its side or more; brushing
        # it on the way down moves it a few millimetres at most
        assert np.linalg.norm(cube1 - cube0) < s / 4, "the jaws came down on the cube, not around it"

        r = run_armctl("grip", "close", "--arm", arm, "--port", bus.port, "--json", config=cfg)
        assert r.returncode == 0, r.stderr
        out = json.loads(r.stdout)
        assert out["holding"] is True and out["result"].startswith("holding an object about"), out
        # A box's flat faces are gripped where the V between the jaws is narrowest over its height: the
        # reading at the grasp depth may exceed its width by the V's opening over the cube's part above
        # that depth; 1 mm more for the contacts giving way.
        _, _, a = grasp_offset(arm, bus.q())
        above = cube0[2] + s / 2 - grasp[2]
        assert s - 0.001 <= out["width"] <= s + above * np.tan(a) + 0.001, (out, s, above, a)
        # the cube is between the jaws: the grasp site (the tip, from the physics) within its footprint
        cube2 = np.array(bus.request("bodies")["bodies"]["scene/cube"]["pos"])
        tip = TipFK(arm)(bus.q())
        assert np.linalg.norm((cube2 - tip)[:2]) < s / 2, (cube2, tip)
        time.sleep(HOLD_S)
        t = bus.truth()
        k = t["joints"].index("gripper")
        assert t["errors"][k] == [] and t["torque_enabled"][k], t
        cube3 = np.array(bus.request("bodies")["bodies"]["scene/cube"]["pos"])
        # still held: it settles no more than the contacts give way (about 0.5 mm at each jaw, scene file)
        assert np.linalg.norm(cube3 - cube2) < 0.001, "the held cube moved"


def test_scene_in_the_default_simulation(tmp_path: Path) -> None:
    """``armctl where --scene cube`` and ``armctl grip close --scene cube``: the simulation with the cube runs (exit 0);
    the cube's world is the arm's with the scene's bodies added under ``scene/``."""
    for args in (["where", "--scene", "cube"], ["grip", "close", "--scene", "cube", "--arm", "koch"]):
        r = run_armctl(*args, config=tmp_path / "c.toml")
        assert r.returncode == 0, r.stderr
    m = scene_model("so101")
    arm = mujoco.MjModel.from_xml_path(str(load_arm("so101").mjcf))
    assert m.nq == arm.nq + 7 and m.body("scene/cube").id > 0 and m.nkey == arm.nkey
