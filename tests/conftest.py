import os

import warp as wp

# Module-load timings from Warp's kernel cache drown test output; keep warnings.
wp.config.quiet = True
wp.config.log_level = wp.LOG_WARNING
os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
