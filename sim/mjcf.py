"""Reading an arm's MJCF for the World: the model (with a scene), its servo-driven joints, their actuators."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import mujoco

SCENE_PREFIX = "scene/"


def load_model(mjcf: str | Path, scene: str | Path | None = None) -> mujoco.MjModel:
    """The arm's MJCF, with a scene's worldbody (a table, objects) added to its world when given.

    The scene's names get the prefix ``scene/`` (``scene/cube``); the arm's keyframes keep their
    joint values and give the scene's joints their MJCF pose (MuJoCo fills a keyframe's missing
    qpos from qpos0).
    """
    if scene is None:
        return mujoco.MjModel.from_xml_path(str(mjcf))
    spec = mujoco.MjSpec.from_file(str(mjcf))
    objects = mujoco.MjSpec.from_file(str(scene))
    spec.attach(objects, prefix=SCENE_PREFIX, frame=spec.worldbody.add_frame())
    return spec.compile()


def controlled_joints(m: mujoco.MjModel, names: Sequence[str], transmission: Sequence[float] | None, source: str,
                      ) -> tuple[list[int], list[int], list[int], list[tuple[float, float]], list[float]]:
    """The joints a servo drives, by name: (joint ids, qpos addresses, dof addresses, ranges [rad or m]
    (±inf if unlimited), transmission [servo rad per joint unit]); ``ValueError`` naming what is wrong
    (``source``: the MJCF's name, for the message)."""
    jids, qadr, dadr, ranges = [], [], [], []
    for name in names:
        jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)
        if jid < 0:
            known = [m.joint(k).name for k in range(m.njnt)]
            raise ValueError(f"joint {name!r} not in {source}; joints there: {', '.join(known)}")
        if int(m.jnt_type[jid]) not in (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)):
            raise ValueError(f"joint {name!r} is not a hinge or slide joint; a servo drives one degree of freedom")
        jids.append(jid)
        qadr.append(m.jnt_qposadr[jid])
        dadr.append(m.jnt_dofadr[jid])
        lo, hi = m.jnt_range[jid] if m.jnt_limited[jid] else (-math.inf, math.inf)
        ranges.append((float(lo), float(hi)))
    if transmission is None:
        gear = [1.0] * len(jids)
        for name, jid in zip(names, jids):
            if int(m.jnt_type[jid]) == int(mujoco.mjtJoint.mjJNT_SLIDE):
                raise ValueError(f"joint {name!r} is a slide joint: give transmission= (servo rad per metre, "
                                 "2*pi / metres_per_turn), or load the arm with World.from_arm")
    else:
        gear = [float(g) for g in transmission]
        if len(gear) != len(jids) or not all(math.isfinite(g) and g != 0.0 for g in gear):
            raise ValueError(f"transmission needs {len(jids)} finite non-zero ratios, got {list(transmission)}")
    if len(set(jids)) != len(jids):
        raise ValueError(f"joints listed twice: {list(names)}")
    return jids, qadr, dadr, ranges, gear


def neutralise_actuators(m: mujoco.MjModel, jids: Sequence[int]) -> tuple[str, ...]:
    """Zero the gain and bias of every actuator on joints ``jids`` (they produce no force; the firmware's
    torque goes into ``qfrc_applied``, see sim.world); returns their names."""
    taken = []
    for a in range(m.nu):
        if int(m.actuator_trntype[a]) in (int(mujoco.mjtTrn.mjTRN_JOINT), int(mujoco.mjtTrn.mjTRN_JOINTINPARENT)) \
                and int(m.actuator_trnid[a, 0]) in jids:
            m.actuator_gainprm[a, :] = 0.0
            m.actuator_biasprm[a, :] = 0.0
            m.actuator_gaintype[a] = int(mujoco.mjtGain.mjGAIN_FIXED)
            m.actuator_biastype[a] = int(mujoco.mjtBias.mjBIAS_NONE)
            taken.append(m.actuator(a).name or f"actuator{a}")
    return tuple(taken)


def free_bodies(m: mujoco.MjModel, d: mujoco.MjData) -> dict[str, dict[str, list[float]]]:
    """Each body on a free joint (a scene's objects) by name: ``pos`` [m], ``quat`` (w, x, y, z), world frame."""
    out = {}
    for j in range(m.njnt):
        if int(m.jnt_type[j]) == int(mujoco.mjtJoint.mjJNT_FREE):
            b = int(m.jnt_bodyid[j])
            out[m.body(b).name] = {"pos": d.xpos[b].tolist(), "quat": d.xquat[b].tolist()}
    return out
