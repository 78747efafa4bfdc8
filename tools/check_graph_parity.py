#!/usr/bin/env python3
"""On CUDA: the graph-captured env step gives the same results as the eager one.

    python tools/check_graph_parity.py --env half_cheetah --worlds 1024 --steps 200

Every step, a graph-captured env, an eager env and a second captured env start from the same
state and take the same action; the script prints the largest observation / reward differences
(graph vs eager, and graph vs graph as the run-to-run floor of GPU physics) and exits 1 if graph
vs eager exceeds max(1e-5, 10 x that floor).
"""

import sys

import tool_args
import torch
import warp as wp


def main() -> int:
  parser = tool_args.ArgumentParser(description=__doc__.splitlines()[1])
  parser.add_argument("--env", default="half_cheetah")
  parser.add_argument("--worlds", type=int, default=1024)
  parser.add_argument("--steps", type=int, default=200)
  args = parser.parse_args()
  for flag, value in (("--worlds", args.worlds), ("--steps", args.steps)):
    if value < 1:
      parser.error(f"{flag} must be >= 1 (got {value})")
  if not torch.cuda.is_available():
    parser.error("this check compares CUDA graphs with eager launches: it needs a CUDA GPU, and torch sees none here")
  wp.config.quiet = True
  wp.config.log_level = wp.LOG_WARNING
  from diayn_warp.sim import BatchedEnv, env_names

  if args.env not in env_names():
    parser.error(f"--env {args.env}: no such env; choose one of: {', '.join(sorted(env_names()))}")

  kw = dict(name=args.env, num_worlds=args.worlds, device="cuda", seed=5, max_episode_steps=50)
  graph, eager, again = BatchedEnv(**kw), BatchedEnv(**kw, use_graph=False), BatchedEnv(**kw)
  if not graph.captured or eager.captured:
    print(
      f"the env step was not captured as a graph (captured {graph.captured}, eager {eager.captured}): nothing to compare"
    )
    return 1
  gen = torch.Generator().manual_seed(0)
  worst = {"graph vs eager": 0.0, "graph vs graph": 0.0}
  resets = 0
  for _ in range(args.steps):
    # Same state and action into every env, one step, compare: GPU contact order is not
    # deterministic, so a long free run would measure chaos, not the capture.
    state = graph.state_dict()
    eager.load_state_dict(state)
    again.load_state_dict(state)
    action = (torch.rand(args.worlds, graph.act_dim, generator=gen) * 2 - 1).cuda()
    for env in (graph, eager, again):
      env.step(action)
    for key, other in (("graph vs eager", eager), ("graph vs graph", again)):
      diff = max(
        tool_args.largest_difference(graph.obs, other.obs), tool_args.largest_difference(graph.reward, other.reward)
      )
      worst[key] = max(worst[key], diff)
    if not torch.equal(graph.done, eager.done):
      print(f"MISMATCH: graph and eager ended different episodes ({int((graph.done != eager.done).sum())} worlds)")
      return 1
    resets += int(graph.done.sum())
  print(
    f"{args.env} x{args.worlds}, {args.steps} steps from shared states, {resets} resets: "
    + ", ".join(f"max |diff| {k} {v:.2e}" for k, v in worst.items())
    + f"; conditional refresh {graph.conditional_forward}"
  )
  return 0 if worst["graph vs eager"] <= max(1e-5, 10 * worst["graph vs graph"]) else 1


if __name__ == "__main__":
  sys.exit(main())
