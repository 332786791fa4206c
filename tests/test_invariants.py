"""Invariants on the wire, property-tested: goals inside the calibrated limits, steps within max_step.

Each example starts a virtual bus with random factory zeros and mount signs,
writes a matching user calibration with randomly narrowed limits, moves the
arm from its rest pose to a random target through the real driver and loop
while random faults hit the bus, and then reads the bus's goal log (every
Goal Position a servo received, raw and as the physics angle it means):

- every goal decodes (raw ticks through the calibration, and as physics)
  to an angle inside the calibrated limits (half a tick of rounding);
- per servo, consecutive goals differ by at most the loop's max_step (one tick
  of rounding), the torque-on goal included; the only exception is the hold
  written after a fault, which moves the goal onto where the joint is.

Faults are kept to those that do not hide goals from a servo that then carries
on (a lost sync write would make the next goal look like a double step).
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from armctl.controller.arm import Arm, RefusedError, UnreachableError
from armctl.controller.target import Target
from armctl.controller.config import load_arm
from armctl.controller.userconfig import Settings, write_user_config
from armctl.controller.loop import run as run_loop
from armctl.drivers.base import ExitPolicy, RetryPolicy
from armctl.models.errors import ArmError, LimitError
from armctl.sim.launch import BusHandle, start_bus

TICK = 2 * math.pi / 4096
MAX_STEP = 0.05  # [rad] the loop's default per-tick step limit
LOADED_RETRY = RetryPolicy(attempts=4, budget=0.3)  # a shared two-core machine stalls the bus now and then
# target boxes [m] in front of each arm, clear of the table (a target there is refused: nothing to check)
BOXES = {"so101": ([0.12, -0.2, 0.06], [0.3, 0.2, 0.28]), "koch": ([0.08, -0.1, 0.05], [0.2, 0.1, 0.18])}
CONFIGS = {name: load_arm(name) for name in BOXES}


def resting(handle: BusHandle) -> np.ndarray:
    """The pose the limp arm comes to rest in [rad] (it starts from its keyframe at zero speed)."""
    truth = handle.wait_until(lambda t: t["t"] > 0.3 and max(map(abs, t["qd"])) < 0.01, timeout=10.0)
    return np.array(truth["q"])


def calibrate(handle: BusHandle, arm: str, narrow: list[tuple[float, float]], path: Path) -> Arm:
    """A user calibration matching the bus, limits narrowed by fractions of the model range
    (never past the pose the arm rests in, so torque can come on)."""
    config = CONFIGS[arm]
    rest = resting(handle)
    cal = {}
    for k, (j, (a, b)) in enumerate(zip(config.joints, narrow)):
        reg = handle.request("registers", joint=j.name)
        span = j.upper - j.lower
        cal[j.name] = {
            "zero_ticks": int(round(reg["factory_zero"])),
            "direction": int(reg["mount_sign"]),
            "lower": max(j.lower, min(j.lower + a * span, rest[k] - 0.03)),
            "upper": min(j.upper, max(j.upper - b * span, rest[k] + 0.03)),
        }
    write_user_config(path, config.name, cal, Settings(exit_policy=ExitPolicy.HOLD))
    return Arm.load(arm, path)


def wire_problems(arm: Arm, goals: list[dict], hold: dict[int, tuple[float, float]] | None) -> list[str]:
    """Goals outside the calibrated limits, and steps over max_step (``hold``: servo id -> (previous goal,
    where the hold may go) for the one hold write a fault allows)."""
    specs = {s.id: s for s in arm.specs}
    problems = []
    last: dict[int, float] = {}
    final = {}
    for k, g in enumerate(goals):
        final[g["servo_id"]] = k
    for k, g in enumerate(goals):
        s = specs[g["servo_id"]]
        lo, hi = s.calibration.lower - 0.5 * TICK - 1e-9, s.calibration.upper + 0.5 * TICK + 1e-9
        for what, q in (("decoded", s.calibration.ticks_to_rad(g["raw"])), ("physics", g["q"])):
            if not lo <= q <= hi:
                problems.append(f"{s.joint}: {what} goal {q:.4f} outside [{lo:.4f}, {hi:.4f}]")
        prev = last.get(s.id)
        if prev is not None and abs(g["q"] - prev) > MAX_STEP + TICK:
            exempt = hold is not None and k == final[s.id] and s.id in hold
            if exempt:  # the hold goes from the previous goal towards where the joint is, no further
                a, b = sorted(hold[s.id])
                if not a - 2 * TICK <= g["q"] <= b + 2 * TICK:
                    problems.append(f"{s.joint}: hold goal {g['q']:.4f} beyond [{a:.4f}, {b:.4f}]")
            else:
                problems.append(f"{s.joint}: goal step {g['q'] - prev:+.4f} rad at goal {k}")
        last[s.id] = g["q"]
    return problems


# ------------------------------------------------------------------ strategies
@st.composite
def faults(draw) -> list[str]:
    out = []
    for _ in range(draw(st.integers(0, 2))):
        kind = draw(st.sampled_from(["drop", "corrupt", "truncate", "late", "stray", "delay", "silent", "hwerror"]))
        sid = draw(st.integers(1, 6))
        seed = draw(st.integers(0, 99))
        if kind == "silent":  # for good: the move must stop
            out.append(f"silent:id={sid}:after={draw(st.sampled_from([0.3, 0.8, 1.5]))}")
        elif kind == "hwerror":
            error = draw(st.sampled_from(["overload", "overheating", "input_voltage"]))
            out.append(f"hwerror:id={sid}:after={draw(st.sampled_from([0.3, 0.8]))}:error={error}")
        else:
            p = draw(st.sampled_from([0.005, 0.02, 0.05]))
            who = draw(st.sampled_from([f":id={sid}", ""]))
            out.append(f"{kind}:p={p}{who}:seed={seed}")
    return out


@st.composite
def scenarios(draw) -> tuple[str, int, list[tuple[float, float]], np.ndarray, list[str]]:
    arm = draw(st.sampled_from(sorted(BOXES)))
    seed = draw(st.integers(0, 10_000))
    narrow = draw(st.lists(st.tuples(st.floats(0.0, 0.3), st.floats(0.0, 0.3)), min_size=6, max_size=6))
    lo, hi = BOXES[arm]
    target = np.array([draw(st.floats(a, b)) for a, b in zip(lo, hi)])
    return arm, seed, narrow, target, draw(faults())


# No shrinking: every example is a few seconds of physics, and the failure message names the scenario.
@settings(max_examples=10, deadline=None, derandomize=True, phases=[Phase.explicit, Phase.generate],
          suppress_health_check=[HealthCheck.too_slow])
@given(scenario=scenarios())
def test_goals_on_the_wire_stay_inside_the_limits_and_within_max_step(scenario, tmp_path_factory) -> None:
    arm_name, seed, narrow, target, spec = scenario
    path = tmp_path_factory.mktemp("inv") / "user.toml"
    with start_bus(arm_name, factory_zeros="random", seed=seed) as handle:
        arm = calibrate(handle, arm_name, narrow, path)
        bus = arm.open_bus(handle.port)
        bus.retry_policy = LOADED_RETRY
        hold = None
        outcome = "reached"
        with bus:
            try:
                plan = arm.plan(Target.parse(target), bus.read_positions())
            except (UnreachableError, RefusedError) as e:
                plan, outcome = None, f"{type(e).__name__} ({str(e)[:60]})"
            if plan is not None:
                bus.torque(True)
                for f in spec:
                    handle.inject(f)
                try:
                    report = run_loop(bus, plan.trajectory, goal_offset=arm.sag_offset, max_step=MAX_STEP)
                    outcome = "reached" if report.reached else "not reached"
                except ArmError as e:
                    outcome = type(e).__name__
                    handle.clear()
                    r = getattr(e, "report", None)
                    # the loop wrote a hold: after a fault the fresh joints stop where they are (a silent servo's
                    # CommError too: its joint keeps the plan's position, the others hold where they stand)
                    if r is not None and r.cycles:
                        h = np.clip(r.final_positions + r.trim + arm.sag_offset(r.final_positions), bus.lower, bus.upper)
                        prev = r.history.commanded[-1]
                        hold = {s.id: (float(prev[i]), float(h[i])) for i, s in enumerate(arm.specs)}
        goals = handle.goals()
    problems = wire_problems(arm, goals, hold)
    print(f"{arm_name} seed {seed} faults {spec}: {outcome}, {len(goals)} goals checked")
    assert problems == [], f"{arm_name} seed {seed} target {target} faults {spec} ({outcome}): {problems[:5]}"


# ------------------------------------------------------------------ torque on outside the limits
@pytest.mark.parametrize("arm", sorted(BOXES))
def test_torque_on_refuses_a_joint_resting_outside_its_limits(arm: str, tmp_path: Path) -> None:
    """Regression: torque on snapped such a joint onto its nearest limit at full servo speed."""
    with start_bus(arm) as handle:
        rest = resting(handle)
        config = CONFIGS[arm]
        k = config.joint_names.index("elbow_flex")
        elbow = config.joints[k]
        # the calibrated range stops 0.2 rad short of where the elbow rests
        if rest[k] > 0:
            cal = {"elbow_flex": {"lower": elbow.lower, "upper": rest[k] - 0.2}}
        else:
            cal = {"elbow_flex": {"lower": rest[k] + 0.2, "upper": elbow.upper}}
        write_user_config(tmp_path / "user.toml", config.name, cal)
        bus = Arm.load(arm, tmp_path / "user.toml").open_bus(handle.port)
        with bus:
            with pytest.raises(LimitError, match=r"'elbow_flex' \(id 3\) rests at .* outside its limits"):
                bus.torque(True)
        time.sleep(0.1)
        assert handle.goals() == [] and not any(handle.truth()["torque_enabled"])
