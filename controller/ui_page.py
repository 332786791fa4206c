"""The page of ``armctl ui`` (controller/ui.py): the arm drawn live, the target, the ghost, the buttons (viser).

The page draws the arm from its MJCF geoms at the joint angles read from the bus (about 30 Hz),
a target gizmo to drag (or its position typed in), and a ghost arm at the goal ``armctl move``
would plan for that target: green when the plan passes move's checks (IK, calibrated limits,
collisions, holding torque, the path), red with the reason when it does not. Move runs that
plan (``Arm.plan`` then ``Arm.execute``, as ``armctl move``); Stop decelerates the arm to a halt
and holds it (the control loop's stop); Home moves to the home keyframe as ``armctl home`` does.

Threads: the main thread owns the bus (reads it at ``VIEW_HZ`` and runs the moves); a solver
thread plans the latest target with its own ``Arm`` (so it never shares the mover's model
data); viser's threads run the callbacks, which only queue work. Ctrl-C (or SIGTERM) stops a
move smoothly and ends the server with the arm held.

Units: [m] and [rad] in the world frame of ``armctl move``; the page shows deg and mm.
"""

from __future__ import annotations

import math
import queue
import threading
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import mujoco
import numpy as np

from armctl.controller import checks
from armctl.controller.execute import plan_and_execute
from armctl.models.errors import ArmError, CommError, NotConnectedError, ServoFault

if TYPE_CHECKING:
    from armctl.controller.arm import Arm
    from armctl.controller.target import Target

VIEW_HZ = 30.0  # how often the page's arm follows the bus [Hz]
TEXT_HZ = 5.0  # how often the numbers on the page are rewritten [Hz]
IDLE_PLOT_S = 1.0  # between moves, how often the last move's plot is sent again [s]
# the view the page opens with [m] (the browser test projects the model through it)
CAMERA_POSITION = (0.12, -0.62, 0.38)
CAMERA_LOOK_AT = (0.24, 0.0, 0.08)
CAMERA_FOV = math.radians(50.0)  # vertical field of view [rad]
SAME_POSE = 2e-4  # a pose this close to the one drawn [rad] is not sent again
GHOST_OK = (40, 200, 80)
GHOST_REFUSED = (230, 40, 40)
GHOST_OPACITY = 0.45
GHOST_APART = 0.02  # the ghost is drawn when a joint of it is this far from the present pose [rad]
ORIENTATIONS = ("position (the arm's default tool axis)", "pose (the gizmo's orientation)")
READY = "ready: Move goes to"  # the page's verdict on a target that passes move's checks


# ------------------------------------------------------------------ geometry
def geom_mesh(model: mujoco.MjModel, g: int) -> tuple[np.ndarray, np.ndarray] | None:
    """Vertices (V, 3) [m] in the geom's frame and faces (F, 3) of geom ``g``; None for a plane or
    a type not drawn (heightfield, SDF)."""
    t = int(model.geom_type[g])
    size = model.geom_size[g]
    G = mujoco.mjtGeom
    if t == G.mjGEOM_BOX:
        v = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=float) * size
        f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                      [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
        return v, f
    if t in (G.mjGEOM_SPHERE, G.mjGEOM_ELLIPSOID):
        v, f = _sphere(0.0)
        return v * (size if t == G.mjGEOM_ELLIPSOID else size[0]), f
    if t == G.mjGEOM_CAPSULE:
        v, f = _sphere(float(size[1]) / max(float(size[0]), 1e-9))
        return v * size[0], f
    if t == G.mjGEOM_CYLINDER:
        return _cylinder(float(size[0]), float(size[1]))
    if t == G.mjGEOM_MESH:
        m = int(model.geom_dataid[g])
        v0, nv = int(model.mesh_vertadr[m]), int(model.mesh_vertnum[m])
        f0, nf = int(model.mesh_faceadr[m]), int(model.mesh_facenum[m])
        return np.array(model.mesh_vert[v0:v0 + nv], dtype=float), np.array(model.mesh_face[f0:f0 + nf])
    return None


def _sphere(half: float, rings: int = 8, segments: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """A unit sphere split at its equator and its halves moved ±``half`` along z (a capsule of
    radius 1; half 0: a sphere)."""
    verts: list[tuple[float, float, float]] = []
    lats = [math.pi / 2 - math.pi * i / (2 * rings) for i in range(rings + 1)]
    lats = lats + [-a for a in reversed(lats)]  # the equator twice: once per half
    for k, lat in enumerate(lats):
        dz = half if k <= rings else -half
        for s in range(segments):
            lon = 2 * math.pi * s / segments
            verts.append((math.cos(lat) * math.cos(lon), math.cos(lat) * math.sin(lon), math.sin(lat) + dz))
    faces = []
    for r in range(len(lats) - 1):
        for s in range(segments):
            a, b = r * segments + s, r * segments + (s + 1) % segments
            c, d = a + segments, b + segments
            faces += [(a, c, d), (a, d, b)]
    return np.array(verts), np.array(faces)


def _cylinder(radius: float, half: float, segments: int = 16) -> tuple[np.ndarray, np.ndarray]:
    ring = [(radius * math.cos(2 * math.pi * s / segments), radius * math.sin(2 * math.pi * s / segments))
            for s in range(segments)]
    v = [(x, y, half) for x, y in ring] + [(x, y, -half) for x, y in ring] + [(0, 0, half), (0, 0, -half)]
    top, bottom = 2 * segments, 2 * segments + 1
    f = []
    for s in range(segments):
        n = (s + 1) % segments
        f += [(s, s + segments, n + segments), (s, n + segments, n), (top, s, n), (bottom, n + segments, s + segments)]
    return np.array(v, dtype=float), np.array(f)


def _rgb(model: mujoco.MjModel, g: int) -> tuple[int, int, int]:
    mat = int(model.geom_matid[g])
    rgba = model.mat_rgba[mat] if mat >= 0 else model.geom_rgba[g]
    return tuple(int(round(255 * float(c))) for c in rgba[:3])  # type: ignore[return-value]


class Figure:
    """An arm drawn in the page: one scene frame per body that has geoms, its geoms' meshes under it.

    ``show(q)`` moves the bodies to bus-order joint values [rad] (FK on its own MjData)."""

    def __init__(self, server: Any, arm: "Arm", name: str, *, color: tuple[int, int, int] | None = None,
                 opacity: float | None = None) -> None:
        self.server = server
        self.arm = arm
        self.model = arm.chain.model
        self.data = mujoco.MjData(self.model)
        self.meshes: list[Any] = []
        self.frames: dict[int, Any] = {}
        self.shown: np.ndarray | None = None
        for g in range(self.model.ngeom):
            body = int(self.model.geom_bodyid[g])
            if body == 0 or int(self.model.geom_group[g]) > 2:  # the world's geoms (floor) are drawn once, statically
                continue
            mesh = geom_mesh(self.model, g)
            if mesh is None:
                continue
            if body not in self.frames:
                self.frames[body] = server.scene.add_frame(f"/{name}/b{body}", show_axes=False)
            self.meshes.append(server.scene.add_mesh_simple(
                f"/{name}/b{body}/g{g}", mesh[0].astype(np.float32), mesh[1].astype(np.uint32),
                color=color or _rgb(self.model, g), opacity=opacity, flat_shading=True,
                position=tuple(self.model.geom_pos[g]), wxyz=tuple(self.model.geom_quat[g])))

    def show(self, q_bus: np.ndarray) -> None:
        q_bus = np.asarray(q_bus, dtype=float)
        if self.shown is not None and float(np.max(np.abs(q_bus - self.shown))) < SAME_POSE:
            return  # nothing to send
        self.shown = q_bus.copy()
        self.data.qpos[:] = checks.full_qpos(self.model, self.arm.joint_names, q_bus)
        mujoco.mj_kinematics(self.model, self.data)
        with self.server.atomic():
            for body, frame in self.frames.items():
                frame.position = self.data.xpos[body].copy()
                frame.wxyz = self.data.xquat[body].copy()

    def color(self, rgb: tuple[int, int, int]) -> None:
        for m in self.meshes:
            m.color = rgb

    def visible(self, shown: bool) -> None:
        for m in self.meshes:
            if m.visible != shown:
                m.visible = shown


# ------------------------------------------------------------------ state
@dataclass(frozen=True)
class Verdict:
    """What Move would do for one target: ok (passes move's checks), the ghost's joints (bus order
    [rad]; the plan's goal, or the closest IK answer when refused), and the reason as text."""

    ok: bool
    q: np.ndarray | None
    text: str


class _Either:
    """A stop flag for the control loop: set when any of its events is."""

    def __init__(self, *events: threading.Event) -> None:
        self.events = events

    def is_set(self) -> bool:
        return any(e.is_set() for e in self.events)


def _one_line(e: BaseException) -> str:
    return " ".join(str(e).split())


def judge(arm: "Arm", target: "Target", q_present: np.ndarray, q_seed: np.ndarray | None) -> Verdict:
    """``armctl move``'s plan for ``target`` from ``q_present`` (bus order), or why it is refused.

    A refused target's ghost is the IK answer warm-started from ``q_seed`` (the last ghost, chain
    order), so the ghost follows the gizmo smoothly even where no move is allowed."""
    from armctl.controller.arm import RefusedError, UnreachableError
    from armctl.controller.cartesian import PathError

    try:
        plan = arm.plan(target, q_present)
        p = ", ".join(f"{x:.4f}" for x in target.position)
        return Verdict(True, np.asarray(plan.goal, dtype=float), f"{READY} ({p}) m ({plan.mode} IK, {plan.trajectory.duration:.2f} s)")
    except (UnreachableError, RefusedError, PathError, ValueError, ArmError) as e:
        why = _one_line(e)
    result, _ = arm.solve(target, q_seed if q_seed is not None else arm.chain_q(q_present))
    q = np.clip(arm.bus_q(result.q, q_present), arm.lower, arm.upper)
    return Verdict(False, q, why)


class Page:
    """The page's controls and what they ask for (``work``: ("move", Target) / ("home", None))."""

    def __init__(self, server: Any, arm: "Arm", solver_arm: "Arm", q_present: np.ndarray, poses: Any = None) -> None:
        self.server = server
        self.arm = arm
        self.solver_arm = solver_arm
        self.work: queue.Queue[tuple[str, Any]] = queue.Queue()
        self.stop = threading.Event()
        self.present = np.array(q_present, dtype=float)
        self.moving = False
        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)
        self._target_serial = 0
        self.verdict: Verdict | None = None
        self.target: "Target | None" = None

        scene = server.scene
        scene.set_up_direction("+z")
        server.initial_camera.position = CAMERA_POSITION
        server.initial_camera.look_at = CAMERA_LOOK_AT
        server.initial_camera.fov = CAMERA_FOV
        scene.add_grid("/floor", width=1.0, height=1.0, cell_size=0.05, section_size=0.25, position=(0, 0, 0))
        self.live = Figure(server, arm, "arm")
        self.ghost = Figure(server, solver_arm, "ghost", color=GHOST_OK, opacity=GHOST_OPACITY)
        X = arm.tip_pose(self.present)
        self.gizmo = scene.add_transform_controls("/target", scale=0.08, position=tuple(X[:3, 3]),
                                                  wxyz=tuple(_wxyz(X[:3, :3])))

        gui = server.gui
        gui.configure_theme(control_width="large")
        with gui.add_folder("Target"):
            self.position = gui.add_vector3("position [m]", initial_value=tuple(np.round(X[:3, 3], 4)), step=0.001)
            self.orientation = gui.add_dropdown("orientation", ORIENTATIONS, initial_value=ORIENTATIONS[0])
            self.reason = gui.add_markdown("planning ...")
        self.move_button = gui.add_button("Move")
        self.stop_button = gui.add_button("Stop", color="red")
        self.home_button = gui.add_button("Home")
        with gui.add_folder("Present"):
            self.status = gui.add_markdown("idle")
            self.numbers = gui.add_markdown("")
        from armctl.controller.ui_panels import Panels  # the side panels import this module's drawing

        self.panels = Panels(server, arm, self.work, poses, self.present) if poses is not None else None

        @self.gizmo.on_update
        def _(_: Any) -> None:
            self.position.value = tuple(float(round(v, 4)) for v in self.gizmo.position)
            self._target_moved()

        @self.position.on_update
        def _(_: Any) -> None:
            p = np.array(self.position.value, dtype=float)
            # not the gizmo's own echo (rounded to 0.1 mm): moving it then would fight the drag
            if np.linalg.norm(p - np.asarray(self.gizmo.position)) > 2e-4:
                self.gizmo.position = tuple(p)
            self._target_moved()

        @self.orientation.on_update
        def _(_: Any) -> None:
            self._target_moved()

        @self.move_button.on_click
        def _(_: Any) -> None:
            with self._lock:
                target = self.target
            if target is not None:
                self.stop.clear()
                self.work.put(("move", target))

        @self.stop_button.on_click
        def _(_: Any) -> None:
            self.stop.set()

        @self.home_button.on_click
        def _(_: Any) -> None:
            self.stop.clear()
            self.work.put(("home", None))

        self._target_moved()

    # ---------------------------------------------------------- target -> ghost
    def _make_target(self) -> "Target":
        from armctl.controller.target import Target

        tol = self.arm.user.settings.orientation_tolerance
        quat = tuple(float(v) for v in self.gizmo.wxyz) if self.orientation.value == ORIENTATIONS[1] else None
        return Target.parse(tuple(float(v) for v in self.position.value), quat=quat, orientation_tolerance=tol)

    def _target_moved(self) -> None:
        try:
            target = self._make_target()
        except (ValueError, ArmError) as e:
            self.reason.content = f"**refused**: {_one_line(e)}"
            return
        with self._lock:
            self.target = target
            self._target_serial += 1
            self._changed.notify_all()

    def solve_forever(self, quit: threading.Event) -> None:
        """The solver thread: judge the latest target (skipping those passed meanwhile) and show it."""
        seen = -1
        seed: np.ndarray | None = None
        while not quit.is_set():
            with self._lock:
                if self._target_serial == seen:
                    self._changed.wait(timeout=0.2)
                    continue
                seen, target, present = self._target_serial, self.target, self.present.copy()
            if target is None:
                continue
            try:
                verdict = judge(self.solver_arm, target, present, seed)
            except Exception as e:  # noqa: BLE001 - shown on the page; the solver goes on with the next target
                verdict = Verdict(False, None, f"cannot plan this target: {_one_line(e)}")
            with self._lock:
                stale = seen != self._target_serial
                self.verdict = verdict
            if verdict.q is not None:
                seed = self.solver_arm.chain_q(verdict.q)
                self.ghost.show(verdict.q)
            # a ghost where the arm is already would only hide it
            self.ghost.visible(verdict.q is not None and float(np.max(np.abs(verdict.q - present))) > GHOST_APART)
            self.ghost.color(GHOST_OK if verdict.ok else GHOST_REFUSED)
            if not stale:
                self.reason.content = verdict.text if verdict.ok else f"**refused**: {verdict.text}"

    def retarget(self) -> None:
        """Judge the target again (the arm moved: move plans from where it is)."""
        with self._lock:
            self._target_serial += 1
            self._changed.notify_all()

    # ---------------------------------------------------------- present
    def show_present(self, q: np.ndarray) -> None:
        with self._lock:
            self.present = np.array(q, dtype=float)
        self.live.show(q)

    def show_numbers(self) -> None:
        with self._lock:
            q = self.present.copy()
        X = self.arm.tip_pose(q)
        rows = [f"| {name} | {self.arm.joint_value(i, v)} |" for i, (name, v) in enumerate(zip(self.arm.joint_names, q))]
        rpy = _rpy(X[:3, :3])
        self.numbers.content = "\n".join([
            "| joint | present |", "|---|---|", *rows,
            "", f"tip at ({', '.join(f'{x:.4f}' for x in X[:3, 3])}) m", "",
            f"tip rpy ({', '.join(f'{math.degrees(a):+.1f}' for a in rpy)}) deg"])


def _wxyz(R: np.ndarray) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R, dtype=float).reshape(-1))
    return q


def _rpy(R: np.ndarray) -> tuple[float, float, float]:
    """Roll, pitch, yaw [rad] of R = Rz(yaw) Ry(pitch) Rx(roll) (``armctl move --rpy``'s convention)."""
    pitch = math.asin(max(-1.0, min(1.0, -float(R[2, 0]))))
    return math.atan2(float(R[2, 1]), float(R[2, 2])), pitch, math.atan2(float(R[1, 0]), float(R[0, 0]))


# ------------------------------------------------------------------ serving
def serve(page: Page, bus: Any, arm: "Arm", rate: float, quit: threading.Event, poses: Any,
          scene: Any = None) -> None:
    """The main thread: follow the bus at VIEW_HZ and run what the page asks for, until ``quit``;
    ``scene``: a ``ui_panels.SceneView`` whose objects follow the simulation."""
    from armctl.controller.ui_panels import run_work

    last_text = last_plot = 0.0
    follow = _Follow(bus, page.present)
    while not quit.is_set():
        try:
            what, target = page.work.get(timeout=1.0 / VIEW_HZ)
        except queue.Empty:
            page.show_present(follow.read())
            if scene is not None:
                scene.update(getattr(bus, "world", None))
            if time.monotonic() - last_text > 1.0 / TEXT_HZ:
                page.show_numbers()
                last_text = time.monotonic()
            if page.panels is not None and time.monotonic() - last_plot > IDLE_PLOT_S:
                # the last move's plot sent again: a chart drawn while its folder was closed, or by a
                # browser that joined later, gets it (the data is at most ui_panels.PLOT_SECONDS long)
                page.panels.redraw()
                last_plot = time.monotonic()
            continue
        page.status.content = f"{what}: planning ..."
        try:
            page.status.content = run_work(page, bus, arm, rate, quit, what, target, poses)
        except (CommError, ServoFault, NotConnectedError):
            raise  # a bus fault ends armctl ui (exit 3), the arm held by the bus's exit policy
        except (ArmError, ValueError) as e:  # refused, unreachable, not reached: shown, nothing ends
            page.status.content = f"**{what} refused**: {_one_line(e)}"
        page.show_numbers()
        if page.panels is not None:
            page.panels.set_sliders(page.present)
        page.retarget()
        follow = _Follow(bus, page.present)  # where the move left the arm


class _Follow:
    """The bus followed for the view with the control loop's bounded read (``ServoBus.sample``): a
    servo whose reply is missed keeps its last value; one silent for ``SILENT_S`` is a CommError."""

    SILENT_S = 2.0

    def __init__(self, bus: Any, q: np.ndarray) -> None:
        self.bus = bus
        self.q = np.array(q, dtype=float)
        self.seen = np.full(len(self.q), time.monotonic())

    def read(self) -> np.ndarray:
        s = self.bus.sample(0.5 / VIEW_HZ)
        now = time.monotonic()
        fresh = np.asarray(s.fresh, dtype=bool) & np.isfinite(s.state.positions)
        self.q[fresh] = np.asarray(s.state.positions)[fresh]
        self.seen[fresh] = now
        silent = [name for name, t in zip(self.bus.joint_names, self.seen) if now - t > self.SILENT_S]
        if silent:
            raise CommError(f"no valid reply from {', '.join(silent)} for {self.SILENT_S:g} s"
                            + (f": {s.error}" if s.error else ""))
        return self.q.copy()


def _present(bus: Any, tries: int = 5) -> np.ndarray:
    """Every joint's present position, from the control loop's bounded read (``ServoBus.sample``),
    asked again while some servo's reply is missed; ``read_state`` (which raises) when none is whole.

    Not ``read_positions`` between moves: on a Feetech bus, after the stale-reply guard has refused
    a reply, its retry can ask no servo at all and fail with "Protocol does not support this
    function" (drivers/transactions.py ``_sync_read``)."""
    for _ in range(tries):
        s = bus.sample(0.05)
        q = np.asarray(s.state.positions, dtype=float)
        if bool(np.all(s.fresh)) and bool(np.all(np.isfinite(q))):
            return q
    return np.asarray(bus.read_state().positions, dtype=float)


def move(page: Page, bus: Any, arm: "Arm", rate: float, quit: threading.Event, what: str,
         plan: Any, goal_tip: np.ndarray) -> str:
    """One move with its command's plan and checks (``plan``: q -> the checked plan; refusals raise
    before anything is sent), the live plot fed on the way; returns the line the page shows."""
    def moving(_plan: Any) -> None:
        page.moving = True
        if page.panels is not None:
            page.panels.start_trace()

    def on_cycle(c: Any) -> None:
        page.show_present(c.measured)
        if page.panels is not None:
            page.panels.tick(c.commanded, c.measured)

    try:
        report = plan_and_execute(arm, bus, plan, rate_hz=rate, read=lambda: _present(bus), before_stream=moving,
                                  on_cycle=on_cycle, stop_event=_Either(quit, page.stop)).report  # type: ignore[arg-type]
    finally:
        page.moving = False
        if page.panels is not None:
            page.panels.redraw()
    time.sleep(0.05)
    q_end = _present(bus)
    page.show_present(q_end)
    tip = arm.tip_pose(q_end)[:3, 3]
    err = float(np.linalg.norm(tip - goal_tip))
    if report.interrupted:
        return f"{what} stopped: the arm holds where it is, tip {err * 1000:.1f} mm from the goal"
    done = f"{what} done in {report.duration:.2f} s: tip at ({', '.join(f'{x:.4f}' for x in tip)}) m, error {err * 1000:.2f} mm"
    why = arm.shortfall(report) if not report.reached else ""
    return f"{done}; {why}" if why else done
