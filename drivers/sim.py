"""SimDriver: the bus interface straight onto an in-process ``sim.world.World`` (no serial).

The default when no port is given: the controller sees the same ServoBus as
on hardware, with the MuJoCo arm and its servo firmware behind it.

::

    with SimDriver("models/so101/so101.xml", servos, real_time_factor=1.0) as bus:
        bus.torque(True)
        bus.write_goals(bus.read_positions() + 0.1)

Positions are the world's joint angles (the physics truth, there are no
ticks); velocities [rad/s]; loads are the motor torque as a fraction of the
servo's stall torque. A latched servo error makes ``read_state`` raise
ServoFault exactly like the serial drivers; ``status()`` reports it;
``reboot()`` clears it. The world runs in a background thread at ``real_time_factor`` x
real time while the driver is open and stops when it closes (a world passed
in that was already running is left running).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

from armctl.drivers.base import ExitPolicy, JointState, RetryPolicy, ServoBus, ServoSpec, ServoStatus
from armctl.models.errors import ConfigError, HandshakeError, ModelError, ServoFault
from armctl.drivers.motion import glide_to, per_joint
from armctl.drivers.tables import ALL_MODELS, Reg
from armctl.sim.world import World


class SimDriver(ServoBus):
    """Servos of a simulated arm.

    mjcf: the arm's MJCF [path]; servos: joints in bus order (MJCF joint names,
    servo model keys); real_time_factor: sim time per wall time while open; keyframe:
    initial pose; world: an existing World to drive instead of building one
    (its joints must be the servos' joints, in order); max_velocity [rad/s] /
    max_acceleration [rad/s^2], shape (n,): the servos' motion profile; scene: an MJCF whose objects are
    added to the world (``sim.mjcf.load_model``).
    """

    def __init__(
        self,
        mjcf: str | Path | None,
        servos: Sequence[ServoSpec],
        *,
        real_time_factor: float = 1.0,
        keyframe: str | None = None,
        world: World | None = None,
        timestep: float | None = None,
        exit_policy: ExitPolicy = ExitPolicy.HOLD,
        rest_pose: ArrayLike | None = None,
        retry: RetryPolicy = RetryPolicy(),
        max_velocity: ArrayLike | None = None,
        max_acceleration: ArrayLike | None = None,
        scene: str | Path | None = None,
    ) -> None:
        super().__init__(servos, exit_policy=exit_policy, rest_pose=rest_pose, retry=retry)
        if not real_time_factor > 0:
            raise ConfigError(f"real_time_factor must be > 0 (sim time per wall time), got {real_time_factor!r}")
        self.real_time_factor = float(real_time_factor)
        joints = [s.joint for s in self.servos]
        motors = [s.model for s in self.servos]
        if world is None:
            if mjcf is None:
                raise ConfigError("SimDriver needs an MJCF path or a World")
            try:
                world = World(mjcf, joints, motors, timestep=timestep, keyframe=keyframe, scene=scene)
            except FileNotFoundError as e:
                raise ModelError(f"{e}; check [arm].mjcf in arm.toml" if scene is None or Path(scene).is_file() else str(e)) from e
            except (ValueError, KeyError) as e:
                raise ModelError(f"cannot build the simulated arm from {mjcf}: {e}") from e
        elif list(world.joint_names) != joints:
            raise ConfigError(
                f"the world's joints {list(world.joint_names)} are not the servos' joints {joints} (same order)"
            )
        self.world = world
        self._started_world = False
        self._vmax = per_joint(max_velocity, len(self.servos), "max_velocity")
        self._amax = per_joint(max_acceleration, len(self.servos), "max_acceleration")
        self._stall = np.array([spec.stall_torque for spec in world.specs], dtype=float)
        self._index = {s.id: i for i, s in enumerate(self.servos)}

    def __repr__(self) -> str:
        return f"SimDriver({str(self.world.mjcf)!r}, {len(self.servos)} servos, real_time_factor={self.real_time_factor})"

    # ----------------------------------------------------------- lifecycle
    def _connect(self) -> None:
        problems = [
            f"joint {s.joint!r} (id {s.id}): the world runs a {key} model, configured {s.model}"
            for s, key in zip(self.servos, self.world.motor_keys)
            if key != s.model
        ]
        if problems:
            raise HandshakeError(
                "simulated servos differ from the configuration:\n  " + "\n  ".join(problems), problems
            )
        for i in range(len(self.servos)):
            if self._vmax is not None or self._amax is not None:
                self.world.command(
                    i,
                    profile_velocity=None if self._vmax is None else float(self._vmax[i]),
                    profile_acceleration=None if self._amax is None else float(self._amax[i]),
                )
        if not self.world.running:
            self.world.start(self.real_time_factor)
            self._started_world = True

    def _disconnect(self) -> None:
        if self._started_world:
            self.world.stop()
            self._started_world = False

    # ----------------------------------------------------------- behaviour
    def _faults(self, snap: object, which: Sequence[int], state: JointState | None = None) -> None:
        errors = snap.errors  # type: ignore[attr-defined]
        bad = [(i, tuple(sorted(errors[i]))) for i in which if errors[i]]
        if bad:
            i, words = bad[0]
            listed = "; ".join(f"servo {self.servos[k].id} ({self.servos[k].joint}): {', '.join(w)}" for k, w in bad)
            remedy = self.fault_remedy(tuple(self.servos[k].id for k, _ in bad))
            raise ServoFault(
                f"hardware error on {listed}; check load, power and temperature, then {remedy}",
                servo_id=self.servos[i].id,
                errors=words,
                state=state,
            )

    def _read_state(self) -> JointState:
        snap = self.world.snapshot()
        state = JointState(
            positions=np.array(snap.q, dtype=float),
            velocities=np.array(snap.qd, dtype=float),
            loads=np.array(snap.effort, dtype=float) / self._stall,
        )
        self._faults(snap, range(len(self.servos)), state)
        return state

    def _write_goals(self, q: np.ndarray) -> None:
        for i, v in enumerate(q):
            self.world.command(i, goal=float(v))

    def _set_torque(self, enabled: bool) -> None:
        for i in range(len(self.servos)):
            self.world.command(i, torque_enabled=enabled)
        if enabled:
            snap = self.world.snapshot()
            self._faults(snap, [i for i in range(len(self.servos)) if not snap.torque_enabled[i]])

    def _set_current_limit(self, i: int, fraction: float) -> bool:
        # the simulated servo's current loop: the Dynamixel ones with a current sensor, as DynamixelBus
        model = ALL_MODELS[self.servos[i].model]
        if model.vendor != "dynamixel" or model.load_reg is not Reg.PRESENT_CURRENT:
            return False
        self.world.command(i, current_limit=fraction)
        return True

    def _held_goals(self) -> np.ndarray | None:
        snap = self.world.snapshot()
        return np.where(np.asarray(snap.torque_enabled, dtype=bool), np.asarray(snap.goal, dtype=float), np.nan)

    def _status(self) -> list[ServoStatus]:
        snap = self.world.snapshot()
        return [
            ServoStatus(
                joint=s.joint,
                id=s.id,
                errors=tuple(sorted(snap.errors[i])),
                voltage=float(snap.voltage[i]),
                temperature=float(snap.temperature[i]),
                torque_enabled=bool(snap.torque_enabled[i]),
            )
            for i, s in enumerate(self.servos)
        ]

    def _reboot(self, ids: tuple[int, ...]) -> None:
        unknown = [i for i in ids if i not in self._index]
        if unknown:
            raise ConfigError(f"servo ids {unknown} are not configured (ids: {self.ids})")
        was_on = np.asarray(self.world.snapshot().torque_enabled, dtype=bool)
        for sid in ids:
            self.world.reboot(self._index[sid])  # torque off, errors cleared
        snap = self.world.snapshot()
        for sid in ids:  # as the serial drivers do: goal = present, torque back where it was on
            i = self._index[sid]
            if was_on[i]:
                self.world.command(i, goal=float(np.clip(snap.q[i], self.lower[i], self.upper[i])), torque_enabled=True)

    def _go_rest(self) -> None:
        assert self.rest_pose is not None
        glide_to(self, self.rest_pose)
