"""pybullet's headless OpenGL (EGL) renderer plugin, per physics client, with TinyRenderer as the fallback.

Used by the simulator (recording demos), reconstruction (robot self-masks) and the foreground renderer.
On a machine without a GPU the plugin runs on Mesa llvmpipe; with an NVIDIA GPU, on the GPU.
"""

from __future__ import annotations

import importlib.util
import logging

import pybullet as p

log = logging.getLogger(__name__)

# Plugin id per client, so that ``renderer()`` knows which clients render with OpenGL. A stale entry
# (a client disconnected without ``disable_egl``) is harmless: without the plugin pybullet renders
# ER_BULLET_HARDWARE_OPENGL requests with TinyRenderer.
_egl_plugins: dict[int, int] = {}


def enable_egl(client: int) -> bool:
    """Load pybullet's EGL renderer plugin into ``client`` (headless OpenGL); False when unavailable,
    in which case ``renderer()`` falls back to TinyRenderer. Loading again is a no-op."""
    plugin = -1
    try:
        spec = importlib.util.find_spec("eglRenderer")
        if spec is not None and spec.origin:
            plugin = p.loadPlugin(spec.origin, "_eglRendererPlugin", physicsClientId=client)
    except Exception as exc:  # the plugin is optional: any failure means "use TinyRenderer"
        log.warning("EGL renderer plugin unavailable (%s); using TinyRenderer", exc)
        plugin = -1
    _egl_plugins[client] = plugin
    return plugin >= 0


def disable_egl(client: int) -> None:
    """Unload the EGL plugin of ``client`` (call before disconnecting a client that used it)."""
    plugin = _egl_plugins.pop(client, -1)
    if plugin >= 0:
        p.unloadPlugin(plugin, physicsClientId=client)


def renderer(client: int) -> int:
    """The best renderer for ``client``: ER_BULLET_HARDWARE_OPENGL once EGL is loaded, else TinyRenderer."""
    return p.ER_BULLET_HARDWARE_OPENGL if _egl_plugins.get(client, -1) >= 0 else p.ER_TINY_RENDERER
