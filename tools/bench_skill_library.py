#!/usr/bin/env python3
"""onnxruntime CPU latency of SkillLibrary.act at batch 1 and throughput at batch 4096.

    python tools/bench_skill_library.py [BUNDLE] [--threads N]

Without a bundle it exports an untrained half_cheetah-sized one (17 obs, 6 actions, 50 skills,
2 x 300 hidden) into a temporary folder first. Figures go to docs/benchmarks.md.
"""

import pathlib
import platform
import statistics
import sys
import tempfile
import time

import numpy as np
import tool_args


def _untrained_bundle(folder: pathlib.Path) -> pathlib.Path:
  import torch

  from diayn_warp.bundle import write_bundle
  from diayn_warp.diayn import DIAYNAgent, DiscriminatorConfig, FeatureSpec, SACConfig
  from diayn_warp.train import TrainConfig

  torch.manual_seed(0)
  info = {
    "name": "half_cheetah",
    "gym_id": "HalfCheetah-v5",
    "mjcf_sha256": "0" * 64,
    "frame_skip": 5,
    "timestep": 0.01,
    "control_dt": 0.05,
    "max_episode_steps": 1000,
    "include_xy": False,
    "obs_names": [f"o{i}" for i in range(17)],
    "action_names": [f"a{i}" for i in range(6)],
    "action_low": [-1.0] * 6,
    "action_high": [1.0] * 6,
  }
  cfg = TrainConfig(env="half_cheetah", skills=50)
  agent = DIAYNAgent(
    17,
    6,
    50,
    FeatureSpec.resolve(cfg.disc, info["obs_names"]),
    -np.ones(6),
    np.ones(6),
    SACConfig(),
    DiscriminatorConfig(),
    "cpu",
  )
  return write_bundle(agent, info, cfg, {}, folder / "bench.skills")


def main() -> int:
  parser = tool_args.ArgumentParser(description=__doc__.splitlines()[1])
  parser.add_argument("bundle", nargs="?")
  parser.add_argument("--threads", type=int, default=1, help="onnxruntime intra-op threads")
  parser.add_argument("--repeats", type=int, default=5000, help="batch-1 calls timed")
  args = parser.parse_args()
  if args.repeats < 1:
    parser.error(f"--repeats must be >= 1 (got {args.repeats})")
  from skill_library import BundleError, SkillLibrary
  from skill_library.library import thread_count_problem

  problem = thread_count_problem(args.threads)  # before the untrained bundle, whose export starts Warp
  if problem:
    parser.error(f"--threads {problem} (got {args.threads})")

  with tempfile.TemporaryDirectory() as tmp:
    path = args.bundle or _untrained_bundle(pathlib.Path(tmp))
    try:
      lib = SkillLibrary.load(path, threads=args.threads)
    except (BundleError, ValueError) as exc:
      parser.error(str(exc))
    skill = min(3, lib.num_skills - 1)  # any skill: the timing does not depend on which
    rng = np.random.default_rng(0)
    one = rng.standard_normal((1, lib.obs_dim)).astype(np.float32)
    for _ in range(200):
      lib.act(one, skill)
    times = []
    for _ in range(args.repeats):
      t = time.perf_counter()
      lib.act(one, skill)
      times.append(time.perf_counter() - t)
    big = rng.standard_normal((4096, lib.obs_dim)).astype(np.float32)
    skills = rng.integers(0, lib.num_skills, 4096)
    for _ in range(5):
      lib.act(big, skills)
    rounds = []
    for _ in range(30):
      t = time.perf_counter()
      lib.act(big, skills)
      rounds.append(time.perf_counter() - t)
  median_us = statistics.median(times) * 1e6
  p90_us = sorted(times)[int(0.9 * len(times))] * 1e6
  throughput = 4096 / statistics.median(rounds)
  print(f"cpu: {platform.processor() or platform.machine()}, onnxruntime threads {args.threads}")
  print(f"batch 1: median {median_us:.1f} us, p90 {p90_us:.1f} us")
  print(f"batch 4096: {throughput / 1e6:.2f} M actions/s ({statistics.median(rounds) * 1e3:.2f} ms per call)")
  return 0


if __name__ == "__main__":
  sys.exit(main())
