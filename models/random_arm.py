"""Random serial arms for testing and benchmarking the IK on arms it was not tuned on.

``random_arm(seed)`` writes the MJCF of a seeded random serial chain: 5-7 joints (hinges and,
about one in five, slides), each joint's axis a random direction (a third of them along one of the
body's axes, as real arms mostly have), random link offsets (20-250 mm) and body rotations, random
limits (hinges 60-350 deg wide, off-centre; slides 50-300 mm), and a ``tip`` site at a random
offset from the last body. Every body carries a small capsule along its link (no collisions:
``contype`` 0) so the arm can be drawn. The model has a ``home`` keyframe: every joint at zero,
clipped into its range (a range that does not hold zero puts that joint at its nearer limit), so the
benchmark's second start (TRAC-IK's protocol seeds from the mid-range and from ``home``) is defined
on every random arm; it draws nothing from the generator, so the kinematics of a seed do not depend
on it. The same seed gives the same arm on every machine.

::

    from armctl.models.random_arm import random_arm
    path.write_text(random_arm(3))
    chain = Chain.from_mjcf(path, tip="tip")
"""

from __future__ import annotations

import math

import numpy as np

SLIDE_SHARE = 0.2  # the share of joints that are slides
ALIGNED_SHARE = 1.0 / 3.0  # the share of joint axes along one of the body's own axes
JOINTS = (5, 7)  # the number of joints, inclusive


def random_arm(seed: int, joints: int | None = None) -> str:
    """The MJCF text of a random serial arm (``joints`` joints, default 5..7 by the seed)."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(JOINTS[0], JOINTS[1] + 1)) if joints is None else int(joints)
    if n < 1:
        raise ValueError(f"a random arm needs at least one joint, got {n}")
    lines = [f'<mujoco model="random_arm_{seed}">', '  <compiler angle="radian"/>',
             '  <option gravity="0 0 -9.81"/>', "  <worldbody>"]
    depth = "    "
    home: list[float] = []  # every joint's zero, clipped into its range
    offset = _offset(rng, first=True)
    for k in range(n):
        lines.append(f'{depth}<body name="link{k}" pos="{_v(offset)}" quat="{_v(_quat(rng))}">')
        axis = _axis(rng)
        if rng.random() < SLIDE_SHARE:
            lo = float(rng.uniform(-0.15, 0.0))
            hi = lo + float(rng.uniform(0.05, 0.3))
            lines.append(f'{depth}  <joint name="j{k}" type="slide" axis="{_v(axis)}" range="{lo:.4f} {hi:.4f}"/>')
            home.append(_clip_zero(f"{lo:.4f}", f"{hi:.4f}"))
        else:
            width = math.radians(float(rng.uniform(60.0, 350.0)))
            centre = float(rng.uniform(-0.5, 0.5)) * (2.0 * math.pi - width) / 2.0
            lines.append(f'{depth}  <joint name="j{k}" type="hinge" axis="{_v(axis)}" '
                         f'range="{centre - width / 2.0:.4f} {centre + width / 2.0:.4f}"/>')
            home.append(_clip_zero(f"{centre - width / 2.0:.4f}", f"{centre + width / 2.0:.4f}"))
        offset = _offset(rng, first=False)  # to the next joint (or the tip)
        lines.append(f'{depth}  <geom type="capsule" fromto="0 0 0 {_v(offset * 0.9)}" size="0.01" contype="0" '
                     f'conaffinity="0" mass="0.1"/>')
        depth += "  "
    lines.append(f'{depth}<site name="tip" pos="{_v(offset)}" quat="{_v(_quat(rng))}"/>')
    for k in reversed(range(n)):
        depth = depth[:-2]
        lines.append(f"{depth}</body>")
    lines += ["  </worldbody>", "  <keyframe>", f'    <key name="home" qpos="{_v(np.array(home))}"/>',
              "  </keyframe>", "</mujoco>", ""]
    return "\n".join(lines)


def _clip_zero(lower: str, upper: str) -> float:
    """Zero clipped into the range as written in the MJCF (so the keyframe lies exactly inside it)."""
    return min(max(0.0, float(lower)), float(upper))


def _offset(rng: np.random.Generator, *, first: bool) -> np.ndarray:
    """A link offset [m]: 20-250 mm in a random direction (the first link stands up from the base)."""
    length = float(rng.uniform(0.02, 0.25))
    d = rng.normal(size=3)
    if first:
        d[2] = abs(d[2]) + 1.0
    return length * d / np.linalg.norm(d)


def _axis(rng: np.random.Generator) -> np.ndarray:
    if rng.random() < ALIGNED_SHARE:
        a = np.zeros(3)
        a[int(rng.integers(3))] = 1.0
        return a
    d = rng.normal(size=3)
    return d / np.linalg.norm(d)


def _quat(rng: np.random.Generator) -> np.ndarray:
    """A random rotation (unit quaternion w, x, y, z), uniform over rotations."""
    q = rng.normal(size=4)
    return q / np.linalg.norm(q)


def _v(x: np.ndarray) -> str:
    return " ".join(f"{float(v):.6g}" for v in x)
