"""Optional pictures of a world: offscreen PNGs and MuJoCo's interactive viewer.

Neither is needed to simulate. Offscreen rendering needs an OpenGL context:
on a headless machine set ``MUJOCO_GL=egl`` (GPU) or ``MUJOCO_GL=osmesa``
(software) before importing mujoco. The viewer needs a display.
"""

from __future__ import annotations

import os
import struct
import time
import zlib
from pathlib import Path
from typing import Protocol

import mujoco
import numpy as np


class RenderError(RuntimeError):
    """Rendering is not available here (no OpenGL context or no display)."""


class OffscreenRenderer:
    """A mujoco.Renderer of fixed size [pixels] that reports a missing GL clearly."""

    def __init__(self, model: mujoco.MjModel, width: int, height: int) -> None:
        self.size = (int(width), int(height))
        try:
            self._r = mujoco.Renderer(model, height=int(height), width=int(width))
        except Exception as e:  # the GL backends raise a variety of types
            backend = os.environ.get("MUJOCO_GL", "(unset)")
            raise RenderError(
                f"offscreen rendering failed with MUJOCO_GL={backend}: {e}. "
                "Set MUJOCO_GL=egl (GPU) or MUJOCO_GL=osmesa (software) before starting Python, "
                "and check the offscreen framebuffer size in the MJCF <visual><global offwidth/offheight>."
            ) from e

    def render(self, data: mujoco.MjData, camera: str | int | None = None) -> np.ndarray:
        """RGB image (height, width, 3) uint8 of ``data`` seen from ``camera`` (default: free camera)."""
        self._r.update_scene(data, camera=-1 if camera is None else camera)
        return self._r.render().copy()

    def close(self) -> None:
        self._r.close()


def write_png(path: str | Path, rgb: np.ndarray) -> None:
    """Write an RGB uint8 image (h, w, 3) as a PNG file (no imaging library needed)."""
    img = np.ascontiguousarray(rgb, dtype=np.uint8)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"expected an (h, w, 3) image, got shape {img.shape}")
    h, w, _ = img.shape
    raw = b"".join(b"\x00" + img[y].tobytes() for y in range(h))

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body) & 0xFFFFFFFF)

    png = (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
           + chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b""))
    Path(path).write_bytes(png)


class Lock(Protocol):
    """A lock the viewer holds while it reads ``data`` (the stepping thread holds it while it writes)."""

    def __enter__(self) -> object: ...
    def __exit__(self, *exc: object) -> object: ...


def require_display() -> None:
    """Raise :class:`RenderError` unless there is a display for the interactive viewer."""
    if os.name != "nt" and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise RenderError("the interactive viewer needs a display (DISPLAY or WAYLAND_DISPLAY is not set)")


def run_viewer(model: mujoco.MjModel, data: mujoco.MjData, lock: Lock) -> None:
    """Show ``data`` of ``model`` in mujoco.viewer until the window closes (whoever steps it holds ``lock``)."""
    require_display()
    import mujoco.viewer

    with mujoco.viewer.launch_passive(model, data) as v:
        while v.is_running():
            with lock:
                v.sync()
            time.sleep(1.0 / 60.0)
