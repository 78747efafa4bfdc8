import warp as wp

from diayn_warp.viz.gl import NoGLError, choose_backend

# Module-load timings from Warp's kernel cache drown test output; keep warnings.
wp.config.quiet = True
wp.config.log_level = wp.LOG_WARNING

# mujoco picks its offscreen GL backend at import: choose one now (OSMesa on CPU) if installed.
try:
  GL_BACKEND = choose_backend()
except NoGLError:
  GL_BACKEND = None
