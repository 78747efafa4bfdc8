import warp as wp

# Module-load timings from Warp's kernel cache drown test output; keep warnings.
wp.config.quiet = True
wp.config.log_level = wp.LOG_WARNING
