"""The bus's side channels for tests and tools: the goal log and the JSON-lines control socket.

Neither is part of the wire: a client of the serial port never sees them.
They let a test in another process read the physics truth, check every goal
that was ever written, and inject faults while a driver runs.
"""

from __future__ import annotations

import itertools
import json
import socketserver
import threading
from collections import deque
from dataclasses import fields
from pathlib import Path
from typing import Any, Protocol

from armctl.sim.faults import FaultEngine, FaultSpec
from armctl.sim.hand import HandCommands
from armctl.sim.servos import GoalEvent, VirtualServo

class ServedBus(Protocol):
    """What the control channel asks of the bus it serves (``sim.server.BusServer``)."""

    path: str | None
    protocol: str
    servos: list[VirtualServo]
    world: Any
    goal_log: GoalLog
    faults: FaultEngine

    def servo(self, key: int | str) -> VirtualServo: ...
    def truth(self) -> dict[str, Any]: ...
    def stats(self) -> dict[str, Any]: ...
    def registers(self, key: int | str) -> dict[str, Any]: ...
    def power_cycle(self, keys: list[int | str] | None = None) -> list[int]: ...
    def hand_commands(self) -> HandCommands: ...


_GOAL_FIELDS = tuple(f.name for f in fields(GoalEvent))


def _goal_dict(ev: GoalEvent) -> dict[str, Any]:
    return {name: getattr(ev, name) for name in _GOAL_FIELDS}


class GoalLog:
    """Every Goal Position written on the wire (thread-safe), optionally appended to a JSON-lines file.

    Events are kept as they come (immutable :class:`GoalEvent`) and turned into
    dicts only when asked for, so logging costs the wire thread next to nothing.
    """

    def __init__(self, path: str | Path | None = None, limit: int = 1_000_000) -> None:
        self._events: deque[GoalEvent] = deque(maxlen=limit)
        self._lock = threading.Lock()
        self._count = 0  # events ever logged
        self._file = open(path, "a", buffering=1) if path else None

    def __call__(self, ev: GoalEvent) -> None:
        with self._lock:
            self._events.append(ev)
            self._count += 1
            if self._file is not None:
                self._file.write(json.dumps(_goal_dict(ev)) + "\n")

    def since(self, index: int = 0) -> tuple[list[dict[str, Any]], int]:
        """Events from ``index`` on (counting from the first ever logged) and the next index."""
        with self._lock:
            dropped = self._count - len(self._events)
            start = max(0, index - dropped)
            events = list(itertools.islice(self._events, start, None))
            count = self._count
        return [_goal_dict(ev) for ev in events], count

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None


class ControlServer:
    """JSON-lines control channel on a Unix socket.

    Each request is one JSON object per line with an ``op``; each answer is
    one JSON object per line with ``"ok": true`` and the result fields, or
    ``"ok": false`` and ``"error"``. Ops:

    - ``{"op": "ping"}`` -> ``port``, ``protocol``, ``ids``
    - ``{"op": "truth"}`` -> ``t`` [s], ``joints``, ``ids``, ``servo_joint``,
      ``q``/``goal`` [rad], ``qd`` [rad/s], ``effort``/``external`` [N·m],
      ``torque_enabled``, ``moving``, ``errors`` (lists of words), ``temperature`` [°C], ``voltage`` [V],
      ``range`` (joint limits [rad], null if unlimited) -- arrays in the world's joint order
    - ``{"op": "bodies"}`` -> ``bodies``: each free body of the world (a scene's objects) by name, its
      ``pos`` [m] and ``quat`` (w, x, y, z) in the world frame
    - ``{"op": "goals", "since": 0}`` -> ``goals`` (list of goal events:
      ``t``, ``wall``, ``servo_id``, ``joint``, ``raw``, ``q`` [rad],
      ``q_applied`` [rad or null if refused], ``via``) and ``next`` (index to pass next time)
    - ``{"op": "inject", "spec": "drop:id=2:p=0.5"}`` (or the fields as JSON) -> ``fault_id``
    - ``{"op": "clear", "fault_id": 3}`` (omit the id to clear all) -> ``cleared``
    - ``{"op": "faults"}`` -> ``faults`` (active faults)
    - ``{"op": "set_load", "id": 2, "torque": 5.0}`` (or ``"joint": "name"``) external torque [N·m]
    - ``{"op": "set_error", "id": 2, "error": "overload"}`` latch a hardware error
    - ``{"op": "counters"}`` -> packet / byte / fault counters
    - ``{"op": "registers", "id": 2}`` -> ``hex`` memory dump (present values refreshed), ``model``, ``baud``
    - ``{"op": "power_cycle", "ids": [2]}`` (omit for all) -> ``ids``: servos restarted from their persisted EEPROM
    - ``{"op": "hand", "command": "shoulder_pan 20"}`` -> ``reply``: a hand command of
      :mod:`sim.hand` (as typed with ``--hand``), answered once the arm is there
    - ``{"op": "hand_hold", "q": [...], "duration": 0.5}`` -> ``duration`` [s]: the hand starts moving
      the pose it holds to ``q`` (every joint, [rad]; duration default: the hand's speed); answers at once
    - ``{"op": "hand_state"}`` -> ``holding``, ``target`` (the pose held now) and ``goal`` (where the
      present move ends) [rad]
    - ``{"op": "stop"}`` -> the bus shuts down cleanly
    """

    def __init__(self, path: str | Path, bus: ServedBus, on_stop: Any) -> None:
        self.path = Path(path)
        self.bus = bus
        self.on_stop = on_stop
        if self.path.is_symlink() or self.path.is_socket():  # a stale socket of an earlier bus
            self.path.unlink()
        elif self.path.exists():
            raise FileExistsError(f"--control {self.path} exists and is not a socket: not replacing it")
        outer = self

        class Handler(socketserver.StreamRequestHandler):
            def handle(self) -> None:
                for line in self.rfile:
                    if not line.strip():
                        continue
                    try:
                        req = json.loads(line)
                        res = {"ok": True, **outer.dispatch(req)}
                    except Exception as e:  # the channel must survive any bad request
                        res = {"ok": False, "error": f"{type(e).__name__}: {e}"}
                    self.wfile.write((json.dumps(res) + "\n").encode())
                    self.wfile.flush()

        class Server(socketserver.ThreadingMixIn, socketserver.UnixStreamServer):
            daemon_threads = True

        self.server = Server(str(self.path), Handler)
        self.thread = threading.Thread(target=self.server.serve_forever, kwargs={"poll_interval": 0.05},
                                       name="sim-bus-control", daemon=True)

    def start(self) -> None:
        self.thread.start()

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()
        try:
            self.path.unlink()
        except OSError:
            pass

    def _key(self, req: dict[str, Any]) -> int | str:
        if "id" in req:
            return int(req["id"])
        if "joint" in req:
            return str(req["joint"])
        raise ValueError("give the servo as 'id' or 'joint'")

    def dispatch(self, req: dict[str, Any]) -> dict[str, Any]:
        bus = self.bus
        op = req.get("op")
        if op == "ping":
            return {"port": bus.path, "protocol": bus.protocol, "ids": [s.id for s in bus.servos]}
        if op == "truth":
            return bus.truth()
        if op == "bodies":
            return {"bodies": bus.world.free_bodies()}
        if op == "goals":
            goals, nxt = bus.goal_log.since(int(req.get("since", 0)))
            return {"goals": goals, "next": nxt}
        if op == "inject":
            spec = FaultSpec.parse(req["spec"]) if "spec" in req else FaultSpec.from_dict(
                {k: v for k, v in req.items() if k != "op"})
            return {"fault_id": bus.faults.install(spec)}
        if op == "clear":
            return {"cleared": bus.faults.clear(req.get("fault_id"))}
        if op == "faults":
            return {"faults": bus.faults.listing()}
        if op == "set_load":
            s = bus.servo(self._key(req))
            bus.world.set_external_torque(s.joint, float(req["torque"]))
            return {}
        if op == "set_error":
            s = bus.servo(self._key(req))
            bus.world.inject_error(s.joint, str(req.get("error", "overload")))
            return {}
        if op == "counters":
            return bus.stats()
        if op == "registers":
            return bus.registers(self._key(req))
        if op == "power_cycle":
            keys = req.get("ids")
            return {"ids": bus.power_cycle([int(k) for k in keys] if keys else None)}
        if op == "hand":
            return {"reply": bus.hand_commands().run(str(req["command"]))}
        if op == "hand_hold":
            d = req.get("duration")
            return {"duration": bus.hand_commands().hand.move_to(req["q"], None if d is None else float(d))}
        if op == "hand_state":
            h = bus.hand_commands().hand
            return {"holding": h.holding, "target": h.target().tolist(), "goal": h.goal().tolist()}
        if op == "stop":
            self.on_stop()
            return {}
        raise ValueError(f"unknown op {op!r}")
