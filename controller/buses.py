"""The servo bus of an arm: the in-process simulation, or the vendor's driver on a serial port."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Protocol

from armctl.controller.config import ArmConfig
from armctl.controller.userconfig import UserConfig
from armctl.drivers.base import ExitPolicy, ServoBus, ServoSpec

__all__ = ["BusOwner", "open_bus"]


class BusOwner(Protocol):
    """What ``open_bus`` reads of an arm (``controller.arm.Arm``, whose ``open_bus`` this is)."""

    config: ArmConfig
    specs: Sequence[ServoSpec]
    user: UserConfig


def open_bus(
    arm: BusOwner,
    port: str | None = None,
    *,
    real_time_factor: float | None = None,
    exit_policy: ExitPolicy | None = None,
    keyframe: str | None = None,
    scene: Path | None = None,
) -> ServoBus:
    """The bus for ``arm`` (not yet open): the simulation without a port (with a scene's objects when
    given), else the vendor's driver. Unset arguments come from the user's settings (port, exit
    policy, real-time factor of the simulation), then from arm.toml (home, rest)."""
    config, specs, settings = arm.config, arm.specs, arm.user.settings
    policy = exit_policy or settings.exit_policy or ExitPolicy.HOLD
    rest = config.keyframe(config.rest)
    port = port or settings.port
    if port is None:
        from armctl.drivers.sim import SimDriver

        return SimDriver(
            config.mjcf,
            specs,
            real_time_factor=real_time_factor or settings.real_time_factor or 1.0,
            keyframe=keyframe or config.home,
            exit_policy=policy,
            rest_pose=rest,
            scene=scene,
        )
    if config.vendor == "feetech":
        from armctl.drivers.feetech import FeetechBus

        return FeetechBus(port, specs, baud=config.baud, protocol=config.protocol, exit_policy=policy, rest_pose=rest)
    from armctl.drivers.dynamixel import DynamixelBus

    return DynamixelBus(port, specs, baud=config.baud, exit_policy=policy, rest_pose=rest)
