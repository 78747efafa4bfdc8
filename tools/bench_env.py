#!/usr/bin/env python3
"""Env throughput benchmark: bare physics beside the full env step.

    python tools/bench_env.py --envs half_cheetah ant --worlds 4096 16384 --device cuda

Same as `diayn-warp bench-env ...`. Results go to stdout (and --out as JSON lines); the GPU figures
live in docs/benchmarks.md.
"""

import sys

from diayn_warp.cli import main

if __name__ == "__main__":
  sys.exit(main(["bench-env", *sys.argv[1:]]))
