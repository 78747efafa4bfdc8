#!/usr/bin/env python3
"""torch's CPU thread count beside Warp's single-threaded CPU kernels: train iterations timed with
each thread count, on an idle machine and beside busy processes.

    python tools/bench_threads.py --threads 1 2 --busy 0 1 --iterations 200

For each (busy processes, threads) pair a fresh process builds the default CPU training run of
--env (the `diayn-warp train` defaults for a CPU), collects past --learning-starts and then times
--iterations training iterations (one collection step of every world and its updates). `--busy N`
starts N processes that spin a core each (`python -c 'while 1: pass'`) for the measurement and
ends them after it. Prints one JSON line per pair: median and 90th-percentile milliseconds per
iteration. Figures belong in docs/benchmarks.md with card, command and date.
"""

import json
import os
import statistics
import subprocess
import sys
import tempfile

import tool_args

_CHILD = r"""
import json, sys, tempfile, time
import torch
threads, env, iterations = int(sys.argv[1]), sys.argv[2], int(sys.argv[3])
from diayn_warp.train.config import TrainConfig
from diayn_warp.train.runner import Runner
with tempfile.TemporaryDirectory() as out:
  runner = Runner(TrainConfig(env=env, device="cpu", out=out, progress=False, torch_threads=threads))
  assert torch.get_num_threads() == threads, torch.get_num_threads()
  while runner.env_steps < runner.cfg.learning_starts + runner.cfg.batch_size:
    runner.collect(); runner.update()
  times = []
  for _ in range(iterations):
    start = time.perf_counter()
    runner.collect(); runner.update()
    times.append(time.perf_counter() - start)
  runner.release()
print(json.dumps(times))
"""


def main() -> None:
  parser = tool_args.ArgumentParser(prog="bench_threads.py", description=__doc__.split("\n\n")[0])
  parser.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="torch thread counts to time")
  parser.add_argument("--busy", type=int, nargs="+", default=[0, 1], help="busy processes beside the run")
  parser.add_argument("--env", default="point_nav")
  parser.add_argument("--iterations", type=int, default=200, help="timed training iterations")
  args = parser.parse_args()
  if min(args.threads) < 1 or min(args.busy) < 0 or args.iterations < 1:
    parser.error("--threads and --iterations take integers >= 1, --busy integers >= 0")
  root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
  env = {**os.environ, "PYTHONPATH": root + os.pathsep + os.environ.get("PYTHONPATH", "")}
  env.pop("OMP_NUM_THREADS", None)  # the run sets its own
  for busy in args.busy:
    for threads in args.threads:
      spinners = [subprocess.Popen([sys.executable, "-c", "while 1: pass"]) for _ in range(busy)]
      try:
        out = subprocess.run(
          [sys.executable, "-c", _CHILD, str(threads), args.env, str(args.iterations)],
          env=env,
          cwd=tempfile.gettempdir(),
          capture_output=True,
          text=True,
          check=True,
        ).stdout
      finally:
        for spinner in spinners:
          spinner.kill()
          spinner.wait()
      times = sorted(json.loads(out.strip().splitlines()[-1]))
      print(
        json.dumps(
          {
            "env": args.env,
            "busy": busy,
            "torch_threads": threads,
            "iterations": len(times),
            "median_ms": round(1e3 * statistics.median(times), 2),
            "p90_ms": round(1e3 * times[int(0.9 * (len(times) - 1))], 2),
          }
        ),
        flush=True,
      )


if __name__ == "__main__":
  main()
