"""The command ``armctl jog``: the tip jogged from the keyboard.

Keys (``controller.jog.KEYS``): w/s +x/-x, a/d +y/-y, r/f +z/-z in the base frame (``t`` toggles the
tool frame), i/k wrist pitch, j/l wrist roll, [ and ] the step down/up (default 5 mm; the wrist steps
the same number of degrees), o/c gripper open/close (``armctl grip``'s bounded force), space stop,
q quit: the arm is held where it stopped (torque on) and the command exits 0. On a terminal the keys
act at once (no Enter) and one status line shows the tip, the step and frame, and the last step or
the reason one was refused; over SSH it is the same. From a pipe (``armctl jog <<< www``)
each character is a key and the end of the input quits once the steps before it are done; a refused
step is then a warning line on stderr. Ctrl-C / SIGTERM (``armctl stop``) stop the arm smoothly as a move does (exit 1).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import queue
import sys
import threading
from collections.abc import Iterator
from typing import Any, TextIO

import numpy as np

from armctl.controller import cli_common, gripper, jog, loop
from armctl.controller.loop_types import Cycle, MoveReport

STATUS_HZ = 10.0  # the status line's refresh rate [Hz]


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("jog", help="jog the tip from the keyboard (w/s a/d r/f, i/k j/l wrist, [ ] step, o/c grip, q quit)",
                       description="Jog the tip from the keyboard. Keys: " + jog.HELP + ".")
    cli_common.add_common(p)
    cli_common.add_rate(p)
    p.add_argument("--step", type=float, default=jog.DEFAULT_STEP * 1000,
                   help=f"the first step [mm] (default {jog.DEFAULT_STEP * 1000:g}; [ and ] step through "
                        f"{', '.join(f'{s * 1000:g}' for s in jog.STEPS)})")
    p.add_argument("--tool", action="store_true", help="start with steps in the tool frame (t toggles)")
    p.set_defaults(func=cmd_jog)


def cmd_jog(args: argparse.Namespace, out: cli_common.Out) -> int:
    arm = cli_common.arm_from(args)
    rate = cli_common.rate_from(args, arm)
    step = args.step / 1000.0
    if not (0.0 < step <= max(jog.STEPS)):
        raise ValueError(f"--step must be within 0..{max(jog.STEPS) * 1000:g} mm, got {args.step:g} mm")
    arm.require_driven_chain()
    geometry = gripper.arm_geometry(arm) if arm.config.gripper is not None else None
    presses: queue.SimpleQueue[jog.Key] = queue.SimpleQueue()
    stop = cli_common.stop_event()
    refusals: list[str] = []
    steps = 0
    tool = bool(args.tool)
    report: MoveReport | None = None
    with cli_common.open_bus(arm, args.port, out) as bus:
        origin = bus.read_positions()
        cli_common.refuse_uncalibrated(arm, bus, origin)
        bus.torque(True)
        status = _Status(arm, origin, out)
        out.say(f"{arm.config.name}: jogging ({jog.HELP})")
        with _keys(sys.stdin, presses):
            while True:
                jogger = jog.Jogger(arm, period=1.0 / rate, step=step, tool_frame=tool, presses=presses, origin=origin)
                status.jogger = jogger

                def tip_distance(q: np.ndarray, jogger: jog.Jogger = jogger) -> float:
                    return float(np.linalg.norm(arm.tip_pose(q)[:3, 3] - arm.tip_pose(jogger.goal)[:3, 3]))

                try:
                    with status.running():
                        report = loop.run_online(bus, jogger, rate_hz=rate, goal_offset=arm.sag_offset,
                                                 tip_distance=tip_distance, on_cycle=status.cycle, stop_event=stop,
                                                 keep_held=arm.off_chain)
                finally:
                    refusals += [r.message for r in jogger.refusals]
                steps += jogger.steps_taken
                origin = jogger.goal.copy()
                origin[arm.off_chain] = bus.held_goals()[arm.off_chain]  # the gripper where the grip left it
                step, tool = jogger.step, jogger.tool_frame
                if report.interrupted or jogger.quitting or jogger.pending_grip is None:
                    break
                if geometry is None:
                    status.say(f"the {arm.config.name} has no [gripper] in arm.toml: o and c do nothing")
                    continue
                action = "open" if jogger.pending_grip is jog.Key.OPEN else "close"
                r = gripper.grip(bus, arm.config, geometry, action)
                status.say(f"gripper holding an object about {r.width * 1000:.0f} mm wide" if r.holding
                           else f"gripper {'open' if action == 'open' else 'closed on nothing'}")
        status.end()
        q_end = bus.read_positions()
    assert report is not None
    tip = arm.tip_pose(q_end)[:3, 3]
    out.data.update(arm=arm.config.name, steps=steps, refused=refusals, tip=tip,
                    joints=dict(zip(arm.joint_names, q_end.tolist())), interrupted=report.interrupted,
                    settled=report.reached, tip_error=report.tip_error)
    if report.interrupted:
        return out.finish(cli_common.EXIT_NOT_REACHED, cli_common.INTERRUPTED)
    out.say(f"{arm.config.name}: {steps} steps, tip at {cli_common.vec(tip)} m; the arm holds there")
    return cli_common.EXIT_OK


@contextlib.contextmanager
def _keys(stream: TextIO, presses: queue.SimpleQueue[jog.Key]) -> Iterator[None]:
    """Read keys from ``stream`` in a thread onto ``presses`` (a terminal in cbreak mode: a key acts at
    once, Ctrl-C still signals); the end of the input is ``q``. The terminal's mode is restored after."""
    fd = stream.fileno()
    saved = None
    if os.isatty(fd):
        import termios  # POSIX only: armctl jog needs a terminal that termios drives
        import tty

        saved = termios.tcgetattr(fd)
        tty.setcbreak(fd)

    def read() -> None:
        while True:
            try:
                data = os.read(fd, 64)
            except OSError:
                data = b""
            if not data:
                presses.put(jog.Key.END)
                return
            for ch in data.decode("utf-8", "replace"):
                key = jog.KEYS.get(ch.lower() if ch.isalpha() else ch)
                if key is not None:
                    presses.put(key)

    threading.Thread(target=read, name="armctl-jog-keys", daemon=True).start()
    try:
        yield
    finally:
        if saved is not None:
            termios.tcsetattr(fd, termios.TCSADRAIN, saved)


class _Status:
    """The one status line on a terminal (tip, step, frame, the last message), refreshed at STATUS_HZ from
    the last measured positions; without a terminal, refused steps and notes are warning lines."""

    def __init__(self, arm: Any, q: np.ndarray, out: cli_common.Out) -> None:
        self.arm = arm
        self.out = out
        self.live = out.live
        self.jogger: jog.Jogger | None = None
        self._warned = 0  # the jogger's refusals already warned about (without a terminal)
        self._q = np.asarray(q, dtype=float)
        self._note = ""
        self._shown = ""
        self._done = threading.Event()

    def cycle(self, c: Cycle) -> None:
        self._q = c.measured

    def say(self, note: str) -> None:
        self._note = note
        if not self.live:
            self.out.say(f"{self.arm.config.name}: {note}")

    @contextlib.contextmanager
    def running(self) -> Iterator[None]:
        self._done.clear()
        self._warned = 0
        thread = threading.Thread(target=self._run, name="armctl-jog-status", daemon=True)
        thread.start()
        try:
            yield
        finally:
            self._done.set()
            thread.join()
            self._show()

    def _run(self) -> None:
        while not self._done.wait(1.0 / STATUS_HZ):
            self._show()

    def _show(self) -> None:
        j = self.jogger
        if j is None:
            return
        if not self.live:
            for r in j.refusals[self._warned:]:
                cli_common.warn(r.message)
            self._warned = len(j.refusals)
        if j.message:
            self._note = j.message
        if not self.live:
            return
        tip = self.arm.tip_pose(self._q)[:3, 3] * 1000.0
        line = (f"tip {tip[0]:7.1f} {tip[1]:7.1f} {tip[2]:7.1f} mm | step {j.step * 1000:g} mm "
                f"{'tool' if j.tool_frame else 'base'} | {self._note}")
        if line != self._shown:
            sys.stdout.write("\r\x1b[K" + line)
            sys.stdout.flush()
            self._shown = line

    def end(self) -> None:
        if self.live and self._shown:
            sys.stdout.write("\n")
            sys.stdout.flush()
