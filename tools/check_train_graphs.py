#!/usr/bin/env python3
"""On CUDA: the graph-captured collection and update give the same results as the eager ones.

    python tools/check_train_graphs.py --env half_cheetah --worlds 1024 --steps 50 --updates 20

Collection: three runners with the same seed (eager, captured, captured again) collect --steps
steps with deterministic actions; the script compares the replay rows they wrote (the second
captured run is the floor: GPU contact ordering is not deterministic in MuJoCo-Warp).
Update: two agents with the same weights take --updates steps on one fixed batch with fixed
policy noise, one eagerly and one by replaying the captured graph. Exits 1 when captured vs eager
exceeds max(1e-4, 10 x the floor) for collection or 1e-4 relative for the weights.
"""

import argparse
import sys
import tempfile

import torch
import warp as wp


def _runner(args, tmp, name, graphs):
  from diayn_warp.diayn import DiscriminatorConfig, SACConfig
  from diayn_warp.train import Runner, TrainConfig

  cfg = TrainConfig(env=args.env, skills=8, worlds=args.worlds, device=args.device, out=tmp, run_name=name, batch_size=512,
                    learning_starts=0, buffer_size=args.worlds * (args.steps + 1), progress=False, export=False,
                    eval_steps=1, eval_episodes_per_skill=1, max_episode_steps=20, cuda_graphs=graphs, tf32=False,
                    sac=SACConfig(hidden=(64, 64)), disc=DiscriminatorConfig(hidden=(64, 64)))  # fmt: skip
  runner = Runner(cfg)
  actor = runner.agent.actor
  # no policy noise in this check (and no autograd history into the replay rows)
  runner.agent.act = torch.no_grad()(lambda x, deterministic=False: actor.deterministic(x))
  return runner


def check_collection(args, tmp) -> bool:
  runners = [_runner(args, tmp, name, graphs) for name, graphs in (("eager", False), ("graph", True), ("again", True))]
  for _ in range(args.steps):
    for r in runners:
      r.collect()
  torch.cuda.synchronize()
  status = [r.graph_status["collection"] for r in runners]
  n = runners[0].replay.size

  def diff(a, b):
    return max((a.replay.storage[k][:n].float() - b.replay.storage[k][:n].float()).abs().max().item() for k in a.replay.storage)

  eager, graph, again = runners
  vs_eager, floor = diff(graph, eager), diff(graph, again)
  ok = status[1] == "graph" and vs_eager <= max(1e-4, 10 * floor)
  print(f"collection ({status}): {n} replay rows, max |graph - eager| {vs_eager:.3g}, "
        f"max |graph - graph| {floor:.3g} -> {'ok' if ok else 'MISMATCH'}")  # fmt: skip
  return ok


def check_update(args, tmp) -> bool:
  from diayn_warp.train.graphs import CapturedStep

  runner = _runner(args, tmp, "update", True)
  for _ in range(max(1, 512 // args.worlds + 1)):
    runner.collect()
  agent = runner.agent
  batch = {k: v.clone() for k, v in runner.replay.sample(512).items()}
  for key in ("noise_next", "noise_pi"):
    batch[key] = torch.randn(512, agent.act_dim, device=batch["obs"].device)

  def snapshot():
    tensors = [*agent.parameters(), *agent.buffers()]
    for opt in (agent.actor_opt, agent.critic_opt, agent.disc_opt, agent.alpha_opt):
      for state in (opt.state.values() if opt is not None else ()):
        tensors += [v for v in state.values() if torch.is_tensor(v)]
    return tensors

  agent.update(batch)  # creates the optimizer state, so the shared start below includes it
  start = [t.detach().clone() for t in snapshot()]
  for _ in range(args.updates):
    agent.update(batch)
  eager = [t.detach().clone() for t in snapshot()]

  step = CapturedStep(lambda: agent.update(batch), runner.env.torch_device, "update check", warmup=1)
  step()  # warm-up (eager)
  step()  # capture, then one replay
  now = snapshot()
  assert len(now) == len(start) == len(eager), "optimizer state changed shape between runs"
  with torch.no_grad():  # back to the shared start, in place (the graph holds these addresses)
    for t, s in zip(now, start):
      t.copy_(s)
  for _ in range(args.updates):
    step()
  if torch.cuda.is_available():
    torch.cuda.synchronize()
  rel = max(((a - b).abs().max() / b.abs().max().clamp_min(1e-6)).item() for a, b in zip(snapshot(), eager))
  ok = step.captured and rel <= 1e-4
  print(f"update (captured={step.captured}): {args.updates} updates on one batch, max relative weight / optimizer-state "
        f"difference captured vs eager {rel:.3g} -> {'ok' if ok else 'MISMATCH'}")  # fmt: skip
  return ok


def main() -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
  parser.add_argument("--env", default="half_cheetah")
  parser.add_argument("--worlds", type=int, default=1024)
  parser.add_argument("--steps", type=int, default=50)
  parser.add_argument("--updates", type=int, default=20)
  parser.add_argument("--device", default="cuda", help=argparse.SUPPRESS)  # cpu: a dry run of the script's logic
  args = parser.parse_args()
  wp.config.quiet = True
  wp.config.log_level = wp.LOG_WARNING
  with tempfile.TemporaryDirectory() as tmp:
    ok = check_collection(args, tmp)
    ok = check_update(args, tmp) and ok
  return 0 if ok else 1


if __name__ == "__main__":
  sys.exit(main())
