"""The MuJoCo world with firmware-driven joints: motion timed by the servo's
profile, holding against gravity, falling with torque off, overload under an
impossible load, snapshots across threads, determinism.

Measured quantities come from the physics (joint angles of MjData), stepped
with ``World.step`` (faster than real time); one short test uses ``start()``.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import mujoco
import numpy as np
import pytest

from armctl.sim.motors import MOTORS, gains_from_registers
from armctl.sim.snapshot import Snapshot
from armctl.sim.world import World
from motion_oracle import profile_duration

REPO = Path(__file__).resolve().parents[1]
MODELS = Path(__file__).resolve().parent / "models"
SO101_JOINTS = ["shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper"]
HALF_DEGREE = math.radians(0.5)


@pytest.fixture(params=["so101", "so101_menagerie"])
def so101(request) -> World:
    """The SO-101 with six STS3215: the shipped model, and the Menagerie one where available."""
    if request.param == "so101":
        if not (REPO / "models" / "so101" / "arm.toml").is_file():
            pytest.skip("models/so101 not present")
        w = World.from_arm("so101", keyframe="home")
    else:
        arms = request.getfixturevalue("shared_arms")
        w = World(arms / "so101_menagerie.xml", SO101_JOINTS, ["sts3215"] * 6)
    yield w
    w.close()


def arm3(**kw) -> World:
    return World(MODELS / "arm3.xml", ["yaw", "shoulder", "elbow"], ["sts3215"] * 3, keyframe="home", **kw)


def torque_on(w: World, **settings) -> None:
    for i in range(w.n):
        w.command(i, torque_enabled=True, **settings)


def gravity_torque(w: World, q: np.ndarray) -> np.ndarray:
    """Torque gravity puts on the controlled joints at configuration q, at rest [N·m]."""
    d = mujoco.MjData(w.model)
    d.qpos[:] = w.data.qpos
    d.qpos[w._qadr] = q
    mujoco.mj_forward(w.model, d)
    return -d.qfrc_bias[w._dadr]


# ----------------------------------------------------------------- motion


def test_goal_is_reached_in_the_time_the_profile_implies_and_held(so101):
    """shoulder_pan turns about the vertical: no gravity, the profile alone sets the pace."""
    w = so101
    v, a, dist = 1.5, 6.0, 1.0
    torque_on(w, profile_velocity=v, profile_acceleration=a)
    w.step(0.5)
    q0 = w.snapshot().q[0]
    goal = q0 + dist
    w.command(0, goal=goal)
    t_profile = profile_duration(dist, v, a)  # 0.917 s

    w.step(0.5 * t_profile)
    mid = w.snapshot().q[0]
    assert 0.2 * dist < mid - q0 < 0.8 * dist, "moving at the profile speed, not jumping"
    w.step(0.5 * t_profile - 0.2)
    assert goal - w.snapshot().q[0] > math.radians(2.0), "not there before the profile allows"
    w.step(0.2 + 0.5)  # settling margin
    assert abs(w.snapshot().q[0] - goal) < HALF_DEGREE
    errs = []
    for _ in range(20):
        w.step(0.1)
        errs.append(abs(w.snapshot().q[0] - goal))
    assert max(errs) < HALF_DEGREE


def test_reaches_and_holds_a_pose_against_gravity_with_integral_gain(so101):
    """Every joint moves at once into a loaded pose; with an I gain the servos hold it within 0.5 deg."""
    w = so101
    v, a = 1.5, 6.0
    gains = gains_from_registers("sts3215", 32, 64, 32)
    torque_on(w, profile_velocity=v, profile_acceleration=a, gains=gains)
    w.step(0.5)
    start = w.snapshot().q.copy()
    goal = start + np.array([0.6, -0.5, 0.6, -0.4, 0.3, 0.0])
    for i in range(w.n):
        w.command(i, goal=float(goal[i]))
    t_profile = max(profile_duration(d, v, a) for d in goal - start)
    assert np.max(np.abs(gravity_torque(w, goal))) > 0.3  # a real load on shoulder/elbow
    w.step(t_profile + 1.5)  # profile time plus settling margin for the integrator
    assert np.all(np.abs(w.snapshot().q - goal) < HALF_DEGREE)
    worst = 0.0
    for _ in range(20):
        w.step(0.1)
        worst = max(worst, float(np.max(np.abs(w.snapshot().q - goal))))
    assert worst < HALF_DEGREE


def test_factory_gains_hold_with_the_sag_gravity_over_stiffness_gives(so101):
    """P-only (factory P 32, I 0) servos settle where kp (goal - q) balances gravity within friction."""
    w = so101
    torque_on(w)
    w.step(2.0)
    s = w.snapshot()
    kp = MOTORS["sts3215"].factory_gains_si[0]
    tau_g = gravity_torque(w, s.q)
    friction = w.model.dof_frictionloss[w._dadr]
    tick = MOTORS["sts3215"].rad_per_tick
    assert np.all(np.abs(s.qd) < 1e-3), "settled"
    # the motor's torque is the P term on the encoder reading, and it carries the load
    np.testing.assert_array_less(np.abs(s.effort - kp * (s.goal - s.q)), kp * 0.5 * tick + 1e-4)
    np.testing.assert_array_less(np.abs(s.effort + tau_g), friction + 0.01)
    # so the loaded joints sit measurably off their goals, the unloaded ones on them
    loaded = np.abs(tau_g) > 0.3
    assert loaded.any()
    sag = np.abs(s.q - s.goal)
    assert np.all(sag[loaded] > (np.abs(tau_g[loaded]) - friction[loaded]) / kp - tick)
    assert np.all(sag[np.abs(tau_g) < 0.01] < HALF_DEGREE)


def test_torque_off_lets_the_arm_fall(so101):
    w = so101
    torque_on(w)
    w.step(1.0)
    held = w.snapshot().q.copy()
    w.step(1.0)
    assert np.max(np.abs(w.snapshot().q - held)) < HALF_DEGREE, "holding while torque is on"
    tau_g = gravity_torque(w, held)
    for i in range(w.n):
        w.command(i, torque_enabled=False)
    w.step(1.0)
    s = w.snapshot()
    assert not s.torque_enabled.any()
    assert np.all(s.effort == 0.0)
    fell = s.q - held
    for name in ("shoulder_lift", "elbow_flex"):
        j = w.joint_names.index(name)
        assert abs(tau_g[j]) > 0.1
        assert abs(fell[j]) > math.radians(5.0), f"{name} should sag with torque off"
        assert np.sign(fell[j]) == np.sign(tau_g[j]), f"{name} falls the way gravity pulls"


def test_impossible_load_trips_overload_and_only_reboot_clears_it(so101):
    w = so101
    j = w.joint_names.index("elbow_flex")
    spec = MOTORS["sts3215"]
    torque_on(w)
    w.step(0.5)
    goal = w.snapshot().goal[j]
    w.set_external_torque(j, 1.5 * spec.stall_torque)
    w.step(spec.overload_time - 0.3)
    s = w.snapshot()
    assert s.torque_enabled[j] and not s.errors[j], "fighting the load until the overload time"
    assert abs(s.effort[j]) > 0.9 * spec.stall_torque
    w.step(0.6)
    s = w.snapshot()
    assert s.errors[j] == {"overload"}
    assert not s.torque_enabled[j] and s.effort[j] == 0.0
    assert all(not s.errors[k] for k in range(w.n) if k != j)
    # the latch holds: enabling is refused, waiting does not clear it
    w.set_external_torque(j, 0.0)
    w.command(j, torque_enabled=True)
    w.step(1.0)
    s = w.snapshot()
    assert not s.torque_enabled[j] and s.errors[j] == {"overload"}
    w.reboot(j)
    s = w.snapshot()
    assert not s.errors[j] and not s.torque_enabled[j]
    w.command(j, torque_enabled=True)
    w.step(1.5)
    s = w.snapshot()
    assert s.torque_enabled[j] and not s.errors[j]
    assert abs(s.q[j] - goal) < math.radians(3.0), "back at its goal once enabled again"


def test_a_dynamixel_arm_moves_at_its_profile_too():
    """Koch (XL430/XL330): the same physics with the e-Manual's gain scaling."""
    if not (REPO / "models" / "koch" / "arm.toml").is_file():
        pytest.skip("models/koch not present")
    w = World.from_arm("koch", keyframe="home")
    assert w.motor_keys[0] == "xl430-w250"
    v, a, dist = 2.0, 10.0, 0.8
    torque_on(w, profile_velocity=v, profile_acceleration=a)
    w.step(0.5)
    q0 = w.snapshot().q[0]
    w.command(0, goal=q0 + dist)
    t_profile = profile_duration(dist, v, a)
    w.step(0.5 * t_profile)
    assert 0.2 * dist < w.snapshot().q[0] - q0 < 0.8 * dist
    w.step(0.5 * t_profile + 0.6)
    assert abs(w.snapshot().q[0] - (q0 + dist)) < HALF_DEGREE


def test_slide_joint_through_its_rack_and_pinion():
    """gantry: the lift is a slide driven by an STS3215 at 0.15 m per servo turn."""
    if not (REPO / "models" / "gantry" / "arm.toml").is_file():
        pytest.skip("models/gantry not present")
    w = World.from_arm("gantry", keyframe="home")
    assert w.transmission[0] == pytest.approx(2 * math.pi / 0.15)
    torque_on(w, profile_velocity=0.02)  # [m/s]
    w.step(0.5)
    z0 = w.snapshot().q[0]
    w.command(0, goal=z0 + 0.03)
    w.step(1.5 + 0.5)
    s = w.snapshot()
    assert abs(s.q[0] - (z0 + 0.03)) < 0.5e-3  # [m]
    weight = -gravity_torque(w, s.q)[0]  # [N]
    assert s.effort[0] == pytest.approx(weight, abs=0.1 + w.model.dof_frictionloss[w._dadr[0]])


# ------------------------------------------------------------ the model


def test_mjcf_actuators_are_taken_over():
    """arm3 has a position actuator (kp 50) on the shoulder and a motor on the elbow: both go quiet."""
    w = arm3()
    assert w.taken_actuators == ("shoulder_servo", "elbow_motor")
    start = w.snapshot().q.copy()
    w.step(0.5)  # torque off: the MJCF's position servo would have held the shoulder
    assert abs(w.snapshot().q[1] - start[1]) > math.radians(5.0)
    assert np.all(w.data.actuator_force == 0.0)


def test_reset_powers_the_servos_on_again():
    w = arm3()
    torque_on(w)
    w.inject_error(2, "overload")
    w.set_external_torque(1, 0.3)
    w.step(0.2)
    w.reset(q=[0.1, -0.2, 0.3])
    s = w.snapshot()
    assert s.t == 0.0 and s.step == 0
    np.testing.assert_allclose(s.q, [0.1, -0.2, 0.3])
    np.testing.assert_allclose(s.goal, s.q)
    assert not s.torque_enabled.any() and not any(s.errors)
    assert np.all(s.external == 0.0)
    assert np.all(s.temperature == 25.0)


def test_injected_errors_and_supply_voltage():
    w = arm3()
    torque_on(w)
    w.inject_error(0, "electrical_shock")
    w.inject_error(1, "input_voltage")
    s = w.snapshot()
    assert s.errors[0] == {"electrical_shock"} and not s.torque_enabled[0]
    assert s.errors[1] == {"input_voltage"} and s.torque_enabled[1]
    with pytest.raises(ValueError, match="unknown servo error 'tired'"):
        w.inject_error(2, "tired")
    w.step(0.05)
    assert 11.5 < w.snapshot().voltage[2] < 12.0, "nominal 12 V with a small sag"
    w.set_supply_voltage(3.5)
    w.step(0.01)
    assert "input_voltage" in w.snapshot().errors[2]


def test_misuse_is_refused_with_clear_messages():
    with pytest.raises(ValueError, match="joint 'wrist' not in arm3.xml; joints there: yaw, shoulder, elbow"):
        World(MODELS / "arm3.xml", ["wrist"], ["sts3215"])
    with pytest.raises(ValueError, match="unknown servo model 'mx28'"):
        World(MODELS / "arm3.xml", ["yaw"], ["mx28"])
    with pytest.raises(ValueError, match="joints and motors differ in length: 2 joints, 1 motors"):
        World(MODELS / "arm3.xml", ["yaw", "elbow"], ["sts3215"])
    with pytest.raises(ValueError, match="keyframe 'nope' not in arm3.xml; keyframes: home"):
        World(MODELS / "arm3.xml", ["yaw"], ["sts3215"], keyframe="nope")
    w = arm3()
    with pytest.raises(IndexError, match="servo index must be in 0..2, got 3"):
        w.command(3, goal=0.0)
    with pytest.raises(ValueError, match="torque_limit must be in"):
        w.command(0, torque_limit=1.5)
    with pytest.raises(ValueError, match="q must have 3 angles"):
        w.reset(q=[0.0])


# ------------------------------------------------------ threads and time


def test_step_is_deterministic():
    def run() -> Snapshot:
        w = arm3()
        torque_on(w, profile_velocity=2.0, profile_acceleration=8.0)
        w.command(1, goal=-1.0)
        w.command(2, goal=1.2)
        w.step(0.3)
        w.set_external_torque(0, 0.2)
        w.command(0, goal=0.7)
        w.step(0.7)
        return w.snapshot()

    a, b = run(), run()
    assert a.step == b.step == 500
    for field in ("q", "qd", "effort", "temperature", "voltage", "trajectory_q"):
        assert np.array_equal(getattr(a, field), getattr(b, field)), field


def test_snapshots_stay_consistent_across_threads_while_running():
    w = arm3()
    torque_on(w, profile_velocity=1.0)
    dt = w.timestep
    seen: list[Snapshot] = []
    problems: list[str] = []
    done = threading.Event()

    def reader() -> None:
        while not done.is_set():
            s = w.snapshot()
            if seen and s.t < seen[-1].t:
                problems.append("time went backwards")
            if abs(s.t - s.step * dt) > 1e-9:
                problems.append(f"t={s.t} does not belong to step {s.step}")
            if s.q.flags.writeable or s.goal.flags.writeable:
                problems.append("snapshot arrays are writable")
            seen.append(s)
            time.sleep(0.001)

    t = threading.Thread(target=reader)
    t.start()
    w.start(real_time_factor=2.0)
    try:
        for k in range(10):
            w.command(1, goal=-0.4 + 0.05 * k)  # writes from this thread while stepping
            time.sleep(0.02)
    finally:
        w.stop()
        done.set()
        t.join()
    assert not problems, problems[:3]
    assert len({s.step for s in seen}) > 5
    assert w.stats.steps > 0 and not w.stats.running
    assert w.snapshot().goal[1] == pytest.approx(-0.4 + 0.05 * 9)
    with pytest.raises(RuntimeError, match="stop"):
        w.start(1.0)
        w.step(0.1)
    w.stop()


# ------------------------------------------------------------- pictures


def test_offscreen_png_where_opengl_is_available(tmp_path):
    """Rendered in a fresh process with a headless GL backend (EGL), skipped where there is none."""
    out = tmp_path / "arm3.png"
    code = (
        "import sys\n"
        "from sim.world import World\n"
        f"w = World({str(MODELS / 'arm3.xml')!r}, ['yaw', 'shoulder', 'elbow'], ['sts3215'] * 3, keyframe='home')\n"
        "try:\n"
        f"    img = w.render({str(out)!r}, width=160, height=120)\n"
        "except Exception as e:  # RenderError, or the GL backend failing to load at all\n"
        "    print(type(e).__name__, e); sys.exit(3)\n"
        "print(img.shape)\n"
    )
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    r = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    if r.returncode == 3:
        pytest.skip(f"no headless OpenGL here: {r.stdout.strip()[:200]}")
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.strip() == "(120, 160, 3)"
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
