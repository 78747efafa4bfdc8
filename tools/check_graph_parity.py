#!/usr/bin/env python3
"""On CUDA: the graph-captured env step gives the same results as the eager one.

    python tools/check_graph_parity.py --env half_cheetah --worlds 1024 --steps 200

Two envs with the same seed step with the same actions (random, drawn on the host); the script
prints the largest observation and reward differences and exits 1 if they exceed 1e-5.
"""

import argparse
import sys

import torch
import warp as wp


def main() -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
  parser.add_argument("--env", default="half_cheetah")
  parser.add_argument("--worlds", type=int, default=1024)
  parser.add_argument("--steps", type=int, default=200)
  args = parser.parse_args()
  wp.config.quiet = True
  wp.config.log_level = wp.LOG_WARNING
  from diayn_warp.sim import BatchedEnv

  graph = BatchedEnv(name=args.env, num_worlds=args.worlds, device="cuda", seed=5, max_episode_steps=50)
  eager = BatchedEnv(name=args.env, num_worlds=args.worlds, device="cuda", seed=5, max_episode_steps=50, use_graph=False)
  assert graph.captured and not eager.captured
  gen = torch.Generator().manual_seed(0)
  worst_obs = worst_rew = 0.0
  resets = 0
  for _ in range(args.steps):
    action = (torch.rand(args.worlds, graph.act_dim, generator=gen) * 2 - 1).cuda()
    graph.step(action)
    eager.step(action)
    worst_obs = max(worst_obs, float((graph.obs - eager.obs).abs().max()))
    worst_rew = max(worst_rew, float((graph.reward - eager.reward).abs().max()))
    resets += int(graph.done.sum())
    assert torch.equal(graph.done, eager.done)
  print(f"{args.env} x{args.worlds}, {args.steps} steps, {resets} resets: "
        f"max |obs diff| {worst_obs:.2e}, max |reward diff| {worst_rew:.2e}")
  return 0 if worst_obs <= 1e-5 and worst_rew <= 1e-5 else 1


if __name__ == "__main__":
  sys.exit(main())
