"""Servo firmware model without MuJoCo: profile timing, the torque-speed line,
register gain scaling, protections that latch until reboot; and, on the World
(MuJoCo), the step response of each servo model against its measured or
datasheet speed (sim/README.md, the fidelity table)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from armctl.sim.firmware import ERRORS, ServoBank, error_mask, error_words
from armctl.sim.motors import MOTORS, gains_from_registers, motor_spec
from armctl.sim.profile import profile_step
from motion_oracle import motor_torque, profile_duration, torque_speed_limit

DT = 0.001  # [s]


def run_profile(distance: float, v: float, a: float, dt: float = DT):
    """Run the profile from rest at 0 to ``distance``; returns (times, positions, velocities)."""
    t_max = profile_duration(distance, v, a) + 1.0
    p, vel = np.zeros(1), np.zeros(1)
    goal, vmax, amax = np.array([distance]), np.array([v]), np.array([a])
    ts, ps, vs = [0.0], [0.0], [0.0]
    t = 0.0
    while t < t_max:
        p, vel = profile_step(p, vel, goal, vmax, amax, dt)
        t += dt
        ts.append(t)
        ps.append(float(p[0]))
        vs.append(float(vel[0]))
        if p[0] == distance and vel[0] == 0.0:
            break
    return np.array(ts), np.array(ps), np.array(vs)


# ---------------------------------------------------------------- profile


@pytest.mark.parametrize(
    "distance, v, a",
    [
        (1.0, 1.0, 4.0),   # trapezoid: 0.25 s ramps, 0.75 s cruise
        (0.05, 1.0, 4.0),  # triangle: cruise speed never reached
        (-2.0, 3.0, 10.0),
        (0.5, 2.0, math.inf),  # rectangular (acceleration 0 on Dynamixel)
    ],
)
def test_profile_timing_matches_configured_velocity_and_acceleration(distance, v, a):
    ts, ps, vs = run_profile(distance, v, a)
    expected = profile_duration(distance, v, a)
    assert ps[-1] == distance and vs[-1] == 0.0
    assert ts[-1] == pytest.approx(expected, abs=3 * DT)
    assert np.max(np.abs(vs)) <= v + 1e-9
    if math.isfinite(a):
        acc = np.diff(vs) / DT
        # the last sample lands on the goal: one step may stop from up to 2 a dt
        assert np.max(np.abs(acc[:-1])) <= a * (1 + 1e-6) + 1e-9
        assert abs(acc[-1]) <= 2 * a * (1 + 1e-6)
        # the peak is the cruise speed for a trapezoid, sqrt(a d) for a triangle
        assert np.max(np.abs(vs)) == pytest.approx(min(v, math.sqrt(a * abs(distance))), rel=0.02)
    # monotonic toward the goal: no overshoot
    assert np.all(np.diff(ps) * np.sign(distance) >= -1e-12)


def test_profile_duration_formulas():
    assert profile_duration(1.0, 1.0, 4.0) == pytest.approx(1.0 / 1.0 + 1.0 / 4.0)
    assert profile_duration(0.05, 1.0, 4.0) == pytest.approx(2 * math.sqrt(0.05 / 4.0))
    assert profile_duration(0.5, 2.0, math.inf) == pytest.approx(0.25)
    assert profile_duration(0.5, math.inf, math.inf) == 0.0


def test_unlimited_profile_is_a_step():
    p, v = profile_step(np.zeros(1), np.zeros(1), np.array([1.2]), np.array([math.inf]), np.array([math.inf]), DT)
    assert p[0] == 1.2 and v[0] == 0.0


def test_new_goal_mid_move_keeps_velocity_continuous():
    """Velocity override: a goal behind the servo turns it around at the profile acceleration."""
    a = 5.0
    p, v = np.zeros(1), np.zeros(1)
    vmax, amax = np.array([2.0]), np.array([a])
    for _ in range(300):
        p, v = profile_step(p, v, np.array([3.0]), vmax, amax, DT)
    v_before = v[0]
    assert v_before > 1.0
    vs = [v_before]
    for _ in range(3000):
        p, v = profile_step(p, v, np.array([-1.0]), vmax, amax, DT)
        vs.append(v[0])
        if p[0] == -1.0 and v[0] == 0.0:
            break
    assert np.max(np.abs(np.diff(vs)[:-1])) <= a * DT * (1 + 1e-6)  # the landing step aside
    assert p[0] == -1.0 and v[0] == 0.0


@settings(max_examples=40, deadline=None)
@given(
    distance=st.floats(-2.0, 2.0).filter(lambda d: abs(d) > 1e-3),
    v=st.floats(0.5, 8.0),
    a=st.floats(0.5, 60.0),
)
def test_profile_property_limits_hold_and_goal_is_reached(distance, v, a):
    ts, ps, vs = run_profile(distance, v, a, dt=0.002)
    assert ps[-1] == distance
    assert np.max(np.abs(vs)) <= v + 1e-9
    assert ts[-1] <= profile_duration(distance, v, a) + 4 * 0.002


# ---------------------------------------------------------------- motor


@pytest.mark.parametrize("key", sorted(MOTORS))
def test_full_duty_torque_lies_on_the_datasheet_torque_speed_line(key):
    spec = MOTORS[key]
    omega = np.linspace(0.0, spec.no_load_speed, 11)
    tau = motor_torque(1.0, omega, spec.stall_torque, spec.no_load_speed)
    np.testing.assert_allclose(tau, spec.stall_torque * (1.0 - omega / spec.no_load_speed), atol=1e-12)
    assert tau[0] == pytest.approx(spec.stall_torque)
    assert tau[-1] == pytest.approx(0.0, abs=1e-12)
    # never more than stall, whatever the speed (braking included)
    lo, hi = torque_speed_limit(np.linspace(-3, 3, 13) * spec.no_load_speed, spec.stall_torque, spec.no_load_speed)
    assert np.all(np.abs(lo) <= spec.stall_torque + 1e-12) and np.all(np.abs(hi) <= spec.stall_torque + 1e-12)


@pytest.mark.parametrize("key", sorted(MOTORS))
def test_servo_saturates_on_the_line_at_speed_and_torque_limit_shifts_it(key):
    """A servo far behind its trajectory while turning: output = stall (L - w/w0), whatever the gains."""
    spec = MOTORS[key]
    bank = ServoBank.single(key, quantize=False)
    bank.reset([0.0])
    bank.set_torque(0, True, 0.0)
    bank.set_goal(0, 3.0)
    bank.p_ref[:] = 3.0  # the trajectory is already at the goal; the joint is held back at 0
    for omega in (0.0, 0.25 * spec.no_load_speed, 0.5 * spec.no_load_speed, 0.9 * spec.no_load_speed):
        out = bank.update(np.array([0.0]), np.array([omega]), DT)
        assert out.effort[0] == pytest.approx(spec.stall_torque * (1 - omega / spec.no_load_speed))
        assert out.duty[0] == 1.0
    bank.set_torque_limit(0, 0.5)
    omega = 0.2 * spec.no_load_speed
    out = bank.update(np.array([0.0]), np.array([omega]), DT)
    assert out.effort[0] == pytest.approx(spec.stall_torque * (0.5 - 0.2))


def test_torque_off_gives_zero_torque():
    bank = ServoBank.single("xl430-w250")
    bank.reset([0.0])
    bank.set_goal(0, 1.0)
    out = bank.update(np.array([0.2]), np.array([-1.0]), DT)
    assert out.torque[0] == 0.0 and out.effort[0] == 0.0 and out.duty[0] == 0.0


def test_torque_off_takes_the_back_emf_damping_away_too():
    """Torque off: the motor is open circuit, so the MJCF damping standing for back-EMF is
    cancelled as well -- the joint is a free, back-drivable shaft (gear friction only)."""
    bank = ServoBank.single("sts3215", model_damping=[0.6], quantize=False)
    bank.reset([0.0])  # power-on: torque off
    out = bank.update(np.array([0.0]), np.array([1.0]), DT)
    assert out.effort[0] == 0.0 and out.duty[0] == 0.0
    assert out.torque[0] == pytest.approx(0.6 * 1.0)  # returns what the MJCF's damping takes


def test_model_damping_is_added_back_so_the_joint_sees_the_motor_law_once():
    """An MJCF damping standing for back-EMF (0.6) is returned while torque is on."""
    bank = ServoBank.single("sts3215", model_damping=[0.6], quantize=False)
    bank.reset([0.0])
    bank.set_torque(0, True, 0.0)
    out = bank.update(np.array([0.0]), np.array([1.0]), DT)
    assert out.torque[0] == pytest.approx(out.effort[0] + 0.6 * 1.0)
    # never more than the motor's own electrical damping is added back
    assert ServoBank.single("sts3215", model_damping=[5.0]).model_damping[0] == pytest.approx(
        MOTORS["sts3215"].back_emf_damping)


# ---------------------------------------------------------------- gains


def test_dynamixel_gains_follow_the_emanual_scaling():
    spec = MOTORS["xm430-w350"]
    kp, ki, kd = gains_from_registers("xm430-w350", 800, 100, 160)
    rad_per_tick = 2 * math.pi / 4096
    # KPP = P/128 PWM counts per tick, 885 counts = full duty = stall torque
    assert kp == pytest.approx(800 / 128 / 885 * spec.stall_torque / rad_per_tick)
    assert ki == pytest.approx(100 / 65536 / 885 * spec.stall_torque / rad_per_tick / 1e-3)
    assert kd == pytest.approx(160 / 16 / 885 * spec.stall_torque / rad_per_tick * 1e-3)
    assert spec.factory_gains_si == pytest.approx(gains_from_registers("xm430-w350", 800, 0, 0))


def test_feetech_gains_follow_the_measured_duty_per_tick():
    kp, ki, kd = gains_from_registers("sts3215", 32, 0, 32)
    assert kp == pytest.approx(32 / 4000 * 2.94 / (2 * math.pi / 4096), rel=1e-3)
    assert ki == 0.0
    # LeRobot's P = 16 is half as stiff
    assert gains_from_registers("sts3215", 16, 0, 32)[0] == pytest.approx(kp / 2)


def test_unknown_model_and_negative_gain_are_refused():
    with pytest.raises(ValueError, match="unknown servo model 'sts9999'; known models: scs0009, sts3215"):
        gains_from_registers("sts9999", 1, 0, 0)
    with pytest.raises(ValueError, match="p_raw must be >= 0"):
        gains_from_registers("sts3215", -1, 0, 0)


def test_datasheet_figures():
    assert MOTORS["sts3215"].stall_torque == pytest.approx(2.94, abs=0.01)
    assert MOTORS["sts3215"].no_load_speed == pytest.approx(45 * 2 * math.pi / 60)
    assert MOTORS["xl330-m288"].stall_torque == 0.52
    assert MOTORS["xl430-w250"].no_load_speed == pytest.approx(57 * 2 * math.pi / 60)
    assert MOTORS["xm430-w350"].stall_torque == 4.1
    assert MOTORS["sts3250"].stall_torque == pytest.approx(4.90, abs=0.01)
    assert MOTORS["scs0009"].rad_per_tick == pytest.approx(math.radians(300) / 1024)
    assert motor_spec("xl430-w250").back_emf_damping == pytest.approx(1.4 / (57 * 2 * math.pi / 60))


# ---------------------------------------------------------------- protections


def stalled_bank(key: str = "sts3215") -> ServoBank:
    """One servo pushing against a stop: goal far away, joint held at 0."""
    bank = ServoBank.single(key)
    bank.reset([0.0])
    bank.set_torque(0, True, 0.0)
    bank.set_goal(0, 2.0)
    return bank


def hold(bank: ServoBank, seconds: float, dt: float = DT) -> None:
    """Run the firmware for ``seconds`` with the joint held at rest at 0."""
    for _ in range(int(round(seconds / dt))):
        bank.update(np.array([0.0]), np.array([0.0]), dt)


def test_overload_latches_after_overload_time_and_only_reboot_clears_it():
    bank = stalled_bank()
    t_over = bank.overload_time[0]
    hold(bank, t_over - 0.05)
    assert bank.errors[0] == 0 and bank.torque_enabled[0]
    hold(bank, 0.1)
    assert error_words(bank.errors[0]) == {"overload"}
    assert not bank.torque_enabled[0]
    out = bank.update(np.array([0.0]), np.array([0.0]), DT)
    assert out.torque[0] == 0.0
    # torque cannot come back while latched; time does not clear it
    assert bank.set_torque(0, True, 0.0) is False
    hold(bank, 5.0, dt=0.01)
    assert error_words(bank.errors[0]) == {"overload"}
    bank.reboot(0, 0.0)
    assert bank.errors[0] == 0 and not bank.torque_enabled[0]
    assert bank.set_torque(0, True, 0.0) is True


def test_short_peaks_do_not_trip_overload():
    bank = stalled_bank()
    t_over = bank.overload_time[0]
    for _ in range(5):
        bank.set_goal(0, 2.0)
        hold(bank, 0.5 * t_over)   # pushing (the trajectory ramps out and back within this)
        bank.set_goal(0, 0.0)
        hold(bank, 1.0 * t_over)   # resting at the goal
    assert bank.errors[0] == 0


def test_overload_threshold_and_time_are_settable():
    bank = stalled_bank()
    bank.set_overload(0, fraction=0.5, time=0.3)
    bank.set_torque_limit(0, 0.4)  # 40 % of stall stays below the 50 % threshold
    hold(bank, 1.0)
    assert bank.errors[0] == 0
    bank.set_torque_limit(0, 0.6)
    hold(bank, 0.35)
    assert error_words(bank.errors[0]) == {"overload"}


def test_overload_without_shutdown_limits_the_output_to_the_protective_torque():
    """Feetech with overload left out of the Unloading Condition: torque stays on, weakened."""
    bank = stalled_bank()
    bank.set_shutdown(0, ["overheating"])
    bank.set_protective_torque(0, 0.2)
    hold(bank, bank.overload_time[0] + 0.05)
    assert error_words(bank.errors[0]) == {"overload"} and bank.torque_enabled[0]
    out = bank.update(np.array([0.0]), np.array([0.0]), DT)
    assert out.effort[0] == pytest.approx(0.2 * MOTORS["sts3215"].stall_torque)
    bank.reboot(0, 0.0)
    bank.set_torque(0, True, 0.0)
    hold(bank, 0.5)  # the trajectory ramps out to the goal again
    out = bank.update(np.array([0.0]), np.array([0.0]), DT)
    assert out.duty[0] == 1.0, "full output again after reboot"


def test_sustained_load_heats_the_motor_until_it_shuts_down():
    bank = stalled_bank()
    bank.set_overload(0, fraction=1.0, time=1e9)  # let it stall, watch the heat
    spec = MOTORS["sts3215"]
    hold(bank, 10.0, dt=0.01)
    t10 = bank.temperature[0]
    assert 25.0 < t10 < spec.temperature_limit
    for _ in range(60):
        hold(bank, 5.0, dt=0.01)
        if bank.errors[0]:
            break
    assert "overheating" in error_words(bank.errors[0])
    assert not bank.torque_enabled[0]
    # it cools with the torque off, but the error stays until reboot
    hold(bank, 300.0, dt=0.01)
    assert bank.temperature[0] < spec.temperature_limit - 20
    assert "overheating" in error_words(bank.errors[0])


def test_supply_voltage_sags_under_load_and_reports_out_of_range():
    bank = stalled_bank()
    nominal = bank.supply_voltage[0]
    bank.update(np.array([0.0]), np.array([0.0]), DT)
    loaded = bank.voltage[0]
    assert nominal - 0.5 < loaded < nominal
    bank.supply_voltage[:] = 3.0  # a brown-out below the 4 V minimum
    bank.update(np.array([0.0]), np.array([0.0]), DT)
    assert error_words(bank.errors[0]) == {"input_voltage"}
    assert bank.torque_enabled[0], "input voltage errors report, they do not shut down"


@pytest.mark.parametrize("word", ERRORS)
def test_injected_errors_latch_and_shutdown_ones_switch_torque_off(word):
    bank = stalled_bank()
    bank.inject_error(0, word)
    assert error_words(bank.errors[0]) == {word}
    assert bank.torque_enabled[0] == (word == "input_voltage")
    bank.reboot(0, 0.0)
    assert bank.errors[0] == 0


def test_error_words_round_trip_and_unknown_word_is_refused():
    assert error_words(error_mask(["overload", "encoder"])) == {"overload", "encoder"}
    with pytest.raises(ValueError, match="unknown servo error 'melted'"):
        error_mask(["melted"])


def test_enabling_torque_starts_the_profile_at_the_present_position():
    """No jump: the trajectory starts where the joint is, then moves at the profile speed."""
    bank = ServoBank.single("xl430-w250", quantize=False)
    bank.reset([0.0])
    bank.set_goal(0, 1.0)
    bank.set_profile(0, velocity=0.5, acceleration=100.0)
    bank.update(np.array([0.3]), np.array([0.0]), DT)  # torque off: the arm was moved by hand
    bank.set_torque(0, True, 0.3)
    bank.update(np.array([0.3]), np.array([0.0]), DT)
    assert bank.p_ref[0] == pytest.approx(0.3, abs=0.01)


# --------------------------------------------------------------------------- step response on the World
# Top speed of a large step (no profile limit: Goal Speed 0 / Profile Velocity 0), unloaded and
# against a constant load. Unloaded figures: STS3215 at 12 V measured ~46 rpm with no load on a
# bench (TheRobotStudio/SO-ARM100 issue 134); XL330-M288 103 rpm at 5 V and XL430-W250 57 rpm at
# 11.1 V (ROBOTIS e-Manual, as MOTORS quotes them).
BENCH_RPM = {"sts3215": 46.0}
STEP_JOINTS = [("so101", "wrist_roll"), ("koch", "wrist_roll"), ("koch", "shoulder_pan")]


def _top_speed(arm: str, joint: str, load_fraction: float):
    """(top speed [rad/s], the servo's MotorSpec) of a step of ``joint`` against ``load_fraction`` of stall."""
    from armctl.sim.world import World

    w = World.from_arm(arm, keyframe="rest")
    i = w.joint_names.index(joint)
    q = w.snapshot().q.copy()
    for k in range(w.n):  # every servo holds the arm; the one under test steps
        w.command(k, goal=float(q[k]), torque_enabled=True, profile_velocity=0.0, profile_acceleration=0.0)
    w.step(0.3)
    spec = w.specs[i]
    lo, hi = w.joint_range[i]
    goal = hi - 0.2 if q[i] < 0.5 * (lo + hi) else lo + 0.2
    sign = math.copysign(1.0, goal - q[i])
    w.set_external_torque(i, -sign * load_fraction * spec.stall_torque)  # opposes the motion
    w.command(i, goal=float(goal))
    top = 0.0
    for _ in range(round(1.5 / w.timestep)):
        w.step(w.timestep)
        top = max(top, sign * float(w.snapshot().qd[i]))
    return top, spec


@pytest.mark.parametrize("arm,joint", STEP_JOINTS)
def test_unloaded_step_reaches_the_measured_no_load_speed(arm: str, joint: str):
    """Unloaded: within 10 % of the bench figure (STS3215) or the e-Manual's no-load speed (XL330/XL430)."""
    top, spec = _top_speed(arm, joint, 0.0)
    expected = BENCH_RPM[spec.key] * 2 * math.pi / 60 if spec.key in BENCH_RPM else spec.no_load_speed
    assert top == pytest.approx(expected, rel=0.10), f"{arm} {joint} ({spec.key}): {top * 60 / (2 * math.pi):.1f} rpm"


@pytest.mark.parametrize("arm,joint", STEP_JOINTS)
def test_loaded_step_is_no_faster_than_the_torque_speed_line(arm: str, joint: str):
    """Against 40 % of stall: at or below the datasheet line through stall torque and no-load speed
    (no rated-load speed is published for these servos; a DC motor's rated point lies on that line)."""
    top, spec = _top_speed(arm, joint, 0.4)
    line = spec.no_load_speed * (1.0 - 0.4)
    assert 0.8 * line <= top <= line * 1.01, f"{arm} {joint}: {top:.2f} rad/s, line {line:.2f} rad/s"

# ------------------------------------------------------------------ issue 12: Dynamixel protections from registers
class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_bus_watchdog_stops_the_servo_where_it_is_after_the_host_goes_quiet():
    """e-Manual "Bus Watchdog(98)": armed with torque on, no packet for longer than the set time -> stop
    (profile as if 0: hold where it is); fed by every packet; only 0 clears it."""
    bank = ServoBank.single("xl430-w250")
    clock = bank.clock = FakeClock()
    bank.reset([0.0])
    bank.set_torque(0, True, 0.0)
    bank.set_profile(0, velocity=1.0)
    bank.set_goal(0, 1.0)
    bank.set_watchdog(0, 0.1)
    q = np.zeros(1)
    for k in range(300):  # 0.3 s of streaming: packets every 10 ms
        clock.t += DT
        if k % 10 == 0:
            bank.feed_watchdog(0)
        bank.update(q, np.zeros(1), DT)
        q = bank.p_ref.copy()  # a perfect joint that follows the trajectory
    assert not bank.watchdog_tripped[0] and q[0] == pytest.approx(0.3, abs=0.01)
    for _ in range(150):  # the host goes quiet
        clock.t += DT
        bank.update(q, np.zeros(1), DT)
        q = bank.p_ref.copy()
    assert bank.watchdog_tripped[0]
    assert q[0] == pytest.approx(0.4, abs=0.01)  # moved on for 0.1 s, then held
    assert bank.goal[0] == pytest.approx(q[0])
    bank.set_watchdog(0, 0.0)
    assert not bank.watchdog_tripped[0]


def test_effort_limit_bounds_the_torque_at_any_speed_where_a_duty_limit_fades():
    bank = ServoBank.single("xl330-m288")
    spec = motor_spec("xl330-m288")
    bank.reset([0.0])
    bank.set_torque(0, True, 0.0)
    bank.set_goal(0, 3.0)  # far: the position loop asks for all it can
    bank.set_effort_limit(0, 0.2)
    fast = np.array([0.5 * spec.no_load_speed])
    out = bank.update(np.zeros(1), fast, DT)
    assert out.effort[0] == pytest.approx(0.2 * spec.stall_torque)
    assert out.current[0] == pytest.approx(0.2 * spec.stall_current)
    bank.set_effort_limit(0, 1.0)
    bank.set_torque_limit(0, 0.2)
    out = bank.update(np.zeros(1), 0.4 * fast, DT)
    assert out.effort[0] == pytest.approx(0.0, abs=1e-9)  # duty 0.2 at a fifth of the no-load speed: none left


def test_temperature_and_voltage_limits_are_settable():
    bank = ServoBank.single("xl430-w250")
    bank.reset([0.0])
    bank.set_voltage_limits(0, 12.0, 14.0)  # the 11.1 V supply is now too low
    bank.set_temperature_limit(0, 20.0)  # below ambient
    bank.update(np.zeros(1), np.zeros(1), DT)
    assert error_words(int(bank.errors[0])) == {"input_voltage", "overheating"}
