"""``armctl teleop``: a leader arm moved by hand drives the follower, over two ``armctl sim-bus``.

The leader's joints are moved by the leader bus's own hand (``hand_hold`` on its control channel, the
hand ``armctl sim-bus --hand`` gives a user: the limp arm held and pushed through the physics), and
the follower is judged from its bus's physics: its tip against the leader's, both by forward
kinematics of the physics joint angles in each arm's base frame.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from armctl.controller.arm import Arm
from armctl.controller.target import Target
from armctl.sim.launch import BusHandle, start_bus
from benchmarks.armctl_cli import TipFK, popen_armctl, run_armctl

STEADY = 5e-3  # [m] the follower's tip from the leader's, in steady state (issue 14's goal)
# Where the hand takes the Koch leader's tip [m]: inside both arms' reach (the Koch's home, folded at
# x 0.105 m, is closer to the base than the SO-101 can fold: there the follower holds the closest point).
LEADER_TIPS = ((0.18, 0.03, 0.12), (0.20, -0.04, 0.10))


def hold(bus: BusHandle, q: np.ndarray, duration: float) -> None:
    """The leader bus's hand moves the limp arm to ``q`` (arm.toml order [rad]) over ``duration`` [s]."""
    bus.request("hand_hold", q=np.asarray(q, dtype=float).tolist(), duration=float(duration))


def leader_pose(tip: tuple[float, float, float]) -> np.ndarray:
    """The Koch's joints (arm.toml order [rad]) with its tip at ``tip``, from home (test setup: where to push it)."""
    koch = Arm.load("koch")
    home = koch.config.keyframe("home")
    result, _ = koch.solve(Target(np.array(tip)), koch.chain_q(home))
    assert result.success, tip
    return koch.bus_q(result.q, home)


def steady_distance(leader: BusHandle, follower: BusHandle, fk_leader: TipFK, fk_follower: TipFK,
                    settle: float, window: float = 1.0) -> float:
    """The largest tip distance [m] over ``window`` seconds, after waiting ``settle`` seconds."""
    time.sleep(settle)
    worst, end = 0.0, time.monotonic() + window
    while time.monotonic() < end:
        worst = max(worst, float(np.linalg.norm(fk_leader(leader.truth()["q"]) - fk_follower(follower.truth()["q"]))))
        time.sleep(0.1)
    return worst


def test_a_koch_leader_drives_an_so101_follower_by_its_tip(tmp_path: Path) -> None:
    """``armctl teleop --leader LP --leader-arm koch --port FP --arm so101``: the hand moves the Koch
    leader to two poses (LEADER_TIPS); in steady state the SO-101's tip is within 5 mm of the leader's (each in its
    own base frame), measured on both buses' physics; the command stops after ``--duration`` with exit 0
    and the follower held."""
    cfg = tmp_path / "c.toml"
    fk_leader, fk_follower = TipFK("koch"), TipFK("so101")
    first, second = (leader_pose(p) for p in LEADER_TIPS)
    with start_bus("koch", keyframe="home") as leader, start_bus("so101", keyframe="home") as follower:
        hold(leader, first, 1.0)
        r = run_armctl("go", "home", "--port", follower.port, "--arm", "so101", config=cfg)
        assert r.returncode == 0, r.stderr
        p = popen_armctl("teleop", "--leader", leader.port, "--leader-arm", "koch", "--port", follower.port,
                         "--arm", "so101", "--duration", "12", "--json", config=cfg)
        try:
            distances = [steady_distance(leader, follower, fk_leader, fk_follower, settle=3.0)]
            hold(leader, second, 1.0)
            distances.append(steady_distance(leader, follower, fk_leader, fk_follower, settle=3.0))
            moved = float(np.linalg.norm(fk_leader(leader.truth()["q"]) - fk_leader(first)))
            out, err = p.communicate(timeout=60)
        finally:
            if p.poll() is None:
                p.kill()
        assert p.returncode == 0, err
        report = json.loads(out)
        assert bus_torque_on(follower)
    assert moved > 0.02, moved  # the hand did move the leader's tip
    assert not report["mirrored"] and report["leader"] == "koch", report
    assert max(distances) < STEADY, distances


def bus_torque_on(bus: BusHandle) -> bool:
    return all(bus.truth()["torque_enabled"])
