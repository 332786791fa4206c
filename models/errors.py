"""The one error tree of armctl.

It lives at the bottom of the import graph (controller, drivers and sim may all import models/,
and this module imports nothing of the project), so the pure math of the kinematics raises the
same errors as the drivers without depending on them.

Exceptions are for misuse and faults; an IK target that cannot be reached is a
result, not an exception. Every class here derives from ``ArmError`` so a
caller can catch all of armctl's failures in one place; the CLI maps them to
exit codes (2 config/usage, 3 hardware/communication).
"""

from __future__ import annotations


class ArmError(Exception):
    """Root of every error armctl raises on purpose."""


class ConfigError(ArmError, ValueError):
    """A configuration file or value is wrong (names the file, key and value)."""


class ModelError(ArmError, ValueError):
    """An MJCF model does not load, or a frame/joint/site named in it does not exist."""


class LimitError(ArmError, ValueError):
    """A command would put a joint outside its limits; nothing was sent."""


class NotConnectedError(ArmError):
    """The bus is used before ``open()`` or after ``close()``."""


class CommError(ArmError):
    """Communication with a servo failed after bounded retries.

    Carries the servo id (``None`` for the whole bus), the register name and the
    number of attempts made, so a message can say exactly what failed.
    """

    def __init__(
        self,
        message: str,
        *,
        servo_id: int | None = None,
        register: str | None = None,
        attempts: int = 0,
    ) -> None:
        super().__init__(message)
        self.servo_id = servo_id
        self.register = register
        self.attempts = attempts


class PortError(CommError):
    """The serial port cannot be opened, is busy, or vanished."""


class HandshakeError(CommError):
    """Connecting found missing, duplicate or wrong servos (every problem listed)."""

    def __init__(self, message: str, problems: list[str]) -> None:
        super().__init__(message)
        self.problems = list(problems)


class ServoFault(ArmError):
    """A servo reports a hardware error (overload, overheating, voltage, ...).

    ``state``: what the read that found the error returned besides it (a
    ``drivers.base.JointState``), where the error came with a state read, else None.
    """

    def __init__(self, message: str, *, servo_id: int, errors: tuple[str, ...], state: object | None = None) -> None:
        super().__init__(message)
        self.servo_id = servo_id
        self.errors = tuple(errors)
        self.state = state
