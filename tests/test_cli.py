"""``armctl`` in simulation (no port): the README's run, input errors, IK, plots; calibration logic.

Subprocess tests run the ``armctl`` console script from outside the checkout as a user
would; the calibration procedure is also checked in-process against a fake
servo reader (raw ticks made from known joint angles).
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from armctl.sim.launch import start_bus
from benchmarks.armctl_cli import run_armctl
from armctl.controller import calibrate
from armctl.controller.config import load_arm
from armctl.controller.userconfig import load_user_config, write_calibration


def one_line(text: str) -> str:
    lines = [ln for ln in text.splitlines() if ln.strip()]
    assert len(lines) == 1, f"expected one line, got {lines!r}"
    return lines[0]


# ------------------------------------------------------------------ move / ik
def test_readme_move_prints_the_final_tip_error(tmp_path: Path) -> None:
    target = load_arm("so101").example_target
    r = run_armctl("move", *map(str, target), config=tmp_path / "none.toml")
    assert r.returncode == 0, r.stderr
    m = re.search(r"error ([0-9.]+) mm", r.stdout)
    assert m and float(m.group(1)) < 2.0, r.stdout
    assert "\r" not in r.stdout and "\033" not in r.stdout  # plain lines when not on a terminal


def test_move_json_reports_the_tip(tmp_path: Path) -> None:
    r = run_armctl("move", "0.2", "0.0", "0.15", "--json", config=tmp_path / "none.toml")
    assert r.returncode == 0, r.stderr
    data = json.loads(r.stdout)
    assert data["reached"] and data["exit_code"] == 0
    assert np.linalg.norm(np.array(data["tip"]) - [0.2, 0.0, 0.15]) < 0.002


def test_the_user_files_rate_is_the_default_and_rate_overrides_it(tmp_path: Path) -> None:
    """``armctl move 0.2 0 0.15 --port P --json`` with ``[settings] rate_hz = 50`` in the user's file: the
    loop runs at 50 Hz, as its JSON says and the goals on the wire show (at most 50 a second per servo:
    the loop never runs ahead of its grid; on a loaded host it runs slower, so no lower bound); then
    ``armctl move 0.2 0.05 0.12 --rate 100 ...``: --rate overrides the file."""
    config = tmp_path / "so101.toml"
    config.write_text("[settings]\nrate_hz = 50.0\n")
    with start_bus("so101") as bus:
        for target, options, rate in ((("0.2", "0", "0.15"), (), 50.0), (("0.2", "0.05", "0.12"), ("--rate", "100"), 100.0)):
            mark = len(bus.goals())
            r = run_armctl("move", *target, "--port", bus.port, "--json", *options, config=config)
            assert r.returncode == 0, r.stderr
            data = json.loads(r.stdout)
            assert data["rate_hz"] == rate
            t = [g["t"] for g in bus.goals(mark) if g["servo_id"] == 1]  # sim time of each goal that reached servo 1 [s]
            per_second = (len(t) - 1) / (t[-1] - t[0])
            assert per_second <= 1.1 * rate, (rate, per_second)  # the loop's grid: never faster than its rate


@pytest.mark.parametrize(
    "args",
    [
        ["move", "nan", "0", "0.1"],
        ["move", "0.2", "0.1"],
        ["move", "0.2", "0", "0.15", "--quat", "0", "0", "0", "0"],
        ["ik", "0.2", "inf", "0.1"],
        ["move", "0.2", "0", "0.15", "--speed", "2"],
        ["move", "0.2", "0", "0.15", "--arm", "no_such_arm"],
        ["calibrate"],
    ],
)
def test_bad_input_exits_2_with_one_line(args: list[str], tmp_path: Path) -> None:
    r = run_armctl(*args, config=tmp_path / "none.toml")
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert one_line(r.stderr).startswith("armctl")
    assert r.stdout == ""


def test_ik_prints_joint_angles(tmp_path: Path) -> None:
    r = run_armctl("ik", "0.2", "0.0", "0.15", config=tmp_path / "none.toml")
    assert r.returncode == 0, r.stderr
    for joint in ("shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll"):
        assert re.search(rf"{joint}\s+[-+][0-9.]+ rad\s+[-+][0-9.]+ deg", r.stdout), r.stdout


def test_unreachable_in_simulation_exits_1_with_the_closest_distance(tmp_path: Path) -> None:
    r = run_armctl("move", "0.6", "0", "0.1", config=tmp_path / "none.toml")
    assert r.returncode == 1
    assert re.search(r"closest reachable point is [0-9.]+ mm away", one_line(r.stderr))


# ------------------------------------------------------------------ plot / viewer
def test_plot_is_a_picture_of_the_motion(tmp_path: Path) -> None:
    png = tmp_path / "move.png"
    r = run_armctl("move", "0.2", "0.0", "0.15", "--plot", str(png), config=tmp_path / "none.toml")
    assert r.returncode == 0, r.stderr
    assert f"plot written to {png}" in r.stdout
    assert 20_000 < png.stat().st_size < 400_000
    pytest.importorskip("matplotlib")
    import matplotlib.image

    img = (matplotlib.image.imread(str(png))[..., :3] * 255).astype(np.uint8)
    h, w, _ = img.shape
    assert w >= 800 and h >= 350
    background = np.all(img > 245, axis=-1)
    assert background.mean() < 0.95  # curves, sticks and text cover the page
    colours = {tuple(c) for c in img.reshape(-1, 3)[::7]}
    assert len(colours) > 200  # joints in distinct colours, anti-aliased
    # the two panels both carry a drawing
    assert (~background[:, : w // 2]).mean() > 0.03 and (~background[:, w // 2 :]).mean() > 0.03
    # a saturated colour of the joint curves (tab10) appears: the picture is not grey
    sat = img.max(axis=-1).astype(int) - img.min(axis=-1).astype(int)
    assert (sat > 100).mean() > 0.002


def test_plot_without_matplotlib_fails_before_moving(tmp_path: Path) -> None:
    fake = tmp_path / "site" / "matplotlib"
    fake.mkdir(parents=True)
    (fake / "__init__.py").write_text("raise ImportError('No module named matplotlib')\n")
    png = tmp_path / "move.png"
    r = run_armctl("move", "0.2", "0", "0.15", "--plot", str(png), config=tmp_path / "none.toml",
                   env={"PYTHONPATH": f"{tmp_path / 'site'}:{Path(__file__).resolve().parents[1]}"})
    assert r.returncode == 2
    assert "pip install 'armctl[plot]'" in one_line(r.stderr)
    assert "moving" not in r.stdout and not png.exists()


def test_viewer_needs_a_display_and_the_simulation(tmp_path: Path) -> None:
    r = run_armctl("move", "0.2", "0", "0.15", "--viewer", config=tmp_path / "none.toml")
    assert r.returncode == 2 and "display" in one_line(r.stderr) and "moving" not in r.stdout
    r = run_armctl("move", "0.2", "0", "0.15", "--viewer", "--port", "/dev/null", config=tmp_path / "none.toml",
                   env={"DISPLAY": ":0"})
    assert r.returncode == 2 and "simulation only" in one_line(r.stderr)


def test_scan_of_a_missing_port_exits_3(tmp_path: Path) -> None:
    r = run_armctl("scan", "--port", str(tmp_path / "ttyUSB9"), config=tmp_path / "none.toml")
    assert r.returncode == 3
    assert "does not exist" in one_line(r.stderr)


def test_scan_rejects_bad_ids_and_bauds(tmp_path: Path) -> None:
    r = run_armctl("scan", "--port", "/dev/null", "--ids", "3-x", config=tmp_path / "none.toml")
    assert r.returncode == 2 and "--ids" in one_line(r.stderr)
    r = run_armctl("scan", "--port", "/dev/null", "--vendor", "feetech", "--bauds", "12345", config=tmp_path / "none.toml")
    assert r.returncode == 2 and "12345" in one_line(r.stderr)


# ------------------------------------------------------------------ calibration
def test_calibrate_from_lerobot_writes_a_usable_calibration(tmp_path: Path) -> None:
    cfg = load_arm("so101")
    lerobot = {
        name: {"id": j.id, "drive_mode": 0, "homing_offset": -100 + 10 * j.id, "range_min": 900, "range_max": 3200}
        for name, j in zip(cfg.joint_names, cfg.joints)
    }
    src = tmp_path / "so101_follower.json"
    src.write_text(json.dumps(lerobot))
    out = tmp_path / "so101.toml"
    r = run_armctl("calibrate", "--from-lerobot", str(src), "--out", str(out), config=tmp_path / "none.toml")
    assert r.returncode == 0, r.stderr
    user = load_user_config("so101", out)
    specs = {s.joint: s.calibration for s in cfg.servo_specs(user.calibration)}
    for name, j in zip(cfg.joint_names, cfg.joints):
        c = specs[name]
        assert c.zero_ticks == 2047 and c.direction == j.direction
        # the recorded range in radians, inside the model's
        assert c.lower == pytest.approx(max(j.lower, (900 - 2047) * 2 * math.pi / 4096))
        assert c.upper == pytest.approx(min(j.upper, (3200 - 2047) * 2 * math.pi / 4096))


class FakeArm:
    """Raw servo ticks of a hand-held arm with known mounting: factory zero and sign per joint."""

    def __init__(self, zeros: list[int], signs: list[int]) -> None:
        self.zeros, self.signs = np.array(zeros), np.array(signs)
        self.q = np.zeros(len(zeros))

    def read(self) -> np.ndarray:
        return np.rint(self.zeros + self.signs * self.q * 4096 / (2 * math.pi)).astype(np.int64) % 4096


def test_calibration_procedure_measures_zero_direction_and_range() -> None:
    cfg = load_arm("so101")
    rng = np.random.default_rng(3)
    arm = FakeArm(list(rng.integers(1200, 2900, 6)), [1, -1, 1, -1, -1, 1])
    script = []  # what the hand does at each prompt

    def ask(text: str) -> None:
        script.append(text)
        if text.startswith("Move "):
            joint = text.split()[1]
            arm.q[cfg.joint_names.index(joint)] += 0.3
        elif "both of its ends" in text:
            # the sampler thread reads while the hand sweeps: show it three poses
            import time

            for q in ([-0.6, -0.5, -0.4, -0.3, -1.0, -0.1], [0.7, 0.6, 0.5, 0.4, 2.0, 1.0], [0.0] * 6):
                arm.q = np.array(q)
                time.sleep(0.1)

    results = calibrate.run(cfg, arm.read, ask=ask, say=lambda line: None, directions=True, sample_period=0.005)
    assert [r.zero_ticks for r in results] == list(arm.zeros)
    assert [r.direction for r in results] == list(arm.signs)
    lo = np.array([r.lower for r in results])
    hi = np.array([r.upper for r in results])
    tick = 2 * math.pi / 4096
    assert np.allclose(lo, [-0.6, -0.5, -0.4, -0.3, -1.0, -0.1], atol=tick)
    assert np.allclose(hi, [0.7, 0.6, 0.5, 0.4, 2.0, 1.0], atol=tick)
    assert sum("positive direction" in s for s in script) == 6
    calibrate.check(cfg, calibrate.to_calibration(results))


def test_calibration_keeps_the_model_range_of_a_joint_not_moved_and_clips_beyond_it() -> None:
    cfg = load_arm("koch")
    arm = FakeArm([2048] * 6, [1] * 6)
    upper_model = cfg.joints[1].upper

    def ask(text: str) -> None:
        if "both of its ends" in text:
            import time

            arm.q = np.array([0.5, upper_model + 0.2, 0.0, 0.0, 0.0, 0.0])
            time.sleep(0.05)
            arm.q = np.array([-0.5, -0.3, 0.0, 0.0, 0.0, 0.0])
            time.sleep(0.05)

    results = {r.name: r for r in calibrate.run(cfg, arm.read, ask=ask, say=lambda line: None, sample_period=0.002)}
    assert results["elbow_flex"].lower is None and "hardly moved" in results["elbow_flex"].note
    assert results["shoulder_lift"].upper == pytest.approx(upper_model)
    assert "clipped" in results["shoulder_lift"].note
    assert results["shoulder_pan"].lower == pytest.approx(-0.5, abs=1e-3)


def test_calibration_across_the_encoder_wrap_is_refused_with_advice(tmp_path: Path) -> None:
    cfg = load_arm("so101")
    arm = FakeArm([100, 2048, 2048, 2048, 2048, 2048], [1] * 6)  # shoulder_pan's range crosses tick 0
    results = calibrate.run(cfg, arm.read, ask=lambda text: None, say=lambda line: None, ranges=False)
    with pytest.raises(calibrate.ConfigError, match="re-mount the horn"):
        calibrate.check(cfg, calibrate.to_calibration(results))


def test_end_of_input_aborts_calibration_and_writes_nothing(tmp_path: Path) -> None:
    def ask(text: str) -> None:
        raise calibrate.CalibrationAborted("calibration aborted: end of input")

    with pytest.raises(calibrate.CalibrationAborted):
        calibrate.run(load_arm("so101"), FakeArm([2048] * 6, [1] * 6).read, ask=ask, say=lambda line: None)


def test_zero_pose_is_described_from_the_model() -> None:
    lines = calibrate.describe_zero_pose(load_arm("so101"))
    assert "upper arm vertical" in lines[0]
    assert any(ln.startswith("shoulder_lift to elbow_flex: points up") for ln in lines)
    assert any(ln.startswith("elbow_flex to wrist_flex: points forward") for ln in lines)
    hint = calibrate.positive_direction_hint(load_arm("so101"), "shoulder_lift")
    assert "down" in hint  # positive shoulder_lift tips the SO-101 forward and down (models/README.md)


def test_written_calibration_keeps_the_users_settings(tmp_path: Path) -> None:
    path = tmp_path / "so101.toml"
    path.write_text('arm = "so101"\n[settings]\nport = "/dev/ttyACM0"\n')
    write_calibration(path, "so101", calibrate.to_calibration(
        [calibrate.JointResult("shoulder_pan", 2000, -1, None, None, "measured")]))
    user = load_user_config("so101", path)
    assert user.settings.port == "/dev/ttyACM0"
    assert user.calibration["shoulder_pan"].zero_ticks == 2000
