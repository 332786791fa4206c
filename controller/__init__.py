"""Kinematics, IK, trajectories, the control loop, configuration and the ``armctl`` command.

``connect`` (``controller.session``) opens an arm for moving from Python, ``together``
(``controller.multiarm``) makes several arms' moves start and end at once; they are imported on
first use, so ``import armctl.controller.<module>`` (and the ``armctl`` command) does not load them.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from armctl.controller.session import connect
    from armctl.controller.multiarm import together

__all__ = ["connect", "together"]


def __getattr__(name: str) -> Any:
    if name == "connect":
        from armctl.controller.session import connect

        return connect
    if name == "together":
        from armctl.controller.multiarm import together

        return together
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
