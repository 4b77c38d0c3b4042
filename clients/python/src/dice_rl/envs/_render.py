"""Offscreen RGB frames of a MuJoCo model, for the adapters' `render_mode="rgb_array"`.

One `OffscreenRenderer` per env, made on the first `render()` call (an env that never
renders never creates a GL context). It only reads the simulation's `MjData`, so rendering
leaves the episode unchanged.

The OpenGL backend is `MUJOCO_GL` when set (`egl`, `osmesa` or `glfw`; `disable` reads as
unset), else EGL on Linux (headless: Mesa's software EGL works without a GPU; the Debian
packages are `libegl1`, `libegl-mesa0` and `libgl1-mesa-dri`), else the platform's
default (CGL on macOS, GLFW elsewhere). The backend is chosen here rather than by
`mujoco.Renderer`, whose choice is fixed when `mujoco` is first imported (GLFW, which
needs a display, unless `MUJOCO_GL` was set by then). Shadows and reflections are off:
they cost 2-4x the frame time under software rendering and are hardly visible at video
sizes.
"""

from __future__ import annotations

import atexit
import contextlib
import functools
import os
import sys
import weakref
from typing import Any

import numpy as np
import numpy.typing as npt

__all__ = ["OffscreenRenderer", "camera_id", "check_render_mode", "gl_backend"]

RENDER_MODES = ("rgb_array",)
"""The render modes of the adapters (metadata `render_modes`)."""
DEFAULT_SIZE = 256
"""Default frame width and height in pixels."""

_LIVE: weakref.WeakSet[OffscreenRenderer] = weakref.WeakSet()
_CLOSE_AT_EXIT = [False]  # registered once, after the backend's module (see _gl_context)


def check_render_mode(render_mode: str | None, width: int, height: int) -> None:
    """Raises `ValueError` for a render mode other than None / "rgb_array" or a bad size."""
    if render_mode is not None and render_mode not in RENDER_MODES:
        raise ValueError(f"render_mode: expected None or one of {list(RENDER_MODES)}, got "
                         f"{render_mode!r}")  # fmt: skip
    if width < 1 or height < 1:
        raise ValueError(f"width, height: expected >= 1, got {width} x {height}")


_OFF = ("disable", "disabled", "off", "false", "0")


def camera_id(model: Any, camera: str) -> int:
    """The id of camera `camera` of the `mujoco.MjModel`; `ValueError` naming the cameras."""
    import mujoco

    cam_id = int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera))
    if cam_id < 0:
        names = [model.camera(i).name for i in range(model.ncam)]
        raise ValueError(f"camera: expected one of {names}, got {camera!r}")
    return cam_id


def gl_backend() -> str:
    """The OpenGL backend rendering uses: `MUJOCO_GL`, else `egl` on Linux, else the default.

    `MUJOCO_GL=disable` reads as unset: a render mode asks for frames explicitly (that
    setting turns off dm_control's and `mujoco.Renderer`'s own backends, which the
    adapters do not use).
    """
    backend = os.environ.get("MUJOCO_GL", "").lower().strip()
    if backend and backend not in _OFF:
        return backend
    if sys.platform.startswith("linux"):
        return "egl"
    return "cgl" if sys.platform == "darwin" else "glfw"


@functools.cache
def load_triton_before_gl() -> None:
    """Imports Triton, when installed, before the first GL context of the process.

    The torch wheel brings Triton, which bundles its own LLVM; Mesa's software renderer
    (llvmpipe, what EGL gives without a GPU) loads the system's. Triton's C extension
    loaded after Mesa's LLVM crashes the process (a segfault at the first
    `torch.optim` optimizer, which imports `torch._dynamo` and with it Triton); loaded
    first, both work. So every adapter that makes a GL context calls this first.
    """
    # No Triton (no torch, or a CPU-only wheel): nothing to clash with.
    with contextlib.suppress(ImportError):
        import triton  # noqa: F401


def _gl_context(width: int, height: int) -> Any:
    """A current offscreen GL context of at least `width` x `height` from `gl_backend()`."""
    load_triton_before_gl()
    backend = gl_backend()
    try:
        if backend == "egl":
            from mujoco.egl import GLContext
        elif backend == "osmesa":
            from mujoco.osmesa import GLContext  # type: ignore[no-redef]
        elif backend == "cgl":
            from mujoco.cgl import GLContext  # type: ignore[no-redef]
        elif backend in ("glfw", "glx", "wgl", "enable", "enabled", "on", "true", "1"):
            from mujoco.glfw import GLContext  # type: ignore[no-redef]
        else:
            raise ValueError(f"MUJOCO_GL: expected egl, osmesa or glfw, got {backend!r}")
        context = GLContext(width, height)
    except (ImportError, OSError, RuntimeError, AttributeError) as err:
        hint = (
            "install Mesa's EGL (Debian: apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri)"
            " or set MUJOCO_GL=osmesa (apt-get install libosmesa6)"
            if backend == "egl"
            else "set MUJOCO_GL=egl (headless) or MUJOCO_GL=glfw (with a display)"
        )
        raise RuntimeError(
            f"render: no OpenGL context from the {backend!r} backend ({err}); {hint}"
        ) from err
    if not _CLOSE_AT_EXIT[0]:
        # atexit runs last-in first-out: this runs before the backend's own exit hook
        # (mujoco.egl terminates its display), so open renderers are freed while it lives.
        atexit.register(_close_live)
        _CLOSE_AT_EXIT[0] = True
    context.make_current()
    return context


def _close_live() -> None:
    """Closes every renderer still open (at exit)."""
    for renderer in list(_LIVE):
        renderer.close()


class OffscreenRenderer:
    """RGB frames of one MuJoCo model from one camera, rendered offscreen.

    Args:
        model: The `mujoco.MjModel`. Its offscreen buffer (`vis.global_.offwidth` /
            `offheight`) is enlarged to the frame size when smaller (visual only).
        width: Frame width in pixels.
        height: Frame height in pixels.
        camera: A camera name of the model, or None for MuJoCo's default free camera.
        upside_down: The camera's up axis points down in the scene (Meta-World's corner
            cameras): frames are turned by 180 degrees.
    """

    def __init__(
        self,
        model: Any,
        width: int,
        height: int,
        camera: str | None,
        *,
        upside_down: bool = False,
    ) -> None:
        import mujoco

        self._mujoco = mujoco
        self.width, self.height = int(width), int(height)
        self._upside_down = upside_down
        self._camera = mujoco.MjvCamera()
        if camera is not None:
            self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
            self._camera.fixedcamid = camera_id(model, camera)
        else:
            mujoco.mjv_defaultFreeCamera(model, self._camera)
        vis = model.vis.global_
        vis.offwidth, vis.offheight = max(vis.offwidth, self.width), max(vis.offheight, self.height)
        self._model = model
        self._gl = _gl_context(self.width, self.height)
        self._option = mujoco.MjvOption()
        self._scene = mujoco.MjvScene(model, maxgeom=10_000)
        # Off: 2-4x cheaper under software rendering (Mesa's llvmpipe), hardly visible here.
        self._scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
        self._scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
        self._context = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._context)
        self._rect = mujoco.MjrRect(0, 0, self.width, self.height)
        self._pixels = np.empty((self.height, self.width, 3), dtype=np.uint8)
        # Freed at close(), when collected, or at exit (`_close_live`).
        self._finalizer = weakref.finalize(self, _free, self._context, self._gl)
        self._finalizer.atexit = False
        _LIVE.add(self)

    def render(self, data: Any) -> npt.NDArray[np.uint8]:
        """The frame of `data` (an `MjData` of the model): a new (height, width, 3) uint8 array.

        Raises:
            RuntimeError: After `close()`.
        """
        if not self._finalizer.alive:
            raise RuntimeError("render: the renderer is closed")
        mujoco = self._mujoco
        self._gl.make_current()
        mujoco.mjv_updateScene(
            self._model, data, self._option, None, self._camera, mujoco.mjtCatBit.mjCAT_ALL,
            self._scene,
        )  # fmt: skip
        mujoco.mjr_render(self._rect, self._scene, self._context)
        mujoco.mjr_readPixels(self._pixels, None, self._rect, self._context)
        # OpenGL's rows run bottom-up; an upside-down camera's frame is turned by 180 degrees.
        frame = self._pixels[:, ::-1] if self._upside_down else self._pixels[::-1]
        return np.ascontiguousarray(frame)

    def close(self) -> None:
        """Frees the GL context; calling it again does nothing."""
        # Detached and called here, not by calling the finalizer: once weakref's own exit
        # hook has run (at exit it can run before `_close_live`, when it was registered
        # after it), a finalizer called does nothing, and the context would be freed
        # after its backend's exit hook, with a traceback.
        detached = self._finalizer.detach()
        if detached is not None:
            _, free, args, _ = detached
            free(*args)


def _free(context: Any, gl: Any) -> None:
    """Frees an `MjrContext` (in its own GL context, not whichever is current), then that."""
    gl.make_current()
    context.free()
    gl.free()
