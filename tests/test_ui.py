"""``armctl ui``: the page in a real browser (headless Chromium), judged from the physics.

The browser tests start ``armctl sim-bus --arm so101`` and ``armctl ui --arm so101 --port P``
(the console script, outside the repository), open the page in Debian's ``chromium`` over the
DevTools protocol (tests/browser.py), and check what a user sees and what the arm does: the 3-D
view renders the arm where the model puts it, a target typed into the page's position fields
is what Move reaches (the bus's physics truth), Stop halts a move short of its goal. They skip,
saying why, without Chromium or without the ``ui`` extra.

``ARMCTL_UI_SHOTS=DIR`` keeps the page's screenshots there (README's docs/ui.png is one).
"""

from __future__ import annotations

import io
import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from armctl.controller.config import load_arm
from browser import Browser, chromium_path
from benchmarks.armctl_cli import TipFK, armctl_command, armctl_env, outside, popen_armctl
from armctl.sim.launch import BusHandle, start_bus

try:
    import viser  # noqa: F401

    HAVE_VISER = True
except ImportError:
    HAVE_VISER = False

needs_viser = pytest.mark.skipif(not HAVE_VISER, reason="the ui extra is not installed (pip install '.[ui]')")
needs_chromium = pytest.mark.skipif(chromium_path() is None,
                                    reason="no Chromium to drive the page (apt-get install chromium, or $ARMCTL_CHROMIUM)")
WIDTH, HEIGHT = 1280, 800

# the page's three position fields, found by their label (viser's vector input: three number inputs)
FIND_TARGET = r"""(() => {
  const label = [...document.querySelectorAll('label')].find(l => l.textContent.trim() === 'position [m]');
  if (!label) return null;
  let box = document.getElementById(label.htmlFor);
  while (box && box.querySelectorAll('input').length < 3) box = box.parentElement;
  window.__target = box ? [...box.querySelectorAll('input')].slice(0, 3) : null;
  return window.__target ? window.__target.map(e => e.value) : null;
})()"""
PAGE_TEXT = "(document.body ? document.body.innerText : '')"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class UI:
    """``armctl ui ARGS`` running: its URL (its first line), its output so far."""

    def __init__(self, proc: subprocess.Popen[str]) -> None:
        self.proc = proc
        self.lines: list[str] = []
        self.err: list[str] = []
        threading.Thread(target=self._pump, args=(proc.stdout, self.lines), daemon=True).start()
        threading.Thread(target=self._pump, args=(proc.stderr, self.err), daemon=True).start()
        end = time.monotonic() + 60
        while not self.lines:
            if proc.poll() is not None or time.monotonic() > end:
                time.sleep(0.2)
                raise AssertionError(f"armctl ui printed no URL (exit {proc.poll()}): {' '.join(self.err)}")
            time.sleep(0.05)
        self.url = self.lines[0].split()[2]

    @staticmethod
    def _pump(stream: object, into: list[str]) -> None:
        for ln in stream:  # type: ignore[attr-defined]
            into.append(ln.rstrip("\n"))

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.terminate()  # as Ctrl-C / a closed terminal: the arm stopped smoothly and held
        try:
            return self.proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return self.proc.wait()


@pytest.fixture
def ui_on_bus(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[tuple[BusHandle, UI]]:
    """``armctl sim-bus --arm ARM`` and ``armctl ui --arm ARM --port P`` on it (ARM: the test's ``arm``
    parameter, else so101)."""
    arm = getattr(request, "param", "so101")
    bus = start_bus(arm)
    ui: UI | None = None
    try:
        proc = popen_armctl("ui", "--arm", arm, "--port", bus.port, "--http-port", str(free_port()),
                            config=tmp_path / f"{arm}.toml")
        ui = UI(proc)
        yield bus, ui
    finally:
        code = ui.stop() if ui is not None else None
        bus.stop()
        if ui is not None:
            assert code == 0, f"armctl ui exited {code} on SIGTERM: {ui.err}"


def _png(data: bytes) -> np.ndarray:
    import matplotlib.image

    return (matplotlib.image.imread(io.BytesIO(data), format="png")[..., :3] * 255).astype(int)


def _keep(name: str, data: bytes) -> None:
    folder = os.environ.get("ARMCTL_UI_SHOTS")
    if folder:
        Path(folder).mkdir(parents=True, exist_ok=True)
        (Path(folder) / name).write_bytes(data)


def _project(points: np.ndarray) -> np.ndarray:
    """Pixel (column, row) of world points [m] through the page's opening view (ui_page's camera:
    position, look-at, +z up, vertical field of view) on a WIDTH x HEIGHT page."""
    from armctl.controller.ui_page import CAMERA_FOV, CAMERA_LOOK_AT, CAMERA_POSITION

    c, look = np.array(CAMERA_POSITION), np.array(CAMERA_LOOK_AT)
    f = (look - c) / np.linalg.norm(look - c)
    r = np.cross(f, [0.0, 0.0, 1.0])
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    d = np.atleast_2d(points) - c
    k = (HEIGHT / 2) / np.tan(CAMERA_FOV / 2)
    return np.stack([WIDTH / 2 + k * (d @ r) / (d @ f), HEIGHT / 2 - k * (d @ u) / (d @ f)], axis=1)


def _arm_points(arm: str, q: np.ndarray) -> np.ndarray:
    """World positions [m] of the arm's servo geoms (the dark boxes, MJCF rgba 0.12 0.12 0.12) at physics
    joint angles q: the parts of either arm that stand out against the page's white floor."""
    import mujoco

    from armctl.controller import checks
    from armctl.controller.config import load_arm

    config = load_arm(arm)
    model = mujoco.MjModel.from_xml_path(str(config.mjcf))
    data = mujoco.MjData(model)
    data.qpos[:] = checks.full_qpos(model, config.joint_names, q)
    mujoco.mj_kinematics(model, data)
    servos = [g for g in range(model.ngeom) if model.geom_bodyid[g] != 0 and max(model.geom_rgba[g][:3]) < 0.2]
    assert len(servos) >= 4, f"{arm}: expected the servos' dark boxes in its model, found {len(servos)}"
    return np.array([data.geom_xpos[g] for g in servos])


def _dark(img: np.ndarray) -> np.ndarray:
    """Pixels of the servos' colour (near-black grey, lit or shaded)."""
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    top = np.maximum(np.maximum(r, g), b)
    return (top < 80) & (top - np.minimum(np.minimum(r, g), b) < 16)


def _check_arm_drawn(img: np.ndarray, arm: str, q: np.ndarray, scene_right: float, what: str) -> None:
    """The screenshot is not blank, and the arm's servo pixels lie where the model, projected through
    the page's camera, puts its servos (in the 3-D view: left of the control panel, without the axes
    widget in its bottom-left corner). A servo the translucent ghost covers is tinted: most servos,
    not all, must show their own colour."""
    assert img.shape[:2] == (HEIGHT, WIDTH), img.shape
    assert len(np.unique(img.reshape(-1, 3) // 8, axis=0)) > 50, f"{what}: the page looks blank"
    px = _project(_arm_points(arm, q))
    view = np.zeros(img.shape[:2], dtype=bool)
    view[:, : int(scene_right)] = True
    view[HEIGHT - 90:, :90] = False
    cols, rows = np.nonzero((_dark(img) & view).T)
    assert len(cols) > 500, f"{what}: only {len(cols)} pixels of the servos' colour in the 3-D view"
    shown = [int(((np.abs(cols - cx) < 25) & (np.abs(rows - cy) < 25)).sum() > 20) for cx, cy in px]
    assert sum(shown) >= 0.6 * len(px), (
        f"{what}: servo pixels near only {sum(shown)} of the {len(px)} servos at the pixels the model puts them: "
        f"{np.round(px).astype(int).tolist()}")
    lo, hi = px.min(axis=0) - 60, px.max(axis=0) + 60
    inside = (cols > lo[0]) & (cols < hi[0]) & (rows > lo[1]) & (rows < hi[1])
    assert inside.mean() > 0.9, f"{what}: {100 * (1 - inside.mean()):.0f}% of the servos' pixels lie away from them"


def _scene_right(b: Browser) -> float:
    """The left edge of the control panel [px]: the 3-D view is left of it."""
    return float(b.evaluate("[...document.querySelectorAll('button')].find(e => e.innerText.trim() === 'Move')"
                            ".getBoundingClientRect().left")) - 30


def _steady_screenshot(b: Browser, timeout: float = 60.0) -> bytes:
    """A screenshot once the page draws the same frame twice in a row (software WebGL brings the
    lighting in over some seconds: a frame before that is grey)."""
    end = time.monotonic() + timeout
    last = b.screenshot()
    while time.monotonic() < end:
        time.sleep(1.0)
        shot = b.screenshot()
        if np.mean(np.abs(_png(shot) - _png(last))) < 0.5:
            return shot
        last = shot
    raise AssertionError(f"the page kept changing for {timeout:g} s")


def _open_page(b: Browser, url: str) -> None:
    b.goto(url)
    b.wait_for(FIND_TARGET, timeout=90)
    b.wait_for(f"{PAGE_TEXT}.includes('tip at')", timeout=60)
    # the "software WebGL" notice headless Chromium gets: closed, as a user would
    b.evaluate("document.querySelectorAll('.mantine-Notification-closeButton').forEach(e => e.click())")


def _set_target(b: Browser, p: np.ndarray) -> None:
    """Type the target into the page's three position fields, as a user does (focus, select, type)."""
    b.wait_for(FIND_TARGET)
    for i, v in enumerate(p):
        b.evaluate(f"(() => {{ const el = window.__target[{i}]; el.focus(); el.select(); }})()")
        b.call("Input.insertText", text=f"{v:.4f}")
        b.wait_for(f"Math.abs(parseFloat(window.__target[{i}].value) - {v}) < 1e-6")
        time.sleep(0.3)  # the field's value reaches the server before the next one is typed
    b.evaluate("document.activeElement.blur()")


def _wait_ready(b: Browser, p: np.ndarray) -> None:
    """Until the page says Move would go to ``p`` (the server has the typed target and its plan passed)."""
    from armctl.controller.ui_page import READY

    shown = f"{READY} ({', '.join(f'{x:.4f}' for x in p)}) m"
    b.wait_for(f"{PAGE_TEXT}.includes({shown!r})", timeout=30)


def _open_folder(b: Browser, title: str) -> None:
    """Click a side panel's folder title open (the folders start closed)."""
    # the deepest element whose text is the title alone: the folder's header (viser: a Mantine Paper)
    assert b.evaluate(f"(() => {{ const all = [...document.querySelectorAll('div')].filter(e => "
                      f"(e.innerText || '').trim() === '{title}'); const e = all[all.length - 1]; if (e) e.click(); "
                      f"return !!e; }})()"), f"no {title} folder"
    time.sleep(0.5)
    _scroll_to(b, title)
    time.sleep(0.5)


def _scroll_to(b: Browser, title: str) -> None:
    """Scroll the side panel to the folder ``title``."""
    b.evaluate(f"(() => {{ const all = [...document.querySelectorAll('div')].filter(e => "
               f"(e.innerText || '').trim().startsWith('{title}')); all[all.length - 1].scrollIntoView(); }})()")


def _press(b: Browser, label: str) -> None:
    assert b.evaluate(f"(() => {{ const e = [...document.querySelectorAll('button')].find(e => e.innerText.trim() === "
                      f"'{label}'); if (e) e.click(); return !!e; }})()"), f"no {label} button on the page"


def _settled(bus: BusHandle, timeout: float) -> np.ndarray:
    """The physics joint angles once the arm is still (every joint under 0.01 rad/s)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        t = bus.truth()
        if np.max(np.abs(t["qd"])) < 0.01:
            return np.array(t["q"])
        time.sleep(0.05)
    raise AssertionError(f"the arm did not come to rest within {timeout} s: {bus.truth()}")


@needs_viser
@needs_chromium
# One arm in the suite (a browser run costs about 90 s); the page draws and moves the koch the same way
# (run it with -k koch after adding it here).
@pytest.mark.parametrize("ui_on_bus", ["so101"], indirect=True)
def test_ui_page_shows_the_arm_and_moves_it_to_a_typed_target(ui_on_bus: tuple[BusHandle, UI]) -> None:
    """`armctl sim-bus --arm so101`, then `armctl ui --arm so101 --port P` (and the same for koch): the page renders the arm
    where the physics has it; a target out of reach is refused with move's reason and Move sends nothing; a target typed into its position fields turns the ghost ready; Move
    takes the arm's tip there (physics truth within move's 1 mm tolerance); Stop halts the next move
    short of its goal and the arm holds; Home takes it to the home keyframe."""
    bus, ui = ui_on_bus
    assert ui.lines[0].startswith("armctl ui: http://127.0.0.1:"), ui.lines
    arm = ui.lines[0].split("(")[1].split(",")[0]  # "armctl ui: URL (ARM, port P); Ctrl-C ends"
    tip = TipFK(arm)
    with Browser.start(WIDTH, HEIGHT) as b:
        _open_page(b, ui.url)
        shot = _steady_screenshot(b)
        q_shown = bus.q()
        _keep(f"ui-open-{arm}.png", shot)
        _check_arm_drawn(_png(shot), arm, q_shown, _scene_right(b), "the page as it opens")

        # a target out of reach: the ghost turns red with move's reason, and Move sends nothing (no goal
        # packet on the wire, torque still off)
        mark = len(bus.goals())
        _set_target(b, np.array([0.9, 0.0, 0.2]))
        reason = f"refused: target (0.9000, 0.0000, 0.2000) m is out of reach for {arm}"
        b.wait_for(f"{PAGE_TEXT}.includes({reason!r})", timeout=30)
        if os.environ.get("ARMCTL_UI_SHOTS"):
            _keep("ui-refused.png", _steady_screenshot(b))
        _press(b, "Move")
        b.wait_for(f"{PAGE_TEXT}.includes('move refused')", timeout=30)
        time.sleep(0.5)
        assert bus.goals(mark) == [], "goal packets went out for a refused target"
        assert not any(bus.truth()["torque_enabled"]), "a refused target switched torque on"

        target = np.array([0.20, 0.05, 0.15])
        _set_target(b, target)
        _wait_ready(b, target)
        _press(b, "Move")
        b.wait_for(f"{PAGE_TEXT}.includes('move done')", timeout=60)
        q = _settled(bus, 10.0)
        err = float(np.linalg.norm(tip(q) - target))
        assert err < 1e-3, (f"Move left the tip {err * 1000:.2f} mm from the typed target (physics), at {tip(q)}; "
                            f"the page: {b.evaluate(PAGE_TEXT)!r}")
        shot = _steady_screenshot(b)
        _keep(f"ui-{arm}.png", shot)
        _check_arm_drawn(_png(shot), arm, bus.q(), _scene_right(b), "the page after Move")

        # the live plot of that move: the commanded (blue) and measured (red) lines drawn
        _open_folder(b, "Plot")
        lines = (((0x1F, 0x77, 0xB4), "commanded"), ((0xD6, 0x27, 0x28), "measured"))

        def line_pixels(shot: bytes) -> dict[str, int]:
            plot = _png(shot).astype(int)
            return {name: int(np.all(np.abs(plot - np.array(rgb)) < 40, axis=-1).sum()) for rgb, name in lines}

        # the chart draws the move's history once the folder is open (a frame or two later on a loaded
        # machine): up to 20 s for both lines, then judged
        shot = _steady_screenshot(b)
        end = time.monotonic() + 20.0
        while min(line_pixels(shot).values()) <= 150 and time.monotonic() < end:
            _scroll_to(b, "Plot")
            time.sleep(1.0)
            shot = b.screenshot()
        _keep(f"ui-plot-{arm}.png", shot)
        for name, count in line_pixels(shot).items():
            assert count > 150, f"the plot's {name} line is not on the page ({count} pixels of its colour)"

        # the gripper panel: Close, as `armctl grip close` (closed on nothing: the jaws meet)
        _open_folder(b, "Gripper")
        k = list(load_arm(arm).joint_names).index("gripper")
        before = float(bus.q()[k])
        _press(b, "Close")
        b.wait_for(f"{PAGE_TEXT}.includes('grip close: closed on nothing')", timeout=60)
        assert float(_settled(bus, 10.0)[k]) < before - 0.05, "Close did not close the jaws (physics)"

        # Stop: a long move, stopped soon after it starts, ends short of its goal and holds still
        far = np.array([0.15, -0.18, 0.10])
        _set_target(b, far)
        _wait_ready(b, far)
        start = tip(bus.q())
        _press(b, "Move")
        try:
            bus.wait_until(lambda t: float(np.linalg.norm(tip(t["q"]) - start)) > 0.01, timeout=20)
        except TimeoutError:
            raise AssertionError(f"Move did not move the arm; the page: {b.evaluate(PAGE_TEXT)!r}; armctl ui: {ui.err}")
        _press(b, "Stop")
        b.wait_for(f"{PAGE_TEXT}.includes('move stopped')", timeout=30)
        q = _settled(bus, 10.0)
        short = float(np.linalg.norm(tip(q) - far))
        assert short > 0.01, f"Stop did not stop the move: the tip reached {short * 1000:.1f} mm from its goal"
        time.sleep(0.5)
        assert np.max(np.abs(bus.q() - q)) < 0.005, "the arm did not hold where Stop left it"
        assert all(bus.truth()["torque_enabled"]), "torque went off on Stop"

        # Home: the home keyframe, as `armctl home`
        config = load_arm(arm)
        home = tip(config.keyframe(config.home))
        _press(b, "Home")
        b.wait_for(f"{PAGE_TEXT}.includes('home done')", timeout=60)
        err = float(np.linalg.norm(tip(_settled(bus, 10.0)) - home))
        assert err < 1e-3, f"Home left the tip {err * 1000:.2f} mm from the home keyframe's (physics)"


# ------------------------------------------------------------------ no browser needed
def test_ui_without_the_extra_says_how_to_install_it(tmp_path: Path) -> None:
    """`armctl ui` where viser cannot be imported: one line on stderr naming `pip install 'armctl[ui]'`, exit 2.
    (viser is hidden from the armctl under test, as if the extra were not installed.)"""
    code = ("import sys; sys.modules['viser'] = None; from armctl.controller.cli import main; "
            "sys.exit(main(['ui', '--arm', 'so101']))")
    cfg = tmp_path / "so101.toml"
    r = subprocess.run([sys.executable, "-c", code], cwd=outside(cfg), env=armctl_env(cfg), text=True,
                       capture_output=True, timeout=60)
    assert r.returncode == 2, (r.returncode, r.stderr)
    from armctl.controller.ui import INSTALL

    assert r.stderr.splitlines() == [f"armctl: {INSTALL}"], r.stderr
    assert "pip install 'armctl[ui]'" in INSTALL
    assert r.stdout == ""


@needs_viser
def test_ui_bad_http_port_is_one_line_exit_2(tmp_path: Path) -> None:
    """`armctl ui --http-port 70000`: one line on stderr, exit 2, nothing served."""
    cfg = tmp_path / "so101.toml"
    r = subprocess.run(armctl_command("ui", "--http-port", "70000"), cwd=outside(cfg), env=armctl_env(cfg), text=True,
                       capture_output=True, timeout=60)
    assert r.returncode == 2, (r.returncode, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "--http-port" in lines[0] and "70000" in lines[0], lines


@needs_viser
def test_ui_on_another_address_warns_that_anyone_can_move_the_arm(tmp_path: Path) -> None:
    """`armctl ui --host 0.0.0.0`: its URL first, and one warning line that anyone who reaches it can
    move the arm; 127.0.0.1 (the default) warns nothing."""
    for host, warned in (("0.0.0.0", True), ("127.0.0.1", False)):
        proc = popen_armctl("ui", "--host", host, "--http-port", str(free_port()), config=tmp_path / "so101.toml")
        ui = UI(proc)
        try:
            assert ui.lines[0].startswith("armctl ui: http://"), ui.lines
            time.sleep(0.5)
            warnings = [ln for ln in ui.err if "warning" in ln]
            if warned:
                assert len(warnings) == 1 and "anyone who can reach" in warnings[0] and "move the arm" in warnings[0], ui.err
            else:
                assert warnings == [], ui.err
        finally:
            assert ui.stop() == 0, ui.err
