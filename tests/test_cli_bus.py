"""``armctl`` against the virtual servo bus (``armctl sim-bus``), in subprocesses, as a user runs it.

Positions are judged from the virtual arm's physics (``bus.truth()`` joint
angles through the arm's forward kinematics), never from what armctl or the
servos report; "nothing sent" is judged from the bus's goal log.
SO-101: Feetech STS3215 at 1 Mbit/s; Koch: Dynamixel Protocol 2.0.
"""

from __future__ import annotations

import json
import queue
import re
import threading
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest

from benchmarks.armctl_cli import TipFK, popen_armctl, run_armctl
from clihelp import Hand, distance_to_segment
from armctl.sim.launch import start_bus

VENDOR = {"so101": "feetech", "koch": "dynamixel"}
TARGETS = {"so101": (0.22, 0.05, 0.12), "koch": (0.13, 0.03, 0.07)}


def one_line(text: str) -> str:
    lines = [ln for ln in text.splitlines() if ln.strip()]
    assert len(lines) == 1, f"expected one line, got {lines!r}"
    return lines[0]


# ------------------------------------------------------------------ move / where
@pytest.mark.parametrize("arm", ["so101", "koch"])
def test_move_reaches_target_in_physics_and_where_agrees(arm: str, tmp_path: Path) -> None:
    fk = TipFK(arm)
    target = np.array(TARGETS[arm])
    with start_bus(arm) as bus:
        r = run_armctl("move", *map(str, target), "--port", bus.port, "--arm", arm, config=tmp_path / "none.toml")
        assert r.returncode == 0, r.stderr
        assert "done in" in r.stdout and "\r" not in r.stdout  # plain lines when not on a terminal
        time.sleep(0.2)
        q_true = bus.q()
        assert np.linalg.norm(fk(q_true) - target) < 0.002

        w = run_armctl("where", "--port", bus.port, "--arm", arm, "--json", config=tmp_path / "none.toml")
        assert w.returncode == 0, w.stderr
        report = json.loads(w.stdout)
        q_true = bus.q()
        q_where = np.array([report["joints"][j] for j in fk.config.joint_names])
        assert np.max(np.abs(q_where - q_true)) < np.radians(0.5)
        assert np.linalg.norm(np.array(report["tip"]) - fk(q_true)) < 0.001


def test_linear_move_stays_on_the_line_in_physics(tmp_path: Path) -> None:
    fk = TipFK("so101")
    a, b = np.array([0.2, -0.06, 0.12]), np.array([0.21, 0.07, 0.18])
    with start_bus("so101") as bus:
        r = run_armctl("move", *map(str, a), "--port", bus.port, config=tmp_path / "none.toml")
        assert r.returncode == 0, r.stderr
        time.sleep(0.2)
        start = fk(bus.q())
        tips: list[np.ndarray] = []
        done = threading.Event()

        def poll() -> None:
            while not done.is_set():
                tips.append(fk(bus.truth()["q"]))
                time.sleep(0.005)

        t = threading.Thread(target=poll, daemon=True)
        t.start()
        try:
            r = run_armctl("move", *map(str, b), "--linear", "--port", bus.port, config=tmp_path / "none.toml")
        finally:
            done.set()
            t.join()
        assert r.returncode == 0, r.stderr
        assert len(tips) > 50
        off = max(distance_to_segment(p, start, b) for p in tips)
        assert off < 0.002, f"the tip left the line by {off * 1000:.2f} mm"
        assert np.linalg.norm(fk(bus.q()) - b) < 0.002


def test_unreachable_target_exits_1_with_the_distance_and_sends_no_goal(tmp_path: Path) -> None:
    with start_bus("so101") as bus:
        r = run_armctl("move", "0.5", "0", "0.15", "--port", bus.port, config=tmp_path / "none.toml")
        assert r.returncode == 1
        line = one_line(r.stderr)
        m = re.search(r"closest reachable point is ([0-9.]+) mm", line)
        assert m and float(m.group(1)) > 10.0, line
        assert bus.goals() == []


def test_latency_timer_warning_on_a_port(tmp_path: Path) -> None:
    with start_bus("so101") as bus:
        sysfs = tmp_path / "sysfs"
        tty = sysfs / Path(bus.port).name
        tty.mkdir(parents=True)
        (tty / "latency_timer").write_text("16\n")
        r = run_armctl("where", "--port", bus.port, config=tmp_path / "none.toml", env={"ARMCTL_USB_SYSFS": str(sysfs)})
        assert r.returncode == 0, r.stderr
        assert "latency timer" in one_line(r.stderr) and "16 ms" in r.stderr
        (tty / "latency_timer").write_text("1\n")
        r = run_armctl("where", "--port", bus.port, config=tmp_path / "none.toml", env={"ARMCTL_USB_SYSFS": str(sysfs)})
        assert r.returncode == 0 and r.stderr == ""


# ------------------------------------------------------------------ scan / setup-servo
def scan(port: str, tmp_path: Path, *extra: str) -> list[dict]:
    r = run_armctl("scan", "--port", port, "--json", *extra, config=tmp_path / "none.toml")
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)["servos"]


# ``armctl scan`` pings each id once with a short reply wait (about 7 ms on a pty) and asks slowly only where
# a servo answered: a virtual bus starved by the parallel workers missed the one servo of the setup-servo
# test in CI. Judged on the bus's timing, these run with the serial tests (tests/conftest.py).
@pytest.mark.serial
@pytest.mark.parametrize("arm,baud", [("so101", None), ("koch", 57_600), ("so101", 500_000)])
def test_scan_finds_every_servo_at_its_baud(arm: str, baud: int | None, tmp_path: Path) -> None:
    with start_bus(arm, baud=baud) as bus:
        expected_baud = baud or 1_000_000
        found = scan(bus.port, tmp_path, "--vendor", VENDOR[arm]) if baud != 57_600 else scan(bus.port, tmp_path)
        assert [(s["id"], s["baud"], s["vendor"]) for s in found] == [(i, expected_baud, VENDOR[arm]) for i in range(1, 7)]
        models = {s["model"] for s in found}
        assert models == ({"sts3215"} if arm == "so101" else {"xl430-w250", "xl330-m288"})


@pytest.mark.serial
@pytest.mark.parametrize("arm,joint,baud", [("so101", "elbow_flex", 500_000), ("koch", "wrist_flex", 1_000_000)])
def test_setup_servo_gives_a_new_servo_its_id_and_baud(arm: str, joint: str, baud: int, tmp_path: Path) -> None:
    with start_bus(arm, servos=[joint], factory_new=[joint]) as bus:
        assert bus.ids == [1]
        r = run_armctl("setup-servo", "--port", bus.port, "--arm", arm, "--joint", joint, "--baud", str(baud),
                       config=tmp_path / "none.toml")
        assert r.returncode == 0, r.stderr
        new_id = {"elbow_flex": 3, "wrist_flex": 4}[joint]
        assert f"as id {new_id} at {baud} baud" in r.stdout
        found = scan(bus.port, tmp_path, "--vendor", VENDOR[arm])
        assert [(s["id"], s["baud"]) for s in found] == [(new_id, baud)]
        bus.power_cycle()  # kept over a power cycle: Dynamixel EEPROM always, Feetech as written with Lock = 0
        assert [(s["id"], s["baud"]) for s in scan(bus.port, tmp_path, "--vendor", VENDOR[arm])] == [(new_id, baud)]


def test_setup_servo_refuses_when_several_servos_answer(tmp_path: Path) -> None:
    with start_bus("so101", servos=["wrist_flex", "wrist_roll"]) as bus:
        r = run_armctl("setup-servo", "--port", bus.port, "--id", "7", config=tmp_path / "none.toml")
        assert r.returncode == 1
        line = one_line([ln for ln in r.stderr.splitlines()][-1])
        assert "id 4" in line and "id 5" in line and "connect only" in line
        assert bus.request("ping")["ids"] == [4, 5]


# ------------------------------------------------------------------ calibrate
def _lines(proc) -> "queue.Queue[str | None]":
    q: queue.Queue[str | None] = queue.Queue()

    def read() -> None:
        for line in proc.stdout:
            q.put(line.rstrip("\n"))
        q.put(None)

    threading.Thread(target=read, daemon=True).start()
    return q


def calibrate_by_hand(bus, arm: str, out: Path, *flags: str) -> tuple[Hand, list[str], dict]:
    """Run ``armctl calibrate`` with a virtual hand answering every prompt; returns the hand (still
    holding the arm), the output lines and the written calibration."""
    hand = Hand(bus, arm)
    hand.start()
    hand.move_to(np.zeros(len(hand.names)), 0.6)
    lower = np.array([-0.5, -0.4, -0.4, -0.4, -0.5, -0.1])
    upper = np.array([0.5, 0.3, 0.3, 0.3, 0.5, 0.5])
    proc = popen_armctl("calibrate", "--port", bus.port, "--arm", arm, "--out", str(out), *flags,
                        config=out.parent / "none.toml")
    lines = _lines(proc)
    seen: list[str] = []
    try:
        while True:
            line = lines.get(timeout=30)
            if line is None:
                break
            seen.append(line)
            if "press Enter" not in line:
                continue
            if "zero pose" in " ".join(seen[-12:]) and "Hold it there" in line:
                hand.wait_settled(0.005)
            elif "positive direction" in line:
                i = next(k for k, j in enumerate(hand.names) if line.startswith(f"Move {j} "))
                goal = hand.target()
                goal[i] += 0.25
                hand.move_to(goal, 0.25)
                end = time.monotonic() + 5
                while hand.q[i] < goal[i] - 0.08 and time.monotonic() < end:
                    time.sleep(0.01)
            elif "both of its ends" in line:
                hand.reset_extremes()
                hand.move_to(lower, 0.5)
                time.sleep(0.8)
                hand.move_to(upper, 0.8)
                time.sleep(1.1)
                hand.move_to(np.zeros(len(hand.names)), 0.5)
                hand.wait_settled(0.01)
            proc.stdin.write("\n")
            proc.stdin.flush()
        rc = proc.wait(timeout=30)
        err = proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
    assert rc == 0, f"{err}\n" + "\n".join(seen)
    with open(out, "rb") as f:
        written = tomllib.load(f)
    return hand, seen, written


def test_calibrate_so101_with_directions_and_ranges_then_where_matches_physics(tmp_path: Path) -> None:
    out = tmp_path / "so101.toml"
    with start_bus("so101", factory_zeros="random", seed=11, keyframe="home") as bus:
        hand, seen, written = calibrate_by_hand(bus, "so101", out, "--directions")
        try:
            cal = written["calibration"]
            names = hand.names
            for name in names:
                reg = bus.request("registers", joint=name)
                assert abs(cal[name]["zero_ticks"] - reg["factory_zero"]) <= 4, name
                assert cal[name]["direction"] == reg["mount_sign"], name
            lows = np.array([cal[n]["lower"] for n in names])
            highs = np.array([cal[n]["upper"] for n in names])
            assert np.max(np.abs(lows - hand.low)) < np.radians(1.5)
            assert np.max(np.abs(highs - hand.high)) < np.radians(1.5)
            hand.move_to([0.1, -0.2, 0.3, 0.2, -0.3, 0.2], 0.6)  # somewhere else than the zero pose
            hand.wait_settled(0.01)
            r = run_armctl("where", "--port", bus.port, "--json", config=out)
            assert r.returncode == 0, r.stderr
            q_where = np.array([json.loads(r.stdout)["joints"][n] for n in names])
            assert np.max(np.abs(q_where - bus.q())) < np.radians(1.0)
        finally:
            hand.stop()


def test_calibrate_koch_zero_pose_only_then_where_matches_physics(tmp_path: Path) -> None:
    out = tmp_path / "koch.toml"
    # a seed whose mount signs all match arm.toml's directions: the zero step alone calibrates it
    seed = _seed_with_nominal_signs("koch")
    with start_bus("koch", factory_zeros="random", seed=seed, keyframe="home") as bus:
        hand, seen, written = calibrate_by_hand(bus, "koch", out, "--no-ranges")
        try:
            assert any("upper arm vertical" in ln for ln in seen)  # the zero pose is described
            cal = written["calibration"]
            assert all("lower" not in cal[n] for n in hand.names)  # the model's limits are kept
            hand.move_to([-0.2, 0.2, -0.3, 0.3, 0.4, 0.1], 0.6)
            hand.wait_settled(0.01)
            r = run_armctl("where", "--port", bus.port, "--arm", "koch", "--json", config=out)
            assert r.returncode == 0, r.stderr
            q_where = np.array([json.loads(r.stdout)["joints"][n] for n in hand.names])
            assert np.max(np.abs(q_where - bus.q())) < np.radians(1.0)
        finally:
            hand.stop()


def _seed_with_nominal_signs(arm: str) -> int:
    """A seed for ``--factory-zeros random`` that gives every servo of ``arm`` its arm.toml direction."""
    import armctl.sim.bus as simbus
    from armctl.sim.tables import table
    from armctl.sim.world import World

    entry = simbus.load_arm(arm)
    ranges = np.asarray(World(entry.mjcf, [j.name for j in entry.joints], [j.servo for j in entry.joints]).joint_range)
    tables = [table(j.servo) for j in entry.joints]
    for seed in range(1000):
        zeros = simbus.random_zeros(ranges, [t.ticks_per_turn for t in tables], [t.position_max for t in tables],
                                    [j.travel_per_turn for j in entry.joints], seed)
        if all(sign == j.direction for (_, sign), j in zip(zeros, entry.joints)):
            return seed
    raise AssertionError("no such seed")


# ------------------------------------------------------------------ torque off: the arm falls
# The arm is let go with its tip where this pose puts it (higher and nearer than home's): from
# home itself the fixed jaw meets the table after ~13 deg, with or without the motor's damping.
RAISED = (0.0, 0.0, -1.0, 0.785398, 0.0, 0.0)


def test_torque_off_the_so101_falls(tmp_path: Path) -> None:
    """``armctl move X Y Z --port P --arm so101`` then ``armctl torque off --port P --arm so101``.

    With the driver off an STS3215 is a free, back-drivable shaft: only gear
    friction is left, and no published figure of it holds the SO-101's
    links: an unsupported joint turns at least 30 deg within 0.5 s of
    simulated time after the torque went off (issue 12, section 1, asks
    for 1 s). Judged from the physics: the truth's clock and joint angles.
    A motor kept shorted (0.60 N·m·s/rad of back-EMF braking) lets the
    joints creep only ~15 deg in that time.
    """
    cfg = tmp_path / "none.toml"
    target = TipFK("so101")(RAISED)
    with start_bus("so101", keyframe="home") as bus:
        r = run_armctl("move", *map(str, target), "--port", bus.port, "--arm", "so101", config=cfg)
        assert r.returncode == 0, r.stderr
        bus.wait_until(lambda t: all(t["torque_enabled"]) and not any(t["moving"]), timeout=5.0)
        samples: list[dict] = []
        halt = threading.Event()

        def watch() -> None:
            while not halt.is_set():
                samples.append(bus.truth())
                time.sleep(0.005)

        watcher = threading.Thread(target=watch, daemon=True)
        watcher.start()
        try:
            r = run_armctl("torque", "off", "--port", bus.port, "--arm", "so101", config=cfg)
            assert r.returncode == 0, r.stderr
            t_end = bus.wait_until(lambda t: not any(t["torque_enabled"]), timeout=5.0)["t"] + 1.5
            bus.wait_until(lambda t: t["t"] >= t_end, timeout=10.0)
        finally:
            halt.set()
            watcher.join(timeout=2.0)
    on = [s for s in samples if all(s["torque_enabled"])]
    off = [s for s in samples if not any(s["torque_enabled"])]
    assert on and off, "the watch saw the torque on, then off"
    held, t_off = np.array(on[-1]["q"]), off[0]["t"]
    within = [s for s in off if s["t"] <= t_off + 0.5]
    turned = np.max([np.abs(np.array(s["q"]) - held) for s in within], axis=0)
    assert np.max(turned) >= np.radians(30.0), f"largest turn within 0.5 s: {np.degrees(turned).round(1)} deg"
