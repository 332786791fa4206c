"""Named poses and joint-space goals: what ``armctl pose``, ``armctl go`` and ``armctl move
--joints / --relative`` move to.

A saved pose is every servo joint's value (the gripper included), bus order, [rad] ([m] on a
slide), read from the arm and kept in the user's file beside the calibration as a
``[poses.NAME]`` table (``controller.userconfig``; one writer for that file). Its name is a simple
identifier that is none of the model's keyframes (``home``, ``rest``, ...), so ``armctl go NAME``
means one thing: a saved pose, else a keyframe.

Frames as in ``controller.kinematics``: W world (the frame ``armctl move X Y Z`` targets, origin
at the arm's base), E tip. Nothing here opens a bus or moves the arm: these functions check
and convert; ``Arm.plan_joints`` / ``Arm.plan`` and ``Arm.execute`` move.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import numpy as np
from numpy.typing import ArrayLike

from armctl.controller.userconfig import POSE_NAME, POSE_NAME_RULE, write_poses
from armctl.models.errors import ConfigError, LimitError

if TYPE_CHECKING:
    from armctl.controller.arm import Arm


@dataclass(frozen=True)
class Goal:
    """Where ``go NAME`` moves: ``q`` bus order, shape (n,) [rad or m]; kind "pose" (saved) or
    "keyframe" (the model's); clipped: for a keyframe, one phrase per joint the calibrated limits
    moved it ("wrist_flex by 22.0 deg to -80.0 deg"), as ``armctl home`` reports them."""

    name: str
    kind: Literal["pose", "keyframe"]
    q: np.ndarray
    clipped: tuple[str, ...] = ()


@dataclass(frozen=True)
class Saved:
    """A pose as ``pose save`` keeps it: ``q`` bus order [rad or m]; ``clipped``: the joints that read
    a hair beyond their calibrated limits (within the bus's margin) and were saved at the limit."""

    name: str
    q: np.ndarray
    path: Path
    replaced: bool
    clipped: tuple[str, ...] = ()


def keyframes(arm: "Arm") -> tuple[str, ...]:
    """The model's keyframe names (``go`` reaches them; no pose may take their names)."""
    m = arm.chain.model
    return tuple(m.key(k).name for k in range(m.nkey) if m.key(k).name)


def check_name(arm: "Arm", name: str) -> str:
    """``name`` if a pose may be saved under it; ValueError (one line) otherwise."""
    if not POSE_NAME.match(name):
        raise ValueError(f"pose name {name!r}: a pose name must be {POSE_NAME_RULE}")
    clash = [k for k in keyframes(arm) if k.casefold() == name.casefold()]
    if clash:
        raise ValueError(
            f"pose name {name!r} is the {arm.config.name}'s keyframe {clash[0]!r} (armctl go {clash[0]} reaches it): "
            "choose another name"
        )
    return name


def saved(arm: "Arm") -> Mapping[str, Mapping[str, float]]:
    """The user's saved poses for this arm: name -> {joint: value [rad or m]}."""
    return arm.user.poses


def pose_q(arm: "Arm", name: str, values: Mapping[str, float]) -> np.ndarray:
    """A saved pose's values in bus order; ConfigError naming the file when its joints are not the arm's."""
    names = arm.joint_names
    where = f"{arm.user.path}: [poses.{name}]"
    unknown = [j for j in values if j not in names]
    if unknown:
        raise ConfigError(f"{where}: {unknown[0]!r} is not a servo joint of the {arm.config.name}; joints: {', '.join(names)}")
    missing = [j for j in names if j not in values]
    if missing:
        raise ConfigError(f"{where}: no value for {', '.join(missing)}; save it again: armctl pose save {name}")
    return np.array([values[j] for j in names], dtype=float)


def resolve(arm: "Arm", name: str) -> Goal:
    """The goal ``go NAME`` moves to: a saved pose as saved (LimitError if it is outside the calibrated
    limits now), or a keyframe clipped into them (as ``armctl home`` / ``rest``); ValueError listing
    what exists for any other name."""
    poses = saved(arm)
    if name in poses:
        q = pose_q(arm, name, poses[name])
        try:
            arm.check_limits(q)
        except LimitError as e:  # saved inside the limits: the calibration has changed since
            raise LimitError(f"pose {name} ({arm.user.path}): {e}: save it again inside the limits") from e
        return Goal(name, "pose", q)
    if name in keyframes(arm):
        goal, clipped = arm.clipped(arm.config.keyframe(name))
        return Goal(name, "keyframe", goal, tuple(clipped))
    exists = f"saved poses: {', '.join(poses) or 'none'} (in {arm.user.path}); keyframes: {', '.join(keyframes(arm))}"
    raise ValueError(f"no pose or keyframe {name!r} for the {arm.config.name}; {exists}")


def to_save(arm: "Arm", name: str, q_present: ArrayLike, margin: float) -> tuple[np.ndarray, tuple[str, ...]]:
    """The present joint values (bus order) as a pose to save, and the joints brought onto a limit.

    A joint that reads up to ``margin`` [rad or m] beyond its calibrated limits (a servo resting on
    its end stop, a reading a tick off) is saved at the limit, so ``go`` can reach it; further out
    is a LimitError naming the joint: ``go`` could never move there.
    """
    check_name(arm, name)
    q = np.asarray(q_present, dtype=float)
    goal, notes = arm.clipped(q)
    for i, (v, lo, hi) in enumerate(zip(q, arm.lower, arm.upper)):
        if v < lo - margin or v > hi + margin:
            raise LimitError(
                f"cannot save pose {name!r}: {arm.joint_names[i]} reads {arm.joint_value(i, v)}, outside its limits "
                f"{arm.joint_value(i, lo, unit=False)} to {arm.joint_value(i, hi)}: move it inside its range first"
            )
    return goal, tuple(notes)


def save(arm: "Arm", name: str, q_present: ArrayLike, margin: float) -> Saved:
    """Save ``q_present`` (bus order [rad or m]) as pose ``name`` in the user's file; returns what was written."""
    q, clipped = to_save(arm, name, q_present, margin)
    poses = {k: dict(v) for k, v in saved(arm).items()}
    replaced = name in poses
    poses[name] = {j: float(v) for j, v in zip(arm.joint_names, q)}
    path = write_poses(arm.user.path, arm.config.name, poses)
    return Saved(name, q, path, replaced, clipped)


def delete(arm: "Arm", name: str) -> Path:
    """Remove pose ``name`` from the user's file; ValueError naming the saved poses when there is none."""
    poses = {k: dict(v) for k, v in saved(arm).items()}
    if name not in poses:
        if name in keyframes(arm):
            raise ValueError(f"{name!r} is a keyframe of the {arm.config.name}'s model, not a saved pose: nothing to delete")
        raise ValueError(f"no saved pose {name!r} in {arm.user.path}; saved poses: {', '.join(poses) or 'none'}")
    del poses[name]
    return write_poses(arm.user.path, arm.config.name, poses)


def joint_goal(arm: "Arm", values: Sequence[float], *, degrees: bool = False) -> np.ndarray:
    """``move --joints Q1 ... Qn``: one value per servo joint in bus order, as bus-order [rad or m].

    degrees: the values are [deg] for hinges and [mm] for slides (as ``armctl where`` prints them);
    else [rad] / [m]. ValueError naming the joints in order when the count is wrong; LimitError
    naming the joint and its limits when a value is outside them (``Arm.plan_joints`` checks too).
    """
    names = arm.joint_names
    unit = "deg (mm on a slide)" if degrees else "rad (m on a slide)"
    if len(values) != len(names):
        raise ValueError(
            f"--joints needs {len(names)} values [{unit}], one per joint of the {arm.config.name} in this order: "
            f"{' '.join(names)}; got {len(values)}"
        )
    q = np.array(values, dtype=float)
    if not np.all(np.isfinite(q)):
        raise ValueError(f"--joints must be finite numbers, got {' '.join(f'{v:g}' for v in q)}")
    if degrees:
        q = np.array([v / 1000.0 if j.is_slide else math.radians(v) for j, v in zip(arm.config.joints, q)])
    try:
        arm.check_limits(q)
    except LimitError as e:
        raise LimitError(f"--joints: {e}") from e
    return q


Frame = Literal["base", "tool"]


def relative_target(arm: "Arm", q_present: ArrayLike, offset: ArrayLike, frame: Frame) -> tuple[np.ndarray, np.ndarray]:
    """``move --relative DX DY DZ``: (p_WE, p_WT) [m], the present tip position and the target
    ``offset`` [m] from it, along the world (base) axes or, with frame "tool", the tip frame's.

    p_WT = p_WE + d_W, where d_W = d (base) or R_WE d (tool: the offset is given in E).
    """
    d = np.asarray(offset, dtype=float).reshape(-1)
    if d.size != 3 or not np.all(np.isfinite(d)):
        raise ValueError(f"--relative must be 3 finite numbers [m], got {' '.join(f'{v:g}' for v in d)}")
    X_WE = arm.tip_pose(q_present)
    d_W = X_WE[:3, :3] @ d if frame == "tool" else d
    return X_WE[:3, 3].copy(), X_WE[:3, 3] + d_W
