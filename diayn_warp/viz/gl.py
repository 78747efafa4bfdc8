"""Pick MuJoCo's offscreen GL backend: EGL where a GPU is, OSMesa on CPU (MUJOCO_GL overrides)."""

from __future__ import annotations

import ctypes.util
import os


class NoGLError(RuntimeError):
  """No usable OpenGL backend for offscreen rendering."""


_NEEDS = {"egl": ("EGL", "libegl1"), "osmesa": ("OSMesa", "libosmesa6")}


def choose_backend(preferred: str | None = None) -> str:
  """Set MUJOCO_GL / PYOPENGL_PLATFORM (mujoco reads them when imported); return the backend."""
  backend = preferred or os.environ.get("MUJOCO_GL")
  if backend is None:
    backend = "egl" if _has_nvidia() and ctypes.util.find_library("EGL") else "osmesa"
  backend = backend.lower()
  if backend not in _NEEDS:
    raise NoGLError(f"GL backend {backend!r} is not supported for offscreen rendering; use egl or osmesa")
  lib, package = _NEEDS[backend]
  if ctypes.util.find_library(lib) is None:
    other = next(
      (name for name, (other_lib, _) in _NEEDS.items() if name != backend and ctypes.util.find_library(other_lib)), None
    )
    hint = f" or pass --gl {other}" if other else ""
    raise NoGLError(f"no {lib} library for MUJOCO_GL={backend}: install it (Debian: apt-get install {package}){hint}")
  import sys

  loaded = sys.modules.get("mujoco.rendering.classic.gl_context")
  imported_with = getattr(loaded, "_MUJOCO_GL", None)
  if imported_with is not None and imported_with != backend:
    raise NoGLError(
      f"mujoco was already imported with MUJOCO_GL={imported_with or '(unset)'}; set MUJOCO_GL={backend} before starting"
    )
  os.environ["MUJOCO_GL"] = backend
  os.environ["PYOPENGL_PLATFORM"] = backend
  return backend


def _has_nvidia() -> bool:
  return os.path.exists("/dev/nvidia0") or os.path.exists("/dev/nvidiactl")
