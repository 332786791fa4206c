"""The MuJoCo world that stands in for an arm and its servos.

:class:`World` loads an arm's MJCF and drives the named joints with the servo
firmware of :mod:`sim.firmware`, evaluated at every physics step. Readers get
an immutable :class:`Snapshot`; writers (:meth:`World.command` and friends)
are thread-safe, so a wire server, a driver and a test can share one world
while :meth:`World.start` keeps sim time in step with the wall clock.

How the joints are driven: any actuator of the MJCF on a controlled joint is
neutralised at load time (gain and bias zeroed, so it produces no force and
its kp/kv no longer act), and the firmware's torque goes into
``data.qfrc_applied``. One path serves models with position, motor or no
actuators at all; the torque is exact in joint space whatever the actuator's
gear, ctrlrange or forcerange said; and external loads
(:meth:`World.set_external_torque`) share the same array. ``actuator_force``
therefore reads 0 on those actuators: the servo's torque is
``Snapshot.effort``.

Units: joint angles are the MJCF's [rad] (physics truth; ticks live in the
register layer), velocities [rad/s], torques [N·m], time [s].
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import mujoco
import numpy as np
from numpy.typing import ArrayLike

from armctl.sim.render import OffscreenRenderer, require_display, run_viewer, write_png
from armctl.sim.firmware import ERRORS, ServoBank
from armctl.sim.mjcf import controlled_joints, free_bodies, load_model, neutralise_actuators
from armctl.sim.motors import MotorSpec, motor_spec
from armctl.sim.snapshot import Snapshot, WorldStats, bank_snapshot, frozen

# The firmware runs at every physics step; real servo loops run at ~1 kHz, so a
# model's own timestep is capped at this value unless given explicitly.
MAX_DEFAULT_TIMESTEP = 0.002  # [s]


class World:
    """An arm in MuJoCo whose named joints are driven by servo firmware.

    mjcf: path of the MJCF; joints: joint names in bus order; motors: servo
    model keys per joint (see :data:`sim.motors.MOTORS`); timestep [s]:
    physics (and firmware) step, default the model's own capped at 2 ms;
    keyframe: initial pose. At power-on every servo has torque off, its goal
    at the present angle, factory gains and an unlimited profile.

    scene: an MJCF whose worldbody (a table, objects) is added to the arm's world (:func:`load_model`).

    Addition: transmission, per joint, servo shaft radians per joint unit
    (1 for a servo on a hinge; 2π / metres_per_turn for a slide driven by a
    rack and pinion, required for slide joints). Everything the World takes
    and gives is in joint units (rad or m, rad/s or m/s, N·m or N) except the
    PID gains, which are the servo's own (shaft N·m/rad, as
    :func:`sim.motors.gains_from_registers` gives them); the servo shaft
    angle is ``transmission * q``.
    """

    def __init__(self, mjcf: str | Path, joints: Sequence[str], motors: Sequence[str], *,
                 timestep: float | None = None, keyframe: str | None = None,
                 transmission: Sequence[float] | None = None, scene: str | Path | None = None) -> None:
        path = Path(mjcf)
        if not path.is_file():
            raise FileNotFoundError(f"MJCF not found: {path}")
        if scene is not None and not Path(scene).is_file():
            raise FileNotFoundError(f"scene MJCF not found: {scene}")
        if len(joints) != len(motors):
            raise ValueError(f"joints and motors differ in length: {len(joints)} joints, {len(motors)} motors")
        if not joints:
            raise ValueError("joints: at least one joint is needed")
        for key in motors:
            motor_spec(key)  # raises with the known keys
        try:
            self.model: mujoco.MjModel = load_model(path, scene)
        except ValueError as e:
            raise ValueError(f"cannot load MJCF {scene if scene is not None else path}: {' '.join(str(e).split())}") from e
        self.scene = None if scene is None else Path(scene)
        if timestep is not None:
            if not timestep > 0.0:
                raise ValueError(f"timestep must be > 0 [s], got {timestep!r}")
            self.model.opt.timestep = float(timestep)
        elif self.model.opt.timestep > MAX_DEFAULT_TIMESTEP:
            self.model.opt.timestep = MAX_DEFAULT_TIMESTEP
        self.data = mujoco.MjData(self.model)
        self.mjcf = path
        self.joint_names: tuple[str, ...] = tuple(joints)
        self.motor_keys: tuple[str, ...] = tuple(motors)
        m = self.model

        jids, qadr, dadr, ranges, gear = controlled_joints(m, self.joint_names, transmission, path.name)
        self._jids = np.array(jids)
        self._qadr = np.array(qadr)
        self._dadr = np.array(dadr)
        self.joint_range: np.ndarray = frozen(np.array(ranges))  # (n, 2) [rad]; ±inf if unlimited
        # neutralise actuators on the controlled joints (see module docstring)
        self.taken_actuators: tuple[str, ...] = neutralise_actuators(m, jids)

        self._g = np.array(gear)
        self.transmission: np.ndarray = frozen(self._g)  # servo rad per joint unit
        # the MJCF's joint damping seen from the servo shaft
        self._bank = ServoBank(self.motor_keys, model_damping=m.dof_damping[self._dadr] / self._g**2)
        self.n = len(self.joint_names)
        self._external = np.zeros(self.n)
        self._hand: Callable[[float, np.ndarray, np.ndarray, np.ndarray], np.ndarray] | None = None
        self._hand_torque = np.zeros(self.n)

        self._phys_lock = threading.RLock()   # MjData: stepping, reset, rendering
        self._state_lock = threading.Lock()   # firmware RAM/state: commands vs. update
        self._snap_lock = threading.Lock()    # the published snapshot reference
        self._stale = False  # a command changed the state since the snapshot was built
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._steps = 0
        self._overruns = 0
        self._lag = 0.0
        self._real_time_factor = 0.0
        self.max_lag = 0.1  # [s] of sim time the background thread may fall behind before dropping it
        self._mask_words: dict[int, frozenset[str]] = {}
        self._renderer: OffscreenRenderer | None = None
        self.reset(keyframe=keyframe)

    # ---------------------------------------------------------------- loading
    @classmethod
    def from_arm(cls, arm: str | Path, *, timestep: float | None = None,
                 keyframe: str | None = None) -> "World":
        """A world from an arm folder's ``arm.toml`` (an arm name under ``models/`` or a path).

        Reads ``[arm].mjcf`` and the ``[[joint]]`` names, servo keys and
        ``metres_per_turn`` (slide joints: transmission 2π / metres_per_turn).
        """
        from armctl.models import armtoml

        toml_path = armtoml.locate(arm)
        cfg = armtoml.read(toml_path)
        try:
            mjcf = toml_path.parent / cfg["arm"]["mjcf"]
            joints = [j["name"] for j in cfg["joint"]]
            motors = [j["servo"] for j in cfg["joint"]]
            gear = [2.0 * math.pi / float(j["metres_per_turn"]) if "metres_per_turn" in j else 1.0
                    for j in cfg["joint"]]
        except (KeyError, TypeError, ValueError, ZeroDivisionError) as e:
            raise ValueError(f"{toml_path}: needs [arm].mjcf and [[joint]] entries with name and servo ({e})") from e
        return cls(mjcf, joints, motors, timestep=timestep, keyframe=keyframe, transmission=gear)

    @property
    def timestep(self) -> float:
        """Physics and firmware step [s]."""
        return float(self.model.opt.timestep)

    @property
    def specs(self) -> tuple[MotorSpec, ...]:
        """The :class:`sim.motors.MotorSpec` of each joint's servo."""
        return self._bank.specs

    @property
    def time(self) -> float:
        """Present sim time [s]."""
        return float(self.data.time)

    # ------------------------------------------------------------------ state
    def reset(self, q: ArrayLike | None = None, keyframe: str | None = None) -> None:
        """Restart the world: physics at the keyframe (or the model's default pose),
        then the controlled joints at q [rad] if given, at rest; every servo
        powers on (torque off, goal = present angle, errors cleared, ambient
        temperature, no external torque). Settings stay (gains, profile)."""
        if self.running:
            raise RuntimeError("cannot reset while the world is running: stop() first")
        m, d = self.model, self.data
        with self._phys_lock:
            if keyframe is not None:
                kid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_KEY, keyframe)
                if kid < 0:
                    known = [m.key(k).name for k in range(m.nkey)]
                    raise ValueError(f"keyframe {keyframe!r} not in {self.mjcf.name}; keyframes: {', '.join(known) or 'none'}")
                mujoco.mj_resetDataKeyframe(m, d, kid)
            else:
                mujoco.mj_resetData(m, d)
            if q is not None:
                qv = np.asarray(q, dtype=float).reshape(-1)
                if qv.shape != (self.n,):
                    raise ValueError(f"q must have {self.n} angles (one per joint), got shape {qv.shape}")
                d.qpos[self._qadr] = qv
            d.qvel[:] = 0.0
            d.ctrl[:] = 0.0
            d.qfrc_applied[:] = 0.0
            mujoco.mj_forward(m, d)
            with self._state_lock:
                self._bank.reset(d.qpos[self._qadr] * self._g)
                self._external[:] = 0.0
                self._hand_torque = np.zeros(self.n)
                self._steps = 0
                self._publish()

    def snapshot(self) -> Snapshot:
        """The latest consistent snapshot (never waits for a physics step)."""
        if self._stale:  # commands since the last one: built once for all of them (a sync write's six)
            with self._state_lock:
                if self._stale:
                    self._publish_cached()
        with self._snap_lock:
            return self._snap

    def _publish(self) -> None:
        """Build and publish a snapshot; caller holds _state_lock (and the physics is quiescent)."""
        d = self.data
        self._q = d.qpos[self._qadr].copy()
        self._qd = d.qvel[self._dadr].copy()
        self._t = float(d.time)
        self._publish_cached()

    def _publish_cached(self) -> None:
        self._stale = False
        snap = bank_snapshot(self._bank, self._g, self._mask_words, t=self._t, q=self._q, qd=self._qd,
                             external=self._external + self._hand_torque, step=self._steps)
        with self._snap_lock:
            self._snap = snap

    def free_bodies(self) -> dict[str, dict[str, list[float]]]:
        """Each body on a free joint (a scene's objects) by name: ``pos`` [m], ``quat`` (w, x, y, z), world frame."""
        with self._phys_lock:
            return free_bodies(self.model, self.data)

    # --------------------------------------------------------------- commands
    def _index(self, i: int) -> int:
        if not (isinstance(i, (int, np.integer)) and 0 <= i < self.n):
            raise IndexError(f"servo index must be in 0..{self.n - 1}, got {i!r}")
        return int(i)

    def command(self, i: int, *, goal: float | None = None, torque_enabled: bool | None = None,
                profile_velocity: float | None = None, profile_acceleration: float | None = None,
                torque_limit: float | None = None, gains: tuple[float, float, float] | None = None,
                overload_torque: float | None = None, overload_time: float | None = None,
                shutdown: Sequence[str] | None = None, protective_torque: float | None = None,
                moving_threshold: float | None = None, current_limit: float | None = None,
                watchdog: float | None = None, temperature_limit: float | None = None,
                voltage_limits: tuple[float, float] | None = None, dead_zone: tuple[float, float] | None = None,
                min_duty: float | None = None) -> None:
        """Write servo i's settings, SI, thread-safe; None leaves a setting unchanged.

        Joint units (m, m/s, m/s² on a slide). goal [rad]; torque_enabled
        (enabling restarts the profile at the
        present angle; refused while a shutdown error is latched -- check
        ``snapshot().torque_enabled``); profile_velocity [rad/s] and
        profile_acceleration [rad/s²] (0 or inf = unlimited as the vendor
        defines it); torque_limit: duty limit in [0, 1]; gains: (kp, ki, kd)
        in SI, e.g. from :func:`sim.motors.gains_from_registers`.
        Additions: overload_torque (fraction of stall above which the overload
        timer runs), overload_time [s], shutdown (error words that switch the
        torque off), protective_torque (duty limit while "overload" is latched
        without switching torque off: Feetech Protective Torque),
        moving_threshold [rad/s, joint units]; current_limit: output torque
        limit as a fraction of stall (a current loop, see
        :meth:`sim.firmware.ServoBank.set_effort_limit`); watchdog: Bus Watchdog
        time [s] (0 = off, clears its error); temperature_limit [°C];
        voltage_limits (low, high) [V]; dead_zone (above, below the goal)
        [rad, joint units] and min_duty in [0, 1] (Feetech dead zones and
        Minimum Startup Force, see :class:`sim.firmware.ServoBank`). Takes effect from the next physics step; the snapshot
        shows the new goal/torque state at once.
        """
        i = self._index(i)
        if goal is not None and not math.isfinite(goal):
            raise ValueError(f"goal must be finite [rad], got {goal!r}")
        with self._state_lock:
            b = self._bank
            if gains is not None:
                kp, ki, kd = gains
                b.set_gains(i, kp, ki, kd)
            if profile_velocity is not None or profile_acceleration is not None:
                g = abs(float(self._g[i]))
                b.set_profile(i, None if profile_velocity is None else profile_velocity * g,
                              None if profile_acceleration is None else profile_acceleration * g)
            if torque_limit is not None:
                b.set_torque_limit(i, torque_limit)
            if overload_torque is not None or overload_time is not None:
                b.set_overload(i, overload_torque, overload_time)
            if shutdown is not None:
                b.set_shutdown(i, shutdown)
            if protective_torque is not None:
                b.set_protective_torque(i, protective_torque)
            if moving_threshold is not None:
                b.set_moving_threshold(i, moving_threshold * abs(float(self._g[i])))
            if current_limit is not None:
                b.set_effort_limit(i, current_limit)
            if watchdog is not None:
                b.set_watchdog(i, watchdog)
            if temperature_limit is not None:
                b.set_temperature_limit(i, temperature_limit)
            if voltage_limits is not None:
                b.set_voltage_limits(i, *voltage_limits)
            if dead_zone is not None:
                g_abs = abs(float(self._g[i]))
                above, below = dead_zone[0] * g_abs, dead_zone[1] * g_abs
                b.set_dead_zone(i, *((above, below) if self._g[i] > 0 else (below, above)))
            if min_duty is not None:
                b.set_min_duty(i, min_duty)
            g = float(self._g[i])
            if goal is not None:
                b.set_goal(i, goal * g)
            if torque_enabled is not None:
                b.set_torque(i, bool(torque_enabled), float(self._q[i]) * g, float(self._qd[i]) * g)
            self._stale = True  # the next snapshot() shows it

    def feed_watchdog(self, i: int) -> None:
        """A packet reached servo i: its Bus Watchdog count restarts (no lock: one store, on the wire's path)."""
        self._bank.feed_watchdog(i)

    def reboot(self, i: int) -> None:
        """Reboot servo i: latched errors cleared, torque off (settings kept)."""
        i = self._index(i)
        with self._state_lock:
            self._bank.reboot(i, float(self._q[i] * self._g[i]))
            self._publish_cached()

    def inject_error(self, i: int, error: str) -> None:
        """Latch an error word on servo i, as its hardware would (one of :data:`sim.firmware.ERRORS`)."""
        i = self._index(i)
        if error not in ERRORS:
            raise ValueError(f"unknown servo error {error!r}; known errors: {', '.join(ERRORS)}")
        with self._state_lock:
            self._bank.inject_error(i, error)
            self._publish_cached()

    def set_external_torque(self, i: int, torque: float) -> None:
        """Extra load on joint i [N·m] (N on a slide; persists until changed; 0 removes it)."""
        i = self._index(i)
        if not math.isfinite(torque):
            raise ValueError(f"torque must be finite [N·m], got {torque!r}")
        with self._state_lock:
            self._external[i] = float(torque)
            self._publish_cached()

    def set_hand(self, hand: Callable[[float, np.ndarray, np.ndarray, np.ndarray], np.ndarray] | None) -> None:
        """A hand on the arm (:class:`sim.hand.Hand`), or None to let go.

        At every physics step ``hand(t, q, qd, bias)`` gives an external torque
        per joint [N·m] (N on a slide) from sim time t [s], the joints' q
        [rad or m] and qd, and the model's gravity and velocity terms there
        (``qfrc_bias``); it adds to :meth:`set_external_torque`'s load and
        shows in ``Snapshot.external``.
        """
        with self._state_lock:
            self._hand = hand
            if hand is None:
                self._hand_torque = np.zeros(self.n)

    def set_supply_voltage(self, volts: float, i: int | None = None) -> None:
        """Addition: the supply voltage [V] of servo i (or all); outside a servo's range it reports "input_voltage"."""
        if not (math.isfinite(volts) and volts >= 0.0):
            raise ValueError(f"supply voltage must be finite and >= 0 [V], got {volts!r}")
        with self._state_lock:
            if i is None:
                self._bank.supply_voltage[:] = volts
            else:
                self._bank.supply_voltage[self._index(i)] = volts

    # --------------------------------------------------------------- stepping
    def _step_once(self) -> None:
        """One physics step with the firmware evaluated first; caller holds _phys_lock."""
        d = self.data
        g = self._g
        q = d.qpos[self._qadr] * g      # servo shaft angle [rad]
        qd = d.qvel[self._dadr] * g
        hand = self._hand
        if hand is not None:  # outside the state lock: the hand may read the snapshot
            tau = np.asarray(hand(float(d.time), d.qpos[self._qadr].copy(), d.qvel[self._dadr].copy(),
                                  d.qfrc_bias[self._dadr].copy()), dtype=float)
        with self._state_lock:
            out = self._bank.update(q, qd, self.model.opt.timestep)
            if hand is not None and self._hand is hand:
                self._hand_torque = tau
            d.qfrc_applied[self._dadr] = out.torque * g + self._external + self._hand_torque
        mujoco.mj_step(self.model, d)
        with self._state_lock:
            self._steps += 1
            self._publish()

    def step(self, duration: float) -> None:
        """Advance sim time by ``duration`` [s] (rounded to whole steps), deterministically."""
        if self.running:
            raise RuntimeError("the world is running in the background: stop() before step()")
        if not (math.isfinite(duration) and duration >= 0.0):
            raise ValueError(f"duration must be finite and >= 0 [s], got {duration!r}")
        n = int(round(duration / self.model.opt.timestep))
        with self._phys_lock:
            for _ in range(n):
                self._step_once()

    @property
    def running(self) -> bool:
        """True while the background thread of :meth:`start` steps the world."""
        return self._thread is not None and self._thread.is_alive()

    def start(self, real_time_factor: float = 1.0) -> None:
        """Step in a background thread keeping sim time = real_time_factor × wall time.

        If the physics cannot keep up (behind by more than ``max_lag`` [s] of
        sim time), the lag is dropped and ``stats.overruns`` counts it; readers
        are never blocked.
        """
        if not (math.isfinite(real_time_factor) and real_time_factor > 0.0):
            raise ValueError(f"real_time_factor must be > 0, got {real_time_factor!r}")
        if self.running:
            raise RuntimeError("the world is already running")
        self._stop.clear()
        self._real_time_factor = float(real_time_factor)
        self._thread = threading.Thread(target=self._run, args=(float(real_time_factor),), name="sim-world", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop the background thread (no-op if not running)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        self._thread = None

    def _run(self, real_time_factor: float) -> None:
        dt = self.model.opt.timestep
        wall0 = time.perf_counter()
        sim0 = self.data.time
        batch = max(1, int(0.005 / dt))  # steps between clock checks (~5 ms sim)
        while not self._stop.is_set():
            target = sim0 + real_time_factor * (time.perf_counter() - wall0)
            behind = target - self.data.time
            self._lag = max(behind, 0.0)
            if behind > self.max_lag:
                self._overruns += 1
                wall0 = time.perf_counter()
                sim0 = self.data.time
                continue
            n = min(int(behind / dt), batch)
            if n <= 0:
                time.sleep(min(dt / real_time_factor, 0.002))
                continue
            with self._phys_lock:
                for _ in range(n):
                    self._step_once()

    @property
    def stats(self) -> WorldStats:
        """Step and real-time counters."""
        return WorldStats(steps=self._steps, overruns=self._overruns, lag=self._lag,
                          running=self.running, real_time_factor=self._real_time_factor if self.running else 0.0)

    def __enter__(self) -> "World":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Stop stepping and free the renderer."""
        self.stop()
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # ------------------------------------------------------------ rendering
    def render(self, path: str | Path | None = None, *, width: int = 640, height: int = 480,
               camera: str | int | None = None) -> np.ndarray:
        """Offscreen image of the present state, shape (height, width, 3) uint8; written
        as PNG to ``path`` if given. Needs OpenGL (``MUJOCO_GL=egl`` or
        ``osmesa`` headless); raises :class:`sim.render.RenderError` otherwise."""
        if self._renderer is None or self._renderer.size != (width, height):
            if self._renderer is not None:
                self._renderer.close()
            self._renderer = OffscreenRenderer(self.model, width, height)
        with self._phys_lock:
            img = self._renderer.render(self.data, camera)
        if path is not None:
            write_png(path, img)
        return img

    def viewer(self, real_time_factor: float = 1.0) -> None:
        """Open MuJoCo's interactive viewer (needs a display) and run until it is closed.

        Steps the world in the background at ``real_time_factor`` if it is not running already.
        """
        require_display()
        started = not self.running
        if started:
            self.start(real_time_factor)
        try:
            run_viewer(self.model, self.data, self._phys_lock)
        finally:
            if started:
                self.stop()
