"""The side panels of ``armctl ui`` (controller/ui_page.py): joints, gripper, saved poses, a live plot, the scene.

- **Joints**: a slider per joint (deg, mm on a slide) within its calibrated limits, set to where the
  arm is after every move; "Move joints" runs ``armctl move --joints``'s plan and checks to them.
- **Gripper** (an arm with a ``[gripper]``): Open, Close (``armctl grip``'s bounded-force close,
  reporting what it holds) and a width slider [mm] with "Grip to width".
- **Poses**: the saved poses (``armctl pose save``) and the model's keyframes; "Go" moves to one as
  ``armctl go NAME`` does.
- **Plot**: the commanded and measured angle of one joint (chosen in a dropdown) over the last move,
  redrawn about ``PLOT_HZ`` times a second while it runs.
- **Scene** (``armctl ui --scene``): the scene's table and objects drawn with the arm, the objects
  following the simulation's physics.

Every button only queues work (``Page.work``); the main thread runs it (``run_work``) with the same
plan and checks as the command, so a refused move says why on the page and nothing moves.
"""

from __future__ import annotations

import math
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import mujoco
import numpy as np

if TYPE_CHECKING:
    from armctl.controller.arm import Arm

PLOT_HZ = 10.0  # how often the live plot is redrawn during a move [Hz]
PLOT_SECONDS = 10.0  # the plot keeps the last this many seconds of a move
SLIDER_STEP_DEG = 0.5
SLIDER_STEP_MM = 0.5


class Panels:
    """The panels of one page; ``work`` items they queue: ("joints", q), ("go", name), ("grip", (action, width))."""

    def __init__(self, server: Any, arm: "Arm", work: Any, poses: Any, q_present: np.ndarray) -> None:
        self.server = server
        self.arm = arm
        self.work = work
        gui = server.gui
        self.slides = [j.is_slide for j in arm.config.joints]
        with gui.add_folder("Joints", expand_by_default=False):
            self.sliders = [self._slider(gui, i, float(q)) for i, q in enumerate(q_present)]
            self.joints_button = gui.add_button("Move joints")
        self.geometry = None
        if arm.config.gripper is not None:
            from armctl.controller import gripper

            self.geometry = gripper.arm_geometry(arm)
            g = self.geometry
            with gui.add_folder("Gripper", expand_by_default=False):
                widest = float(g.widths[-1]) * 1000
                self.width = gui.add_slider("width [mm]", min=max(float(g.widths[0]), 0.0) * 1000, max=widest,
                                            step=0.5, initial_value=widest / 2)
                self.open_button = gui.add_button("Open")
                self.close_button = gui.add_button("Close")
                self.width_button = gui.add_button("Grip to width")
                self.grip_text = gui.add_markdown("")
        names = _pose_names(arm, poses)
        with gui.add_folder("Poses", expand_by_default=False):
            self.pose = gui.add_dropdown("pose", names, initial_value=names[0])
            self.go_button = gui.add_button("Go")
        with gui.add_folder("Plot", expand_by_default=False):
            self.plot_joint = gui.add_dropdown("joint", list(arm.joint_names), initial_value=arm.joint_names[0])
            self.plot = gui.add_uplot(
                data=(np.zeros(1), np.zeros(1), np.zeros(1)),
                series=(_series("t [s]"), _series("commanded", "#1f77b4"), _series("measured", "#d62728")),
                title="commanded vs measured [deg, mm on a slide]", aspect=1.6, scales=_time_axis())
        self._trace: list[tuple[float, np.ndarray, np.ndarray]] = []
        self._trace_lock = threading.Lock()
        self._last_plot = 0.0
        self._wire()

    def _slider(self, gui: Any, i: int, q: float) -> Any:
        """Joint i's slider [deg, mm on a slide] over its calibrated range, at ``q`` [rad or m]."""
        scale = 1000.0 if self.slides[i] else 180.0 / math.pi
        lo, hi = float(self.arm.lower[i]) * scale, float(self.arm.upper[i]) * scale
        unit, step = ("mm", SLIDER_STEP_MM) if self.slides[i] else ("deg", SLIDER_STEP_DEG)
        return gui.add_slider(f"{self.arm.joint_names[i]} [{unit}]", min=lo, max=hi, step=step,
                              initial_value=float(np.clip(q * scale, lo, hi)))

    def _wire(self) -> None:
        @self.joints_button.on_click
        def _(_: Any) -> None:
            self.work.put(("joints", self.slider_goal()))

        @self.go_button.on_click
        def _(_: Any) -> None:
            self.work.put(("go", str(self.pose.value)))

        if self.geometry is not None:
            @self.open_button.on_click
            def _(_: Any) -> None:
                self.work.put(("grip", ("open", None)))

            @self.close_button.on_click
            def _(_: Any) -> None:
                self.work.put(("grip", ("close", None)))

            @self.width_button.on_click
            def _(_: Any) -> None:
                self.work.put(("grip", ("width", float(self.width.value) / 1000.0)))

    # ---------------------------------------------------------- joints
    def slider_goal(self) -> np.ndarray:
        """The sliders' joint values, bus order [rad or m], inside the calibrated limits."""
        q = np.array([s.value / 1000.0 if slide else math.radians(s.value) for s, slide in zip(self.sliders, self.slides)])
        return np.clip(q, self.arm.lower, self.arm.upper)

    def set_sliders(self, q: np.ndarray) -> None:
        """The sliders put where the arm is (after a move)."""
        for s, v, slide in zip(self.sliders, q, self.slides):
            s.value = float(np.clip(v * 1000.0 if slide else math.degrees(v), s.min, s.max))

    # ---------------------------------------------------------- plot
    def start_trace(self) -> None:
        with self._trace_lock:
            self._trace = []
        self._t0 = time.monotonic()

    def tick(self, commanded: np.ndarray, measured: np.ndarray) -> None:
        """One control-loop tick of a move (from the loop's thread): kept, and the plot redrawn at PLOT_HZ."""
        now = time.monotonic()
        with self._trace_lock:
            self._trace.append((now - self._t0, np.array(commanded, dtype=float), np.array(measured, dtype=float)))
            while self._trace and self._trace[-1][0] - self._trace[0][0] > PLOT_SECONDS:
                self._trace.pop(0)
        if now - self._last_plot >= 1.0 / PLOT_HZ:
            self._last_plot = now
            self.redraw()

    def redraw(self) -> None:
        with self._trace_lock:
            trace = list(self._trace)
        if not trace:
            return
        k = list(self.arm.joint_names).index(str(self.plot_joint.value))
        scale = 1000.0 if self.slides[k] else 180.0 / math.pi
        t = np.array([r[0] for r in trace])
        self.plot.data = (t, np.array([r[1][k] for r in trace]) * scale, np.array([r[2][k] for r in trace]) * scale)

    def plotted(self) -> tuple[np.ndarray, ...]:
        """The plot's data as the page has it (time, commanded, measured)."""
        return tuple(np.asarray(d) for d in self.plot.data)


def _series(label: str, stroke: str | None = None) -> Any:
    from viser import uplot

    return uplot.Series(label=label) if stroke is None else uplot.Series(label=label, stroke=stroke, width=2)


def _time_axis() -> Any:
    """The plot's x scale: seconds of the move, not dates (uPlot's default)."""
    from viser import uplot

    return {"x": uplot.Scale(time=False, auto=True)}


def _pose_names(arm: "Arm", poses: Any) -> list[str]:
    """The saved poses then the model's keyframes (home first), as ``armctl go`` takes them."""
    saved = list(arm.user.poses)
    keys = [arm.config.home] + [k for k in poses.keyframes(arm) if k != arm.config.home]
    out = saved + [k for k in keys if k not in saved]
    return out or [arm.config.home]


class SceneView:
    """A scene's table and objects drawn with the arm: the geoms of every body not in the arm's own model,
    the free bodies (the objects) moved to the simulation's poses by ``update(world)``."""

    def __init__(self, server: Any, scene: Path, arm: "Arm") -> None:
        from armctl.controller.ui_page import _rgb, geom_mesh

        self.model = mujoco.MjModel.from_xml_path(str(scene))
        arm_bodies = {arm.chain.model.body(b).name for b in range(arm.chain.model.nbody)}
        data = mujoco.MjData(self.model)
        mujoco.mj_kinematics(self.model, data)
        self.frames: dict[str, Any] = {}
        drawn = 0
        for g in range(self.model.ngeom):
            b = int(self.model.geom_bodyid[g])
            name = self.model.body(b).name
            if (b != 0 and name in arm_bodies) or int(self.model.geom_group[g]) > 2:
                continue
            mesh = geom_mesh(self.model, g)
            if mesh is None:
                continue
            key = name or "world"
            if key not in self.frames:
                self.frames[key] = server.scene.add_frame(f"/scene/{key.replace('/', '_')}", show_axes=False,
                                                          position=tuple(data.xpos[b]), wxyz=tuple(data.xquat[b]))
            server.scene.add_mesh_simple(f"/scene/{key.replace('/', '_')}/g{g}", mesh[0].astype(np.float32),
                                         mesh[1].astype(np.uint32), color=_rgb(self.model, g), flat_shading=True,
                                         position=tuple(self.model.geom_pos[g]), wxyz=tuple(self.model.geom_quat[g]))
            drawn += 1
        self.drawn = drawn

    def update(self, world: Any) -> None:
        """Move the objects to where the physics has them (``World.free_bodies``); nothing on a real bus."""
        if world is None or not hasattr(world, "free_bodies"):
            return
        for name, pose in world.free_bodies().items():
            frame = self.frames.get(name)
            if frame is not None:
                frame.position = tuple(pose["pos"])
                frame.wxyz = tuple(pose["quat"])


def run_work(page: Any, bus: Any, arm: "Arm", rate: float, quit: threading.Event, what: str, payload: Any,
             poses: Any) -> str:
    """Run one item of the page's work (the main thread) as its command would; returns the status line.

    "move" (a Target, as ``armctl move``), "home" / "go" (a keyframe or saved pose, as ``armctl go``),
    "joints" (bus order [rad or m], as ``armctl move --joints``), "grip" ((action, width [m] or None),
    as ``armctl grip``). Refusals raise (ArmError / ValueError) before anything moves."""
    from armctl.controller import gripper
    from armctl.controller.ui_page import move

    if what == "move":
        return move(page, bus, arm, rate, quit, what, lambda q: arm.plan(payload, q), payload.position)
    if what in ("home", "go", "joints"):
        if what == "joints":
            goal = np.asarray(payload, dtype=float)
            arm.check_limits(goal)
        else:
            name = arm.config.home if what == "home" else str(payload)
            goal = poses.resolve(arm, name).q
            what = f"go {name}"
        return move(page, bus, arm, rate, quit, what, lambda q: arm.plan_joints(goal, q), arm.tip_pose(goal)[:3, 3])
    if what == "grip":
        action, width = payload
        geometry = page.panels.geometry if page.panels is not None else gripper.arm_geometry(arm)
        r = gripper.grip(bus, arm.config, geometry, action, width=width)
        text = (f"holding an object about {r.width * 1000:.0f} mm wide" if r.holding
                else "closed on nothing" if action == "close" else f"open {r.width * 1000:.1f} mm")
        if page.panels is not None:
            page.panels.grip_text.content = f"gripper {text} (jaw at {math.degrees(r.angle):.1f} deg)"
        return f"grip {action}: {text}"
    raise ValueError(f"the page asked for {what!r}, which it does not know")
