"""README.md's commands are tests: every shell command in its fenced blocks runs as written.

Each ```sh block's commands run in a fresh home folder (``$HOME``, so
``~/.config/armctl`` is the test's own) with ``.venv/bin/armctl`` and ``armctl``
both the console script of the install under test; ``armctl sim-bus`` lines
start in the background, as README says to ("then serves"). The ports README
names (``/dev/pts/5``, ``/dev/so101``, placeholders for "your port") are
replaced by the port of a running ``armctl sim-bus``: the one the block
starts, or one a section below sets up as the walk-through's hardware would
be (one factory-new servo for ``setup-servo``, unknown zero offsets for
``calibrate``).

A bare ``` block after a command block is that command's output as README
shows it: the actual output must match it line by line, numbers free, ``...``
standing for any lines, the port and home folder put back to README's names.
Blocks that are not output (a udev rules file, a sample warning) are listed in
``NOT_OUTPUT`` with the test that guards what they show; shell commands that
are not armctl's (setting up the host) in ``HOST_SETUP`` with why they cannot
run here. A command README gains that is neither runs or fails this test.

README's Python blocks run as written, from outside the repository.
"""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from benchmarks.armctl_cli import ARMCTL
from clihelp import Hand, calibrate_by_hand
from armctl.sim.launch import BusHandle, launch

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
PORTS = ("/dev/pts/5", "/dev/so101")  # README's stand-ins for "your port"
HOME_SHOWN = "/home/me"  # README's stand-in for the user's home folder

# Shell commands README shows that set up the host, not armctl: why they cannot run in a test.
HOST_SETUP = {
    "ls -l /dev/serial/by-id/": "lists the USB adapters plugged in; a test machine has none",
    "sudo usermod -aG dialout $USER": "changes the user's groups on the host (armctl's own message is tested in "
    "test_faults_cli.py::test_permission_denied_names_dialout)",
}
# Bare blocks that are not a command's output, by their first line, and what guards their content.
NOT_OUTPUT = {
    "# WCH CH340 (1a86:7523) and CH343 (1a86:55d3) adapters: the SO-101's bus": "a udev rules file for the host",
    "controller/  ": "the layout of the checkout (test_packaging / the tree itself)",
    "armctl: warning: the USB latency timer of /dev/ttyUSB0 is 16 ms": "a sample warning; its text is "
    "tested in test_cli.py (latency warning)",
}


@dataclass
class Block:
    lang: str
    lines: list[str]
    line: int  # 1-based line number of the opening fence
    section: str
    output: "Block | None" = None  # the bare block that shows this block's output


@dataclass
class Ran:
    command: str
    code: int
    stdout: str
    stderr: str


def read_blocks(text: str) -> list[Block]:
    blocks: list[Block] = []
    section, lang, start, body = "", None, 0, []
    for i, raw in enumerate(text.splitlines(), 1):
        if lang is None:
            if raw.startswith("#"):
                section = raw.lstrip("#").strip()
            elif raw.startswith("```"):
                lang, start, body = raw[3:].strip(), i, []
        elif raw.startswith("```"):
            blocks.append(Block(lang, body, start, section))
            lang = None
        else:
            body.append(raw)
    assert lang is None, f"README.md: the block opened on line {start} is never closed"
    return blocks


def pair_outputs(blocks: list[Block]) -> list[Block]:
    """The sh blocks, each with the bare block that shows its output (the next bare block of its section)."""
    shell: list[Block] = []
    last: Block | None = None
    for b in blocks:
        if b.lang == "sh":
            shell.append(b)
            last = b
        elif b.lang == "" and b.lines and not any(b.lines[0].startswith(k) for k in NOT_OUTPUT):
            # "The first prints something like": in the intro, the output shown is the run command's
            owner = shell[0] if b.section == shell[0].section else last if last and last.section == b.section else None
            assert owner is not None and owner.output is None, (
                f"README.md line {b.line}: a bare block that is no command's output; list it in NOT_OUTPUT"
            )
            owner.output = b
    return shell


def commands(block: Block) -> list[str]:
    """The block's command lines, comments dropped."""
    out = []
    for ln in block.lines:
        words = shlex.split(ln, comments=True)
        if words:
            out.append(shlex.join(words) if "$" not in ln else ln.split("#")[0].strip())
    return out


def is_armctl(cmd: str) -> bool:
    return shlex.split(cmd)[0] in ("armctl", ".venv/bin/armctl")


# --------------------------------------------------------------------- matching
_NUMBER = re.compile(r"[-+]?\d+(?:\.\d+)?")


def _line_pattern(shown: str) -> re.Pattern[str]:
    parts, pos = [], 0
    text = " ".join(shown.split())
    for m in _NUMBER.finditer(text):
        parts.append(re.escape(text[pos:m.start()]))
        parts.append(r"[-+]?\d+(?:\.\d+)?")
        pos = m.end()
    parts.append(re.escape(text[pos:]))
    return re.compile("".join(parts).replace(r"\ ", r"\s+") + r"\Z")


def mismatch(shown: list[str], actual: list[str]) -> str | None:
    """None if ``actual`` lines are what README shows (numbers free, '...' any lines), else why not."""
    actual = [" ".join(a.split()) for a in actual if a.strip()]
    i = 0
    skipping = False
    for s in shown:
        if s.strip() == "...":
            skipping = True
            continue
        pat = _line_pattern(s)
        while i < len(actual) and not pat.match(actual[i]):
            if not skipping:
                return f"README shows {s.strip()!r}, armctl printed {actual[i]!r}"
            i += 1
        if i == len(actual):
            return f"README shows {s.strip()!r}, armctl printed nothing like it"
        i += 1
        skipping = False
    if i < len(actual) and not skipping:
        return f"armctl printed more than README shows: {actual[i:]!r}"
    return None


def test_mismatch_catches_changed_words_and_extra_lines() -> None:
    shown = ["done in 0.80 s: tip at (0.2001, -0.0000, 0.1496) m, error 0.41 mm", "..."]
    assert mismatch(shown, ["done in 1.2 s: tip at (0.2, 0.0, 0.15) m, error 0.1 mm", "x", "y"]) is None
    assert mismatch(shown, ["done in 1.2 s: tip at (0.2, 0.0, 0.15) m, error 0.1 deg"]) is not None
    assert mismatch(["a 1", "b 2"], ["a 1", "c 2"]) is not None
    assert mismatch(["a 1"], ["a 1", "extra"]) is not None
    assert mismatch(["a 1"], []) is not None


# --------------------------------------------------------------------- running
class Shell:
    """A user's terminals for README's commands: own $HOME and working folder, ``.venv/bin/armctl`` and
    ``armctl`` the console script under test, README's ports swapped for the running bus's."""

    def __init__(self, root: Path) -> None:
        self.home = root / "home"
        self.cwd = root / "checkout"
        (self.cwd / ".venv" / "bin").mkdir(parents=True)
        self.home.mkdir()
        if not ARMCTL.is_file():
            pytest.fail(f"no armctl console script beside {sys.executable}: install first (README's test command)")
        (self.cwd / ".venv" / "bin" / "armctl").symlink_to(ARMCTL)
        (self.cwd / "examples").symlink_to(REPO / "examples")  # README's commands name the checkout's examples/
        drop = ("PYTHONPATH", "ARMCTL_CONFIG", "ARMCTL_ARM", "XDG_CONFIG_HOME", "DISPLAY", "WAYLAND_DISPLAY")
        self.env = {k: v for k, v in os.environ.items() if k not in drop}
        self.env.update(HOME=str(self.home), PATH=f"{ARMCTL.parent}{os.pathsep}{os.environ.get('PATH', '')}",
                        PYTHONUNBUFFERED="1")
        self.bus: BusHandle | None = None

    @property
    def port(self) -> str | None:
        return self.bus.port if self.bus is not None else None

    def swap(self, cmd: str) -> str:
        for p in PORTS:
            if p in cmd:
                assert self.port is not None, f"{cmd!r} needs a bus, and none is running"
                cmd = cmd.replace(p, self.port)
        return cmd

    def shown(self, text: str, port_shown: str) -> list[str]:
        """armctl's output as README would show it: README's port and home folder put back."""
        if self.port:
            text = text.replace(self.port, port_shown)
        return text.replace(str(self.home), HOME_SHOWN).splitlines()

    def start_bus(self, cmd: str) -> None:
        """``armctl sim-bus ARGS`` in the background (README's "terminal 1"): the port is its first line."""
        self.close()
        self.bus = launch(shlex.split(cmd)[2:], timeout=60)

    def type_in_bus_terminal(self, text: str) -> None:
        assert self.bus is not None, f"nothing runs in terminal 1 to type {text!r} into"
        answer = Hand.type(self.bus, text)
        assert answer.startswith("hand:") and "cannot" not in answer, answer

    def run(self, cmd: str, timeout: float = 120.0) -> Ran:
        words = shlex.split(cmd)
        if words[1:2] == ["calibrate"] and "--from-lerobot" not in words:
            assert self.bus is not None, f"{cmd!r} needs a bus"
            code, out, _, err = calibrate_by_hand(["bash", "-c", self.swap(cmd)], self.bus, cwd=self.cwd, env=self.env)
            return Ran(cmd, code, "\n".join(out), err)
        r = subprocess.run(["bash", "-c", self.swap(cmd)], cwd=self.cwd, env=self.env, text=True,
                           capture_output=True, timeout=timeout)
        return Ran(cmd, r.returncode, r.stdout, r.stderr)

    def close(self) -> None:
        if self.bus is not None:
            self.bus.stop()
            self.bus = None


# How a section's hardware is set up on the virtual bus when its first block does not start one itself.
SECTION_BUS = {
    "1. Scan the bus": "armctl sim-bus --arm so101",
    "2. Give each servo its id (once, one servo at a time)":
        "armctl sim-bus --arm so101 --servos elbow_flex --factory-new elbow_flex",
    "3. Calibrate": "armctl sim-bus --arm so101 --factory-zeros random --hand",
    "4. Move": "armctl sim-bus --arm so101",
    "Watch and move it in a browser: `armctl ui`": "armctl sim-bus --arm so101",
}
# Sections whose commands run in the default (in-process) simulation: no bus.
SIM_ONLY = {"Where can it reach?", "Programs"}
# Blocks another test runs exactly as written (and checks more closely than exit codes and output):
# the block's commands, README's port written as P, must all stand in that test's docstring.
RUN_ELSEWHERE = {
    "armctl sim-bus --arm so101 --factory-zeros random --hand": (
        "test_calibration", "test_readme_calibration_walk_through_runs_on_the_virtual_bus"),
    "armctl torque on --port /dev/pts/5 --config sim-so101.toml": (
        "test_calibration", "test_readme_calibration_walk_through_runs_on_the_virtual_bus"),
    # a server that runs until Ctrl-C: the browser test runs it and drives its page
    "armctl ui --arm so101 --port /dev/pts/5": ("test_ui", "test_ui_page_shows_the_arm_and_moves_it_to_a_typed_target"),
}
# A comment that tells the reader to type into the bus's terminal: the test types it there too.
TYPE_IN_TERMINAL_1 = re.compile(r"type `([^`]+)` in terminal 1")


@pytest.fixture
def shell(tmp_path: Path) -> Iterator[Shell]:
    s = Shell(tmp_path)
    yield s
    s.close()


BLOCKS = read_blocks(README.read_text(encoding="utf-8"))
SHELL_BLOCKS = pair_outputs(BLOCKS)
INSTALL = SHELL_BLOCKS[:2]  # the two commands at the top: .ci/run runs the test one, the run one is below


def test_readme_starts_with_the_two_commands() -> None:
    run, test = (commands(b) for b in INSTALL)
    assert len(run) == 1 and run[0].startswith("python3 -m venv .venv") and "armctl move" in run[0]
    assert len(test) == 1 and test[0].startswith("python3 -m venv .venv") and "pytest" in test[0]


def test_every_shell_command_is_armctl_or_named_host_setup() -> None:
    others = {c for b in SHELL_BLOCKS[2:] for c in commands(b) if not is_armctl(c)}
    assert others == set(HOST_SETUP), f"README shell commands that are not armctl's: {sorted(others)}"


def _check(ran: Ran, block: Block) -> None:
    where = f"README.md line {block.line} ({block.section!r}): {ran.command!r}"
    assert ran.code == 0, f"{where} exited {ran.code}: {ran.stderr.strip()}"
    assert ran.stderr.strip() == "", f"{where} printed on stderr: {ran.stderr.strip()}"


def test_the_run_command_prints_what_readme_shows(shell: Shell) -> None:
    """`.venv/bin/armctl move 0.2 0.0 0.15` (the first command's armctl part; .ci/run installs)."""
    run = commands(INSTALL[0])[0]
    ran = shell.run(run[run.index(".venv/bin/armctl"):])
    _check(ran, INSTALL[0])
    assert INSTALL[0].output is not None, "README shows no output for the run command"
    problem = mismatch(INSTALL[0].output.lines, shell.shown(ran.stdout, PORTS[0]))
    assert problem is None, f"README.md line {INSTALL[0].output.line}: {problem}"


def _sections() -> list[str]:
    seen: list[str] = []
    for b in SHELL_BLOCKS[2:]:
        if any(is_armctl(c) for c in commands(b)) and b.section not in seen:
            seen.append(b.section)
    return seen


def _scans(section: str) -> bool:
    """Whether the section runs ``armctl scan`` or ``setup-servo``, whose short ping waits are judged on the
    virtual bus's timing (see tests/test_cli_bus.py): such a section runs with the serial tests."""
    return any(shlex.split(c)[1:2] in (["scan"], ["setup-servo"])
               for b in SHELL_BLOCKS[2:] if b.section == section for c in commands(b) if is_armctl(c))


@pytest.mark.parametrize("section", [pytest.param(s, marks=pytest.mark.serial) if _scans(s) else s for s in _sections()])
def test_readme_section_runs_as_written(section: str, shell: Shell) -> None:
    """Every armctl command of the section's blocks, in order, in one pair of terminals."""
    blocks = [b for b in SHELL_BLOCKS[2:] if b.section == section]
    first = [c for c in commands(blocks[0]) if is_armctl(c)]
    if shlex.split(first[0])[1:2] != ["sim-bus"] and section not in SIM_ONLY:
        setup = SECTION_BUS.get(section)
        assert setup is not None, f"README.md line {blocks[0].line}: no virtual bus set up for section {section!r}"
        shell.start_bus(setup)
    for block in blocks:
        if _run_elsewhere(block):
            continue
        port_shown = next((p for p in PORTS if any(p in ln for ln in block.lines)), PORTS[0])
        last: Ran | None = None
        for raw in block.lines:
            words = shlex.split(raw, comments=True)
            if not words or not is_armctl(shlex.join(words)):
                continue
            cmd = raw.split(" #")[0].strip()
            if words[1:2] == ["sim-bus"]:
                shell.start_bus(cmd)
            else:
                last = shell.run(cmd)
                _check(last, block)
            for text in TYPE_IN_TERMINAL_1.findall(raw):
                shell.type_in_bus_terminal(text)
        if block.output is not None:
            assert last is not None, f"README.md line {block.output.line}: output shown for no command"
            problem = mismatch(block.output.lines, shell.shown(last.stdout, port_shown))
            assert problem is None, f"README.md line {block.output.line}: {problem}"


def _run_elsewhere(block: Block) -> bool:
    cmds = [c.split(" #")[0].strip() for c in block.lines if c.strip() and not c.startswith("#")]
    where = RUN_ELSEWHERE.get(cmds[0]) if cmds else None
    if where is None:
        return False
    module, name = where
    doc = " ".join((getattr(__import__(module), name).__doc__ or "").split())
    for c in cmds:
        c = " ".join(c.split())
        for p in PORTS:
            c = c.replace(p, "P")
        assert c in doc, f"README.md line {block.line}: {c!r} is not what {module}.{name} runs (its docstring)"
    return True


def test_blocks_run_elsewhere_are_in_readme() -> None:
    firsts = {next((ln.split(" #")[0].strip() for ln in b.lines if ln.strip()), "") for b in SHELL_BLOCKS}
    assert set(RUN_ELSEWHERE) <= firsts, f"RUN_ELSEWHERE names blocks README no longer has: {set(RUN_ELSEWHERE) - firsts}"


# --------------------------------------------------------------------- python
PYTHON_BLOCKS = [b for b in BLOCKS if b.lang == "python"]


@pytest.mark.parametrize("block", PYTHON_BLOCKS, ids=lambda b: f"line{b.line}")
def test_readme_python_runs_as_written_outside_the_repository(block: Block) -> None:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    with tempfile.TemporaryDirectory() as cwd:
        r = subprocess.run([sys.executable, "-c", "\n".join(block.lines)], cwd=cwd, env=env, text=True,
                           capture_output=True, timeout=120)
    assert r.returncode == 0, f"README.md line {block.line}: {r.stderr.strip()}"
