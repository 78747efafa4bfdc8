"""A quiet Warp: no banner, no "Module ... load on device" lines and, on a machine without a GPU,
no notice that no CUDA driver was found, for library users as for the CLI. Set
DIAYN_WARP_VERBOSE=1 to hear Warp as it is."""

from __future__ import annotations

import os
import sys

VERBOSE_VAR = "DIAYN_WARP_VERBOSE"
_done = False


def verbose() -> bool:
  return bool(os.environ.get(VERBOSE_VAR))


def quiet_warp() -> None:
  """Configure Warp once, before it initialises (importing diayn_warp.sim does this)."""
  global _done
  if _done or verbose():
    return
  _done = True
  import warp as wp

  wp.config.quiet = True
  wp.config.log_level = wp.LOG_WARNING
  _init_without_driver_notice(wp)


def _init_without_driver_notice(wp) -> None:
  """wp.init() where torch sees no GPU, with stderr closed for the call: Warp's native code prints a
  notice that no CUDA driver was found, which would come before every message of a CPU run."""
  import torch

  if torch.cuda.is_available():
    return  # Warp initialises when first used, and has nothing to say
  try:
    sys.stderr.flush()
    fd = sys.__stderr__.fileno() if sys.__stderr__ is not None else 2
  except (AttributeError, OSError, ValueError):
    fd = 2
  saved = os.dup(fd)
  try:
    with open(os.devnull, "w") as null:
      os.dup2(null.fileno(), fd)
      wp.init()
  finally:
    os.dup2(saved, fd)
    os.close(saved)


def route_mujoco_warnings() -> None:
  """MuJoCo's warnings to Python's logging: without a handler MuJoCo prints them and appends them
  to MUJOCO_LOG.TXT in the working directory (the CLI and the tests install this)."""
  import logging

  import mujoco

  log = logging.getLogger("mujoco")
  mujoco.set_mju_user_warning(lambda message: log.warning("MuJoCo warning: %s", message))


quiet_warp()  # on import: diayn_warp.sim imports this module first
