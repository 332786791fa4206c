"""``armctl sim-bus`` takes its documented options, as README shows them, from outside the repository.

Each option's effect is judged from the wire (``armctl scan`` / an SDK ping
through the port), the bus's control channel (servo registers, physics
truth), never from the bus's own printout alone. Bad options and bad fault
specs are one line on stderr and exit 2, before anything serves.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from benchmarks.armctl_cli import armctl_command, armctl_env, run_armctl
from clihelp import Hand
from armctl.sim.launch import start_bus

OPTIONS = ("--arm", "--real-time-factor", "--factory-zeros", "--seed", "--link", "--wire-timing", "--usb-latency-ms", "--goal-log",
           "--control", "--fault", "--hand", "--baud", "--servos", "--factory-new", "--keyframe", "--exit-on-stdin-eof")


def one_line(text: str) -> str:
    lines = [ln for ln in text.splitlines() if ln.strip()]
    assert len(lines) == 1, f"expected one line, got {lines!r}"
    return lines[0]


def scan(port: str, vendor: str, tmp_path: Path, *bauds: int) -> list[dict]:
    """``armctl scan --port P --vendor V [--bauds ...] --json``: what answers on the wire."""
    args = ["scan", "--port", port, "--vendor", vendor, "--json"] + (["--bauds", *map(str, bauds)] if bauds else [])
    r = run_armctl(*args, config=tmp_path / "none.toml")
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)["servos"]


def test_help_lists_every_option_and_the_hand_commands(tmp_path: Path) -> None:
    """``armctl sim-bus --help`` (exit 0) lists every option of the bus and how to pose the arm by hand."""
    r = run_armctl("sim-bus", "--help", config=tmp_path / "none.toml")
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("usage: armctl sim-bus")
    for option in OPTIONS:
        assert option in r.stdout, option
    for command in ("zero", "JOINT ANGLE", "sweep", "let go"):
        assert command in r.stdout, command


def test_koch_with_random_zeros_and_wire_timing_prints_the_port_first_and_serves(tmp_path: Path) -> None:
    """``armctl sim-bus --arm koch --factory-zeros random --wire-timing`` prints the port first; then
    ``armctl scan --port P --vendor dynamixel`` finds the six servos, and Ctrl-C ends it cleanly (exit 0)."""
    proc = subprocess.Popen(armctl_command("sim-bus", "--arm", "koch", "--factory-zeros", "random", "--wire-timing"),
                            cwd=str(tmp_path), env=armctl_env(tmp_path / "none.toml"), stdin=subprocess.DEVNULL,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        port = proc.stdout.readline().strip()
        assert re.fullmatch(r"/dev/pts/\d+", port), port
        found = scan(port, "dynamixel", tmp_path)
        assert [(s["id"], s["baud"]) for s in found] == [(i, 1_000_000) for i in range(1, 7)]
        assert [s["model"] for s in found] == ["xl430-w250"] * 2 + ["xl330-m288"] * 4
    finally:
        proc.send_signal(signal.SIGINT)
        rc = proc.wait(timeout=15)
    assert rc == 0, proc.stderr.read() if proc.stderr else ""


def test_servos_baud_link_and_fault_take_effect_on_the_wire(tmp_path: Path) -> None:
    """``armctl sim-bus --servos shoulder_pan,elbow_flex,wrist_flex --baud 500000 --link L --fault silent:id=4``:
    through the link, only servos 1 and 3 answer (2, 5, 6 are not connected; 4 is connected but silent),
    at 500000 baud and at no other rate."""
    link = tmp_path / "so101-port"
    with start_bus("so101", servos=["shoulder_pan", "elbow_flex", "wrist_flex"], baud=500_000,
                   faults=["silent:id=4"], extra_args=["--link", str(link)]) as bus:
        assert link.is_symlink() and os.path.realpath(link) == bus.port
        assert bus.ids == [1, 3, 4]  # connected, as the control channel sees them
        found = scan(str(link), "feetech", tmp_path, 500_000, 1_000_000)
        assert [(s["id"], s["baud"]) for s in found] == [(1, 500_000), (3, 500_000)]
        assert bus.registers(4)  # the silent servo is there, it just does not answer
    assert not link.exists()  # the link goes with the bus


def _arm_with_keyframe(tmp_path: Path) -> Path:
    """A copy of the SO-101 folder whose MJCF has one more keyframe, ``turned``: rest, shoulder_pan at 0.5 rad
    (a vertical axis: the limp arm stays there)."""
    folder = tmp_path / "so101"
    shutil.copytree(Path(__file__).resolve().parents[1] / "models" / "so101", folder)
    xml = folder / "so101.xml"
    text = xml.read_text()
    xml.write_text(text.replace("</keyframe>", '  <key name="turned" qpos="0.5 -1.7 1.6 0.9 0 0"/>\n  </keyframe>'))
    return folder


def test_keyframe_and_seed_take_effect(tmp_path: Path) -> None:
    """``armctl sim-bus --arm FOLDER --keyframe turned --factory-zeros random --seed 1`` starts the physics in
    that keyframe; ``--seed 1`` and ``--seed 2`` give the servos different factory zeros (registers)."""
    folder = _arm_with_keyframe(tmp_path)
    zeros = {}
    for seed, keyframe in ((1, "turned"), (2, None)):
        with start_bus(str(folder), factory_zeros="random", seed=seed, keyframe=keyframe) as bus:
            q = bus.q()
            assert q[0] == pytest.approx(0.5 if keyframe else 0.0, abs=0.01)
            zeros[seed] = [bus.request("registers", id=i)["factory_zero"] for i in bus.ids]
    assert zeros[1] != zeros[2]
    assert zeros[1] != [2048] * 6


def test_wire_timing_delays_a_reply_by_its_bytes_time_at_the_baud_rate(tmp_path: Path) -> None:
    """``armctl sim-bus --arm koch --baud 9600 --wire-timing``: a ping (10 bytes out, 14 back) is never
    answered sooner than its 24 bytes take on a 9600 baud line (25 ms): a lower bound, whatever the load."""
    import serial
    from dynamixel_sdk.protocol2_packet_handler import Protocol2PacketHandler

    body = [0xFF, 0xFF, 0xFD, 0x00, 0x01, 0x03, 0x00, 0x01]  # header, id 1, length 3, PING
    crc = Protocol2PacketHandler().updateCRC(0, body, len(body))
    ping = bytes(body + [crc & 0xFF, crc >> 8])
    with start_bus("koch", baud=9600, wire_timing=True) as bus:
        times = []
        with serial.Serial(bus.port, 9600, timeout=2.0) as line:
            for _ in range(3):
                line.reset_input_buffer()
                t0 = time.perf_counter()
                line.write(ping)
                reply = line.read(14)
                times.append(time.perf_counter() - t0)
                assert len(reply) == 14 and reply[4] == 1 and reply[7] == 0x55 and reply[8] == 0, reply.hex()
    assert min(times) >= 0.95 * len(ping + reply) * 10 / 9600, times


# ------------------------------------------------------------------ bad options: one line, exit 2
BAD = [
    (["--bogus"], "unrecognized arguments: --bogus"),
    (["--arm", "nope"], "unknown arm 'nope'"),
    (["--factory-zeros", "maybe"], "invalid choice: 'maybe'"),
    (["--real-time-factor", "0"], "--real-time-factor: must be a number > 0"),
    (["--seed", "-1"], "--seed: must be a whole number >= 0"),
    (["--usb-latency-ms", "300"], "--usb-latency-ms: must be a number of ms from 0 to 255"),
    (["--baud", "12345"], "cannot run at 12345 bit/s; valid:"),
    (["--servos", "elbow"], "no joint 'elbow' in so101"),
    (["--keyframe", "nope"], "keyframe 'nope' not in so101.xml; keyframes: home, rest"),
    (["--goal-log", "/nonexistent/dir/goals.jsonl"], "cannot open the goal log"),
]
BAD_FAULTS = [
    ("hwerror:error=overheat", "unknown servo error 'overheat'; known errors: input_voltage, overheating"),
    ("explode:id=1", "unknown fault kind 'explode'"),
    ("drop:p=1.5", "p must be in [0, 1]"),
    ("drop:p=nan", "p must be in [0, 1]"),
    ("drop:ms=5", "drop takes id, packet, p, seed, after, until, count"),
    ("silent:p=0.5", "silent takes id, after, until"),
    ("vanish:id=2", "vanish takes after"),
    ("hwerror:id=3:count=2", "hwerror takes id, after, error"),
    ("late:ms=-5", "ms must be a finite delay >= 0"),
    ("delay:ms=inf", "ms must be a finite delay >= 0"),
    ("truncate:bytes=0", "bytes must be >= 1"),
    ("drop:id=300", "id must be a servo id 0..253"),
    ("drop:id=three", "bad value for id"),
    ("drop:count=0", "count must be >= 1"),
    ("silent:after=2:until=1", "0 <= after < until"),
    ("drop:packet=reed", "unknown packet kind 'reed'"),
    ("drop:p=0.1:p=0.2", "p given twice"),
    ("drop:p", "bad fault option 'p'"),
]


@pytest.mark.parametrize("args, message", BAD + [(["--fault", f], m) for f, m in BAD_FAULTS],
                         ids=[" ".join(a) for a, _ in BAD] + [f for f, _ in BAD_FAULTS])
def test_a_bad_option_or_fault_is_one_line_and_exit_2(args: list[str], message: str, tmp_path: Path) -> None:
    """``armctl sim-bus --fault hwerror:error=overheat`` (and every other bad option or spec): refused at
    start, one line on stderr naming what is wrong and what is valid, exit 2, no port printed."""
    r = run_armctl("sim-bus", *args, config=tmp_path / "none.toml", timeout=60)
    assert r.returncode == 2
    line = one_line(r.stderr)
    assert line.startswith("armctl sim-bus: ") and message in line, line
    assert r.stdout == ""


@pytest.mark.parametrize("option", ["--link", "--control"])
def test_link_or_control_on_an_existing_file_is_refused_and_the_file_kept(option: str, tmp_path: Path) -> None:
    """``armctl sim-bus --link FILE`` (or ``--control FILE``) where FILE is a user's file: one line, exit 2,
    and the file is still there as it was."""
    keep = tmp_path / "notes.txt"
    keep.write_text("mine\n")
    r = run_armctl("sim-bus", option, str(keep), config=tmp_path / "none.toml", timeout=60)
    assert r.returncode == 2
    line = one_line(r.stderr)
    assert f"{option} {keep} exists and is not a" in line and "not replacing it" in line
    assert keep.read_text() == "mine\n"


def test_a_bad_fault_over_the_control_channel_is_refused_and_the_bus_goes_on(tmp_path: Path) -> None:
    """The control channel's ``inject`` validates like ``--fault``: ``hwerror:error=overheat`` is refused
    with the valid words, and the bus still answers on the wire afterwards."""
    with start_bus("so101") as bus:
        with pytest.raises(RuntimeError, match="unknown servo error 'overheat'; known errors: .*overheating"):
            bus.inject("hwerror:error=overheat")
        with pytest.raises(RuntimeError, match="silent takes id, after, until"):
            bus.inject("silent:id=3:ms=4")
        assert bus.faults() == []
        assert [s["id"] for s in scan(bus.port, "feetech", tmp_path, 1_000_000)] == [1, 2, 3, 4, 5, 6]


def test_the_wire_thread_reports_a_failing_fault_and_keeps_answering() -> None:
    """A fault whose handling fails (here the world refuses the error it latches) is reported in one line
    and counted; the wire thread lives on and the servos still answer a ping."""
    import scservo_sdk as scs

    import armctl.sim.bus as simbus
    from armctl.sim.faults import FaultEngine, FaultSpec
    from armctl.sim.server import BusServer
    from armctl.sim.world import World

    arm = simbus.load_arm("so101")
    world = World(arm.mjcf, [j.name for j in arm.joints], [j.servo for j in arm.joints])

    def broken(i: int, error: str) -> None:
        raise RuntimeError("latch failed")

    world.inject_error = broken  # type: ignore[method-assign]
    reports: list[str] = []
    engine = FaultEngine()
    engine.install(FaultSpec.parse("hwerror:id=2:error=overload"))
    bus = BusServer(world, simbus.build(arm, world), "feetech", faults=engine, report=reports.append)
    path = bus.open()
    wire = threading.Thread(target=bus.serve_forever, daemon=True)
    wire.start()
    try:
        end = time.monotonic() + 5.0
        while not reports and time.monotonic() < end:
            time.sleep(0.01)
        assert len(reports) == 1 and "fault hwerror failed: latch failed" in reports[0]
        assert bus.counters["internal_errors"] == 1
        port = scs.PortHandler(path)
        assert port.openPort() and port.setBaudRate(1_000_000)
        try:
            model, result, error = scs.PacketHandler(0).ping(port, 2)
        finally:
            port.closePort()
        assert result == scs.COMM_SUCCESS and model == 777
        assert wire.is_alive()
    finally:
        bus.stop()
        wire.join(timeout=2.0)
        bus.close()


# ------------------------------------------------------------------ the hand
def test_the_hand_poses_the_limp_arm_and_refuses_what_it_cannot(tmp_path: Path) -> None:
    """``armctl sim-bus --hand``: typing ``zero``, ``elbow_flex -30`` and ``let go`` on its stdin poses the
    limp arm (judged from the physics); a bad command answers one line saying what is valid."""
    with start_bus("koch", extra_args=["--hand"]) as bus:
        def say(command: str) -> str:
            return Hand.type(bus, command, timeout=20.0)

        assert say("zero") == "hand: holding the arm in its zero pose"
        assert np.max(np.abs(bus.q())) < np.radians(1.0)
        assert say("elbow_flex -30") == "hand: holding elbow_flex at -30.0 deg"
        q = bus.q()
        assert q[2] == pytest.approx(np.radians(-30.0), abs=np.radians(1.0))
        assert np.max(np.abs(np.delete(q, 2))) < np.radians(1.0)
        assert "no joint 'elbow'" in say("elbow 10")
        assert "out of its range" in say("elbow_flex 200")
        assert say("let go") == "hand: let go of the arm"
        bus.wait_until(lambda t: abs(t["q"][1]) > np.radians(10.0) or abs(t["q"][2] + np.radians(30)) > np.radians(10),
                       timeout=5.0)  # nothing holds it now: the limp arm falls
