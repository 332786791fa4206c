"""``armctl workspace``: where the arm can put its tip, with the checks ``move`` makes, as two slices.

A grid of targets on two planes through the base -- a top view (x, y) at height ``z`` and a side view
(x, z) at ``y`` -- is solved at once (``ik.solve_many``) for the tool direction asked (``--axis``, or
``--rpy`` for the whole orientation; by default as ``move`` does without one: the arm's approach
direction turned towards each target, else the position alone), inside the servos' calibrated ranges.
Each point that IK reaches is then checked as ``move`` checks a goal (``checks.check_goal``: collisions
with itself and the floor, holding torque within 80 % of the servos' stall torque). A point is

- ``reachable``: IK reaches it and holding the arm there passes the checks;
- ``refused``: IK reaches it but the goal collides or needs too much torque (``move`` refuses it);
- ``unreachable``: no configuration within the ranges puts the tip there.

``--plot FILE`` draws both slices coloured by that, with the arm at its ``home`` pose drawn in;
``--json`` gives the grids.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import mujoco
import numpy as np

from armctl.controller import checks
from armctl.controller.cli_common import arm_from

if TYPE_CHECKING:
    from armctl.controller.arm import Arm

UNREACHABLE, REFUSED, REACHABLE = 0, 1, 2
STATUS = ("unreachable", "refused", "reachable")
_RESTARTS = 6  # attempts after the seed per grid point
_TOLERANCE = 1e-4  # [m] (and rad): reached, as ``armctl move`` plans it (arm._POSITION_TOLERANCE and 1 deg are looser)


@dataclass(frozen=True)
class Slice:
    """One plane of the grid: ``name`` ("top" or "side"), its axes ("x", "y") or ("x", "z"), the fixed
    coordinate's value ``level`` [m], grid coordinates ``u`` and ``v`` [m], and ``status`` per point,
    shape (len(v), len(u)) (UNREACHABLE, REFUSED, REACHABLE)."""

    name: str
    axes: tuple[str, str]
    level: float
    u: np.ndarray
    v: np.ndarray
    status: np.ndarray

    def counts(self) -> dict[str, int]:
        return {s: int(np.sum(self.status == k)) for k, s in enumerate(STATUS)}


def reach(arm: "Arm") -> float:
    """The farthest the tip gets from the base [m], over the chain's lookup table."""
    return arm.solver.table.reach


def _grid(lo: float, hi: float, step: float) -> np.ndarray:
    n = max(2, int(math.floor((hi - lo) / step + 1e-9)) + 1)
    return lo + step * np.arange(n)


def compute(arm: "Arm", *, step: float, z: float, y: float, axis: np.ndarray | None = None,
            rotation: np.ndarray | None = None) -> list[Slice]:  # fmt: skip
    """The top slice at height ``z`` and the side slice at ``y`` [m], ``step`` [m] apart; ``axis``: the
    tool axis's world direction, or ``rotation``: the tip's, (3, 3); neither: as ``move`` does."""
    arm.require_driven_chain()
    r = reach(arm) * 1.05
    top_u, top_v = _grid(-r, r, step), _grid(-r, r, step)  # around the base, at the world's origin
    side_u, side_v = top_u, _grid(0.0, r, step)
    planes = [
        ("top", ("x", "y"), z, top_u, top_v, lambda U, V: np.stack([U, V, np.full_like(U, z)], axis=-1)),
        ("side", ("x", "z"), y, side_u, side_v, lambda U, V: np.stack([U, np.full_like(U, y), V], axis=-1)),
    ]
    points = []
    for _, _, _, u, v, make in planes:
        U, V = np.meshgrid(u, v)
        points.append(make(U, V).reshape(-1, 3))
    p = np.concatenate(points)
    status = _status(arm, p, axis, rotation)
    out, k = [], 0
    for name, axes, level, u, v, _ in planes:
        m = len(u) * len(v)
        out.append(Slice(name, axes, level, u, v, status[k : k + m].reshape(len(v), len(u))))
        k += m
    return out


def _status(arm: "Arm", points: np.ndarray, axis: np.ndarray | None, rotation: np.ndarray | None) -> np.ndarray:
    status = np.full(len(points), UNREACHABLE)
    near = np.flatnonzero(np.linalg.norm(points - arm.X_WB[:3, 3], axis=1) <= 1.02 * reach(arm))  # farther: out of reach
    R_BW, p_BW = arm.X_BW[:3, :3], arm.X_BW[:3, 3]
    p = points[near] @ R_BW.T + p_BW  # the grid is in the world, the chain solves in its base frame
    lower, upper = arm.ik_limits()
    # a few restarts from the lookup table's nearest configurations: a grid point they all miss is taken
    # as out of reach (a target's own `armctl ik` searches longer)
    common = dict(limits=(lower, upper), position_tolerance=_TOLERANCE, orientation_tolerance=_TOLERANCE,
                  tool_axis=arm.config.tool_axis, max_restarts=_RESTARTS)  # fmt: skip
    if rotation is not None:
        X = np.broadcast_to(np.eye(4), (len(p), 4, 4)).copy()
        X[:, :3, :3], X[:, :3, 3] = R_BW @ rotation, p
        res = arm.solver.solve_many(X, mode="pose", **common)
        q, ok = res.q, res.success
    elif axis is not None:
        res = arm.solver.solve_many(p, mode="axis", axis=R_BW @ axis, **common)
        q, ok = res.q, res.success
    else:
        if arm.config.ik_mode == "axis":
            directions = np.array([arm._approach(x) for x in points[near]]) @ R_BW.T
            res = arm.solver.solve_many(p, mode="axis", axis=directions, **common)
        else:
            res = arm.solver.solve_many(p, mode="position", **common)
        q, ok = res.q.copy(), res.success.copy()
        if arm.config.ik_mode == "axis" and (~ok).any():  # move falls back to the position alone
            rest = arm.solver.solve_many(p[~ok], mode="position", **common)
            q[~ok], ok[~ok] = rest.q, rest.success
    home = arm.config.keyframe(arm.config.home)
    model = arm.chain.model
    data = mujoco.MjData(model)
    for i in np.flatnonzero(ok):
        goal = arm.bus_q(q[i], home)
        full = checks.full_qpos(model, arm.joint_names, goal)
        refused = checks.check_goal(model, full, arm.joint_names, arm.stall, data=data)
        status[near[i]] = REFUSED if refused else REACHABLE
    return status


def plot(path: str | Path, arm: "Arm", slices: list[Slice], title: str) -> None:
    """Both slices coloured by status, the arm at ``home`` drawn in, to a PNG."""
    from matplotlib.colors import ListedColormap

    from armctl.controller.plot import _pyplot, stick_points

    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 5.2))
    cmap = ListedColormap(["#eeeeee", "#f2a65a", "#4c9f70"])
    sticks = stick_points(arm.chain.model, arm.joint_names, arm.config.tip, arm.config.keyframe(arm.config.home))
    for ax, s in zip(axes, slices):
        du, dv = s.u[1] - s.u[0], s.v[1] - s.v[0]
        ax.imshow(s.status, origin="lower", cmap=cmap, vmin=0, vmax=2, interpolation="nearest",
                  extent=(s.u[0] - du / 2, s.u[-1] + du / 2, s.v[0] - dv / 2, s.v[-1] + dv / 2))  # fmt: skip
        a, b = ("xy" if s.name == "top" else "xz")
        ax.plot(sticks[:, "xyz".index(a)], sticks[:, "xyz".index(b)], "-o", color="#1f3b73", lw=2.5, ms=4,
                label=f"{arm.config.home} pose")  # fmt: skip
        ax.plot([0], [0], "k+", ms=10)
        fixed = "z" if s.name == "top" else "y"
        c = s.counts()
        ax.set_title(f"{'top view' if s.name == 'top' else 'side view'}, {fixed} = {s.level:.3f} m: "
                     f"{c['reachable']} reachable, {c['refused']} refused")  # fmt: skip
        ax.set_xlabel(f"{a} [m]")
        ax.set_ylabel(f"{b} [m]")
        ax.set_aspect("equal")
        ax.legend(loc="upper right", fontsize=8)
    handles = [plt.Rectangle((0, 0), 1, 1, color=cmap(k)) for k in (2, 1, 0)]
    fig.legend(handles, ["reachable", "refused (collision or holding torque)", "unreachable"], loc="lower center", ncol=3)
    fig.suptitle(title)
    fig.tight_layout(rect=(0, 0.06, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def cmd_workspace(args: argparse.Namespace, out: Any) -> int:
    from armctl.controller.target import Target

    if getattr(args, "scene", None):
        raise ValueError("workspace does not take --scene: it checks the arm against its own model (itself and the "
                         "floor), as move's plan does; a scene's objects are not in its checks")
    for name in ("z", "y", "step"):
        if not math.isfinite(getattr(args, name)):
            raise ValueError(f"--{name} must be a number of metres, got {getattr(args, name):g}")
    if not 0.002 <= args.step <= 0.2:
        raise ValueError(f"--step must be within 0.002..0.2 m, got {args.step:g}")
    if args.plot:
        from armctl.controller.plot import require

        require(args.plot)
    arm = arm_from(args)
    axis = rotation = None
    if args.axis is not None:
        axis = Target.parse((0.0, 0.0, 0.0), axis=args.axis).axis
        orientation = f"tool axis along ({axis[0]:.2f}, {axis[1]:.2f}, {axis[2]:.2f})"
    elif args.rpy is not None:
        rotation = Target.parse((0.0, 0.0, 0.0), rpy=args.rpy).rotation
        orientation = f"orientation rpy ({args.rpy[0]:.2f}, {args.rpy[1]:.2f}, {args.rpy[2]:.2f})"
    else:
        orientation = "tool axis as move points it (approach direction, else any)"
    slices = compute(arm, step=args.step, z=args.z, y=args.y, axis=axis, rotation=rotation)
    out.data.update(arm=arm.config.name, orientation=orientation, step=args.step, status_codes=list(STATUS),
                    slices=[{"name": s.name, "axes": list(s.axes), "level": s.level, "u": s.u.round(6).tolist(),
                             "v": s.v.round(6).tolist(), "counts": s.counts(), "status": s.status.tolist()}
                            for s in slices])  # fmt: skip
    out.say(f"{arm.config.name} workspace, {orientation}, grid {args.step * 1000:.0f} mm:")
    for s in slices:
        c = s.counts()
        fixed = "z" if s.name == "top" else "y"
        out.say(f"  {s.name:4s} ({s.axes[0]}, {s.axes[1]}) at {fixed} = {s.level:.3f} m: {c['reachable']} reachable, "
                f"{c['refused']} refused (collision or holding torque), {c['unreachable']} unreachable")  # fmt: skip
    if args.plot:
        plot(args.plot, arm, slices, f"{arm.config.name}: {orientation}")
        out.say(f"plot written to {args.plot}")
    return 0
