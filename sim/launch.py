"""Start the virtual servo bus (``armctl sim-bus``, the console script) in its own process and talk to it.

For tests and benchmarks in other processes than the bus: the bus runs as a
user starts it (the installed console script beside this interpreter, from a
folder outside the repository), and its control channel (``--control``, see
:class:`sim.control.ControlServer`) answers for the physics truth, the goals
written and fault injection::

    from armctl.sim.launch import start_bus

    with start_bus("so101") as bus:   # Feetech STS3215 x6 on a pty
        port = bus.port               # e.g. "/dev/pts/4": open it like /dev/ttyUSB0
        truth = bus.truth()           # physics: truth["q"] [rad], torque_enabled, errors

``start_bus(arm="so101", *, factory_zeros="nominal", seed=0, real_time_factor=1.0,
faults=(), wire_timing=False, baud=None, servos=None, factory_new=(),
keyframe=None, extra_args=(), timeout=30.0) -> BusHandle``

- arm: an arm under ``models/`` (``"so101"``: Feetech STS at 1 Mbit/s;
  ``"koch"``: Dynamixel Protocol 2.0 at the baud in its arm.toml).
- factory_zeros: ``"nominal"`` (raw ticks at q=0 and mount signs as in
  arm.toml) or ``"random"`` (seeded by ``seed``; each joint's range stays
  inside 0..4095; signs random too: a driver must calibrate).
- real_time_factor: sim time per wall time.
- faults: fault specs as in :mod:`sim.faults`, e.g. ``("silent:id=3:after=1.5",)``.
- wire_timing: replies also wait for the bytes' time on the wire.
- baud: every servo's baud rate [bit/s] instead of arm.toml's; servos: only
  these joints' servos are connected; factory_new: these joints' servos are
  brand new (id 1, the model's factory baud) -- for ``setup-servo`` tests.

The handle (also a context manager that stops the bus on exit):

- ``port``: the pty path; ``ids``: servo ids on the bus; ``protocol``.
- ``truth()``: physics truth (dict: ``t`` [s], ``joints``, ``ids``,
  ``servo_joint``, ``q``/``goal`` [rad], ``qd`` [rad/s], ``effort``/``external``
  [N·m], ``torque_enabled``, ``moving``, ``errors`` (word lists),
  ``temperature`` [°C], ``voltage`` [V], ``range`` (joint limits [rad]))
  in the joint order of arm.toml.
- ``q()``: ``truth()["q"]`` as a numpy array [rad].
- ``goals(since=0)``: every Goal Position written on the wire: dicts with
  ``t`` [s], ``servo_id``, ``joint`` (index), ``raw`` (register value),
  ``q`` [rad] (physics angle it means), ``q_applied`` [rad] (after the
  firmware clamped it; None if refused), ``via`` (write/sync_write/...).
- ``inject(spec)`` -> fault id; ``clear(fault_id=None)``; ``faults()``.
- ``set_load(servo, torque)``: external torque [N·m] on a servo's joint
  (servo = id or joint name); ``set_error(servo, "overload")``.
- ``counters()``; ``registers(servo)`` -> bytes of its control table
  (present values refreshed); ``power_cycle(ids=None)``.
- ``wait_until(pred, timeout=5.0)``: poll ``pred(truth)`` until true.
- ``stop()``: SIGTERM and wait (returns the exit code, 0 when clean);
  ``kill()``: SIGKILL (a crashed bus; the pty vanishes); ``alive``.

If the bus fails to start, ``BusStartError`` carries its stderr.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np


class BusStartError(RuntimeError):
    """The bus process did not come up; the message carries its stderr."""


class BusHandle:
    """A running ``armctl sim-bus`` process and its control channel."""

    def __init__(self, proc: subprocess.Popen[str], port: str, control: str, workdir: tempfile.TemporaryDirectory[str],
                 stderr_path: Path) -> None:
        self.proc = proc
        self.port = port
        self.control_path = control
        self._workdir = workdir
        self._stderr_path = stderr_path
        self._sock: socket.socket | None = None
        self._file: Any = None
        self._lock = threading.Lock()
        info = self.request("ping")
        self.ids: list[int] = list(info["ids"])
        self.protocol: str = info["protocol"]
        self.lines: list[str] = []
        self._drain = threading.Thread(target=self._read_stdout, daemon=True)
        self._drain.start()

    # -- process
    def _read_stdout(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))

    @property
    def alive(self) -> bool:
        return self.proc.poll() is None

    @property
    def stderr(self) -> str:
        try:
            return self._stderr_path.read_text()
        except OSError:
            return ""

    def stop(self, timeout: float = 10.0) -> int:
        """SIGTERM, wait for a clean exit; returns the exit code."""
        self._close_sock()
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._workdir.cleanup()
        return int(self.proc.returncode)

    def kill(self) -> None:
        """SIGKILL: the bus dies as if it crashed (its pty goes away)."""
        self._close_sock()
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()

    def __enter__(self) -> "BusHandle":
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- control channel
    def _close_sock(self) -> None:
        if self._sock is not None:
            try:
                self._sock.close()
            except OSError:
                pass
        self._sock = self._file = None

    def request(self, op: str, **fields: Any) -> dict[str, Any]:
        """Send one control request; returns the answer; ``RuntimeError`` if the bus refused it."""
        with self._lock:
            if self._sock is None:
                s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
                s.settimeout(10.0)
                s.connect(self.control_path)
                self._sock, self._file = s, s.makefile("rwb")
            self._file.write((json.dumps({"op": op, **fields}) + "\n").encode())
            self._file.flush()
            line = self._file.readline()
        if not line:
            raise RuntimeError(f"sim.bus closed the control channel (stderr: {self.stderr[-2000:]})")
        res = json.loads(line)
        if not res.pop("ok"):
            raise RuntimeError(f"sim.bus refused {op}: {res.get('error')}")
        return res

    def truth(self) -> dict[str, Any]:
        return self.request("truth")

    def q(self) -> np.ndarray:
        """Physics joint angles [rad], arm.toml order."""
        return np.array(self.truth()["q"])

    def goals(self, since: int = 0) -> list[dict[str, Any]]:
        return self.request("goals", since=since)["goals"]

    def inject(self, spec: str) -> int:
        return int(self.request("inject", spec=spec)["fault_id"])

    def clear(self, fault_id: int | None = None) -> int:
        return int(self.request("clear", **({} if fault_id is None else {"fault_id": fault_id}))["cleared"])

    def faults(self) -> list[dict[str, Any]]:
        return self.request("faults")["faults"]

    @staticmethod
    def _servo(servo: int | str) -> dict[str, Any]:
        return {"id": servo} if isinstance(servo, int) else {"joint": servo}

    def set_load(self, servo: int | str, torque: float) -> None:
        self.request("set_load", torque=float(torque), **self._servo(servo))

    def set_error(self, servo: int | str, error: str = "overload") -> None:
        self.request("set_error", error=error, **self._servo(servo))

    def counters(self) -> dict[str, Any]:
        return self.request("counters")

    def registers(self, servo: int | str) -> bytes:
        return bytes.fromhex(self.request("registers", **self._servo(servo))["hex"])

    def power_cycle(self, ids: Sequence[int] | None = None) -> list[int]:
        return self.request("power_cycle", **({} if ids is None else {"ids": list(ids)}))["ids"]

    def wait_until(self, pred: Callable[[dict[str, Any]], bool], timeout: float = 5.0,
                   interval: float = 0.02) -> dict[str, Any]:
        """Poll the truth until ``pred(truth)``; returns it, or raises ``TimeoutError`` with the last one."""
        return wait_for(self.truth, pred, timeout, interval)


def wait_for(truth: Callable[[], dict[str, Any]], pred: Callable[[dict[str, Any]], bool], timeout: float = 5.0,
             interval: float = 0.02) -> dict[str, Any]:
    """Call ``truth()`` until ``pred`` holds for its answer; returns it, or raises ``TimeoutError`` with the last one."""
    end = time.monotonic() + timeout
    while True:
        t = truth()
        if pred(t):
            return t
        if time.monotonic() > end:
            raise TimeoutError(f"condition not met within {timeout} s; last truth: {t}")
        time.sleep(interval)


def start_bus(arm: str = "so101", *, factory_zeros: str = "nominal", seed: int = 0, real_time_factor: float = 1.0,
              faults: Sequence[str] = (), wire_timing: bool = False, baud: int | None = None,
              servos: Sequence[str] | None = None, factory_new: Sequence[str] = (),
              keyframe: str | None = None, extra_args: Sequence[str] = (), timeout: float = 30.0) -> BusHandle:
    """Launch ``armctl sim-bus`` for ``arm``; returns a :class:`BusHandle` once the port is up."""
    args = ["--arm", arm, "--factory-zeros", factory_zeros, "--seed", str(seed), "--real-time-factor", str(real_time_factor)]
    for f in faults:
        args += ["--fault", f]
    if wire_timing:
        args.append("--wire-timing")
    if baud is not None:
        args += ["--baud", str(baud)]
    if servos:
        args += ["--servos", ",".join(servos)]
    for j in factory_new:
        args += ["--factory-new", j]
    if keyframe:
        args += ["--keyframe", keyframe]
    return launch([*args, *extra_args], timeout=timeout)


BUS_NICE = -10  # scheduling priority of the virtual bus, where the test may raise it (root, as CI runs)


def _as_hardware() -> None:
    """In the bus's process before it starts: real servos answer whatever the host's CPU is doing, so
    the virtual ones run at a higher scheduling priority than armctl and the tests where that is
    allowed (root); a loaded machine then delays armctl, as it would on a real host, not the servos.
    Elsewhere (no permission) the bus runs as any process."""
    try:
        os.nice(BUS_NICE)
    except OSError:
        pass


def launch(args: Sequence[str], *, timeout: float = 30.0) -> BusHandle:
    """``armctl sim-bus ARGS`` exactly as given (plus the control channel the handle needs); a :class:`BusHandle`."""
    work = tempfile.TemporaryDirectory(prefix="simbus-")
    control = os.path.join(work.name, "control.sock")
    stderr_path = Path(work.name) / "stderr.txt"
    # as a user starts it: the installed console script, from outside the repository;
    # the bus ends with this process even if the test is killed (--exit-on-stdin-eof)
    cmd = [str(Path(sys.executable).with_name("armctl")), "sim-bus", *args, "--control", control,
           "--exit-on-stdin-eof"]
    env = dict(os.environ)
    env.pop("PYTHONPATH", None)
    err = open(stderr_path, "w")
    proc = subprocess.Popen(cmd, cwd=work.name, env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            stderr=err, text=True, bufsize=1, preexec_fn=_as_hardware)
    err.close()
    port_line: list[str] = []
    stdout = proc.stdout
    assert stdout is not None
    reader = threading.Thread(target=lambda: port_line.append(stdout.readline()), daemon=True)
    reader.start()
    reader.join(timeout)
    if not port_line or not port_line[0].strip():
        if proc.poll() is None:
            proc.kill()
        proc.wait()
        msg = stderr_path.read_text() if stderr_path.exists() else ""
        work.cleanup()
        raise BusStartError(f"armctl sim-bus {' '.join(args)} did not print its port (exit {proc.returncode}): "
                            f"{msg[-3000:]}")
    try:
        return BusHandle(proc, port_line[0].strip(), control, work, stderr_path)
    except Exception:
        proc.kill()
        proc.wait()
        work.cleanup()
        raise
