"""A picture of one move: joint angles over time and a 3-D stick view of the arm.

``armctl move ... --plot out.png`` writes it. Left: each joint's commanded
(dashed) and measured (solid) angle [deg] against time [s], from the move's
``MoveReport.history``. Right: the arm at the start (grey) and at the goal
(blue) as sticks through its bodies, from MuJoCo's forward kinematics
(``mj_kinematics`` on a private ``MjData``), the measured tip path and the
target; drawn with an orthographic projection (no OpenGL needed).

matplotlib is an optional dependency (``pip install 'armctl[plot]'``), used
with its Agg backend so no display is needed; :func:`require` says clearly
when it is missing, before anything moves.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import mujoco
import numpy as np
from numpy.typing import ArrayLike

from armctl.controller import checks
from armctl.models.errors import ConfigError

if TYPE_CHECKING:
    from armctl.controller.arm import Arm
    from armctl.controller.loop_types import MoveReport

INSTALL_HINT = "pip install 'armctl[plot]'"


class PlotUnavailable(ConfigError):
    """matplotlib is not installed (or the output path is unusable)."""


def require(path: str | Path | None = None) -> None:
    """Raise PlotUnavailable unless a plot can be written (matplotlib importable, folder exists)."""
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        raise PlotUnavailable(f"--plot needs matplotlib, which is not installed: {INSTALL_HINT}") from None
    if path is not None:
        folder = Path(path).expanduser().resolve().parent
        if not folder.is_dir():
            raise PlotUnavailable(f"--plot: folder {folder} does not exist")


def _pyplot() -> Any:
    require()
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def stick_points(model: mujoco.MjModel, joint_names: tuple[str, ...], tip: str, q: ArrayLike) -> np.ndarray:
    """World positions [m] of the bodies from the root to the tip (then the tip itself), shape (k, 3),
    for servo joint values q (bus order) [rad]; other joints at the model's qpos0."""
    data = mujoco.MjData(model)
    data.qpos[:] = checks.full_qpos(model, joint_names, np.asarray(q, dtype=float))
    mujoco.mj_kinematics(model, data)
    sid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, tip)
    body = int(model.site_bodyid[sid]) if sid >= 0 else mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, tip)
    end = data.site_xpos[sid].copy() if sid >= 0 else data.xpos[body].copy()
    path = []
    while body > 0:
        path.append(body)
        body = int(model.body_parentid[body])
    pts = [data.xpos[b].copy() for b in reversed(path)] + [end]
    if len(pts) > 1 and np.linalg.norm(pts[0]) > 1e-9:
        pts.insert(0, np.array([pts[0][0], pts[0][1], 0.0]))  # down to the floor under the base
    return np.array(pts)


def plot_move(
    path: str | Path,
    arm: "Arm",
    report: "MoveReport",
    q_start: ArrayLike,
    q_goal: ArrayLike,
    *,
    target: ArrayLike | None = None,
    dpi: int = 100,
) -> Path:
    """Write the PNG for a finished move; returns its path.

    q_start / q_goal: bus-order joint values [rad] (the start drawn is the first measured
    pose of the history when there is one); target: the tip target p_WT [m].
    """
    plt = _pyplot()
    h = report.history
    names = arm.joint_names
    fig = plt.figure(figsize=(11.0, 4.6), dpi=dpi)
    try:
        ax = fig.add_subplot(1, 2, 1)
        colours = plt.get_cmap("tab10")
        for i, name in enumerate(names):
            c = colours(i % 10)
            ax.plot(h.times, np.degrees(h.commanded[:, i]), "--", color=c, linewidth=1.2)
            ax.plot(h.times, np.degrees(h.measured[:, i]), "-", color=c, linewidth=1.8, label=name)
        ax.set_xlabel("time [s]")
        ax.set_ylabel("joint angle [deg]")
        ax.set_title("commanded (dashed) and measured (solid)")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, loc="best")

        ax3 = fig.add_subplot(1, 2, 2, projection="3d", proj_type="ortho")
        model = arm.chain.model
        # the pose the motion began from (the arm may have settled a little since q_start was read)
        first = h.measured[0] if len(h.measured) else np.asarray(q_start, dtype=float)
        start = stick_points(model, names, arm.config.tip, first)
        goal = stick_points(model, names, arm.config.tip, q_goal)
        ax3.plot(*start.T, "-o", color="0.6", linewidth=4, markersize=4, label="start")
        ax3.plot(*goal.T, "-o", color="tab:blue", linewidth=2.5, markersize=4, label="goal")
        if not arm.kinematic_only and len(h.measured):
            tips = np.array([arm.tip_pose(q)[:3, 3] for q in h.measured])
            ax3.plot(*tips.T, "-", color="tab:orange", linewidth=1.5, label="tip (measured)")
        pts = [start, goal]
        if target is not None:
            t = np.asarray(target, dtype=float)
            ax3.scatter([t[0]], [t[1]], [t[2]], marker="x", s=60, color="tab:red", label="target")
            pts.append(t[None, :])
        allp = np.vstack(pts)
        lo, hi = allp.min(axis=0), allp.max(axis=0)
        centre, half = 0.5 * (lo + hi), max(0.5 * float(np.max(hi - lo)), 0.05) * 1.1
        ax3.set_xlim(centre[0] - half, centre[0] + half)
        ax3.set_ylim(centre[1] - half, centre[1] + half)
        ax3.set_zlim(centre[2] - half, centre[2] + half)
        ax3.set_box_aspect((1, 1, 1))
        ax3.locator_params(nbins=4)
        ax3.tick_params(labelsize=7)
        ax3.view_init(elev=16, azim=-72)  # from the front-right, a little above: the arm's side view
        ax3.set_xlabel("x [m]")
        ax3.set_ylabel("y [m]")
        ax3.set_zlabel("z [m]")
        ax3.set_title(f"{arm.config.name}: start and goal")
        ax3.legend(fontsize=7, loc="upper left")
        fig.tight_layout()
        out = Path(path).expanduser()
        fig.savefig(out, format="png", dpi=dpi)
    finally:
        plt.close(fig)
    return out
