#!/usr/bin/env python3
"""Training throughput against bare physics, measured in one process on one device.

    python tools/bench_train.py --env half_cheetah --worlds 16384 --batch 8192 --device cuda

Prints, each also as a ratio to bare graph-captured physics (in env steps/s): bare physics, the full
env step, collection with the policy (actor forward + env step + replay insert + skill
resampling), gradient updates/s at --batch, and end-to-end training (collection + the configured
updates per collected batch). Figures belong in docs/benchmarks.md with card, command and date.
"""

import argparse
import statistics
import sys
import tempfile
import time

import torch
import warp as wp


def _rate(fn, repeats: int, sync) -> float:
  fn()
  sync()
  times = []
  for _ in range(3):
    start = time.perf_counter()
    for _ in range(repeats):
      fn()
    sync()
    times.append(time.perf_counter() - start)
  return repeats / statistics.median(times)


def main() -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
  parser.add_argument("--env", default="half_cheetah")
  parser.add_argument("--worlds", type=int, default=16384)
  parser.add_argument("--skills", type=int, default=50)
  parser.add_argument("--batch", type=int, default=8192)
  parser.add_argument("--hidden", type=int, nargs="+", default=[256, 256, 256])
  parser.add_argument("--device", default=None)
  parser.add_argument("--repeats", type=int, default=20, help="timed calls per round (3 rounds, median)")
  args = parser.parse_args()
  wp.config.quiet = True
  wp.config.log_level = wp.LOG_WARNING
  from diayn_warp.diayn import DiscriminatorConfig, SACConfig
  from diayn_warp.sim.bench import measure
  from diayn_warp.train import Runner, TrainConfig

  hidden = tuple(args.hidden)
  physics = measure(args.env, args.worlds, args.device or ("cuda" if torch.cuda.is_available() else "cpu"),
                    args.repeats, 3, 20)  # fmt: skip
  bare_env_steps = physics["bare_physics_steps_per_s"] / physics["frame_skip"]
  with tempfile.TemporaryDirectory() as tmp:
    cfg = TrainConfig(env=args.env, skills=args.skills, worlds=args.worlds, device=args.device, out=tmp, run_name="bench",
                      batch_size=args.batch, learning_starts=0, buffer_size=max(4 * args.worlds, args.batch),
                      progress=False, export=False, eval_steps=1, sac=SACConfig(hidden=hidden),
                      disc=DiscriminatorConfig(hidden=hidden))  # fmt: skip
    runner = Runner(cfg)
    sync = torch.cuda.synchronize if runner.env.is_cuda else (lambda: None)
    runner.random_until = 0
    for _ in range(max(1, args.batch // args.worlds + 1)):
      runner.collect()  # fill the replay with enough rows for a batch
    collect = _rate(runner.collect, args.repeats, sync) * args.worlds
    batch = runner.replay.sample(args.batch)
    updates = _rate(lambda: runner.agent.update(batch), args.repeats, sync)

    def iteration():
      runner.collect()
      runner.update()

    end_to_end = _rate(iteration, args.repeats, sync) * args.worlds
    device = torch.cuda.get_device_name() if runner.env.is_cuda else "cpu"
  rows = [
    ("bare physics (env steps/s)", bare_env_steps),
    ("full env step", physics["env_steps_per_s"]),
    ("collection with policy", collect),
    ("end-to-end training", end_to_end),
  ]
  print(f"{args.env}, {args.worlds} worlds, {args.skills} skills, hidden {hidden}, batch {args.batch}, {device}")
  for name, value in rows:
    print(f"{name:<28}{value:>14,.0f}  {value / bare_env_steps:>6.2f} x bare")
  print(f"{'updates/s at batch ' + str(args.batch):<28}{updates:>14,.1f}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
