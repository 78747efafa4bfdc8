#!/usr/bin/env python3
"""On CUDA: the graph-captured collection and update give the same results as the eager ones.

    python tools/check_train_graphs.py --env half_cheetah --worlds 1024 --steps 50 --updates 20

Collection: three runners with the same seed (eager, captured, captured again) collect --steps
steps with deterministic actions; the script compares the replay rows they wrote (the second
captured run is the floor: GPU contact ordering is not deterministic in MuJoCo-Warp).
Update: from the same weights, optimizer state and RNG state, --updates steps run eagerly and by
replaying the captured graph, twice: the agent's step on one fixed batch with fixed policy noise,
and the Runner's whole update (replay sampling and policy noise drawn from the RNG, metric sums);
with --compile both use the update's stages under torch.compile (captured compiled kernels vs the
same compiled code run eagerly), with --autotune their autotuned matrix products, with --bf16
bf16 autocast; --cublaslt prefers cuBLASLt throughout. Alpha is auto-tuned, so its step (on
the actor's stream) is compared too.
Exits 1 when captured vs eager exceeds max(1e-4, 10 x the floor) for collection or 1e-4 relative
for the weights, optimizer state and sums.
"""

import sys
import tempfile

import tool_args
import torch
import warp as wp
from check_update import state_tensors

CHECK_BATCH = 512  # rows per update in the update checks


def _runner(args, tmp, name, graphs, update_settings=False):
  from diayn_warp.diayn import DiscriminatorConfig, SACConfig
  from diayn_warp.train import Runner, TrainConfig

  cfg = TrainConfig(
    env=args.env,
    skills=8,
    worlds=args.worlds,
    device=args.device,
    out=tmp,
    run_name=name,
    batch_size=CHECK_BATCH,
    learning_starts=0,
    buffer_size=args.worlds * (args.steps + 1),
    progress=False,
    export=False,
    eval_steps=1,
    eval_episodes_per_skill=1,
    max_episode_steps=20,
    cuda_graphs=graphs,
    tf32=False,
    compile_update=update_settings and args.compile,
    compile_autotune=update_settings and args.autotune,
    bf16=update_settings and args.bf16,
    cublaslt=args.cublaslt,
    sac=SACConfig(hidden=(64, 64), autotune_alpha=True),
    disc=DiscriminatorConfig(hidden=(64, 64)),
  )
  runner = Runner(cfg)
  actor = runner.agent.actor
  # The worlds step on the noiseless action (noise would let the runs' float differences grow into
  # different trajectories); the collection's noisy draw still runs, into a buffer of its own whose
  # running sum is compared too (a draw frozen into the graph would differ from the eager one's).
  drawn, runner.drawn_sum = torch.zeros_like(runner.env.action), torch.zeros_like(runner.env.action)
  draw = runner.acting.launch

  @torch.no_grad()
  def launch(policy_obs, action_out):
    draw(policy_obs, drawn)
    runner.drawn_sum.add_(drawn)
    action_out.copy_(actor.deterministic(policy_obs))

  runner.acting.launch = launch
  return runner


def check_collection(args, tmp) -> bool:
  runners = [_runner(args, tmp, name, graphs) for name, graphs in (("eager", False), ("graph", True), ("again", True))]
  for _ in range(args.steps):
    for r in runners:
      r.collect()
  torch.cuda.synchronize(args.device)
  status = [r.graph_status["collection"] for r in runners]
  n = runners[0].replay.size

  def diff(a, b):
    return max(tool_args.largest_difference(a.replay.storage[k][:n], b.replay.storage[k][:n]) for k in a.replay.storage)

  eager, graph, again = runners
  vs_eager, floor = diff(graph, eager), diff(graph, again)
  ok = status[1] == "graph" and vs_eager <= max(1e-4, 10 * floor)
  print(
    f"collection ({status}): {n} replay rows, max |graph - eager| {vs_eager:.3g}, "
    f"max |graph - graph| {floor:.3g} -> {'ok' if ok else 'MISMATCH'}"
  )
  # The draws: the same noise streams, advanced alike, and the same sum of drawn actions.
  same_streams = all(torch.equal(r.acting.rng_state, eager.acting.rng_state) for r in runners)
  draws_vs_eager, draws_floor = (tool_args.largest_difference(graph.drawn_sum, r.drawn_sum) for r in (eager, again))
  drawn_ok = same_streams and draws_vs_eager <= max(1e-4 * args.steps, 10 * draws_floor)
  print(
    f"collection's action draws: noise streams {'equal' if same_streams else 'DIFFERENT'}, sum over {args.steps} steps "
    f"max |graph - eager| {draws_vs_eager:.3g}, max |graph - graph| {draws_floor:.3g} "
    f"-> {'ok' if drawn_ok else 'MISMATCH'}"
  )
  return ok and drawn_ok


def _max_rel(tensors, reference) -> float:
  """The largest max |a - b| / max |b| over tensor pairs; inf where a NaN or inf appears."""

  def relative(a, b) -> float:
    diff = tool_args.largest_difference(a, b)
    return (
      diff if diff == float("inf") else diff / max(tool_args.largest_magnitude(b), 1e-6)
    )  # NaN in b: inf, not inf/inf

  return max(relative(a, b) for a, b in zip(tensors, reference))


class CheckFailed(Exception):
  """A check that could not compare what it set out to: one line, exit 1."""


def _captured_vs_eager(fn, tensors, device, updates: int, name: str) -> tuple[bool, float]:
  """Run fn `updates` times eagerly, then as a replayed graph from the same start (state and RNG).

  Returns (captured, max relative difference of `tensors()` between the two runs).
  """
  from diayn_warp.train.graphs import CapturedStep

  cuda = torch.device(device).type == "cuda"
  # The generator of `device` (cuda:N), not of the current device, which torch.cuda's defaults take.
  if cuda:
    get_rng = lambda: torch.cuda.get_rng_state(device)
    set_rng = lambda state: torch.cuda.set_rng_state(state, device)
  else:
    get_rng, set_rng = torch.get_rng_state, torch.set_rng_state
  fn()  # creates the optimizer state and metric sums, so the shared start includes them
  start = [t.detach().clone() for t in tensors()]
  rng = get_rng()
  for _ in range(updates):
    fn()
  eager = [t.detach().clone() for t in tensors()]
  # The comparison means nothing if the updates left the weights where they started (step counters
  # and metric sums are scalars that always move, so only tensors of rank >= 1 count here).
  moved = _max_rel(*zip(*[(a, b) for a, b in zip(eager, start) if a.dim()]))
  if not moved > 1e-6:
    raise CheckFailed(f"{name}: {updates} eager updates did not change the state (max relative change {moved:.3g})")
  step = CapturedStep(fn, device, name, warmup=1)
  step()  # warm-up (eager)
  step()  # capture, then one replay
  now = tensors()
  if not len(now) == len(start) == len(eager):
    raise CheckFailed(f"{name}: the optimizer state changed shape between the eager and the captured runs")
  with torch.no_grad():  # back to the shared start, in place (the graph holds these addresses)
    for t, s in zip(now, start):
      t.copy_(s)
  set_rng(rng)  # a replay draws from the generator's state at replay time, like the eager calls
  for _ in range(updates):
    step()
  if cuda:
    torch.cuda.synchronize(device)
  rel = _max_rel(tensors(), eager)
  return step.captured, rel


def check_update(args, tmp) -> bool:
  runner = _runner(args, tmp, "update", True, update_settings=True)
  for _ in range(max(1, CHECK_BATCH // args.worlds + 1)):
    runner.collect()
  agent, device = runner.agent, runner.env.torch_device
  batch = {k: v.clone() for k, v in runner.replay.sample(CHECK_BATCH).items()}
  for key in ("noise_next", "noise_pi"):
    batch[key] = torch.randn(CHECK_BATCH, agent.act_dim, device=batch["obs"].device)

  def snapshot():
    return state_tensors(agent)

  ok = True
  # 1. The SAC + discriminator step alone, on one fixed batch with fixed policy noise.
  captured, rel = _captured_vs_eager(lambda: agent.update(batch), snapshot, device, args.updates, "update check")
  good = captured and rel <= 1e-4
  print(
    f"update (captured={captured}): {args.updates} updates on one batch, max relative weight / optimizer-state "
    f"difference captured vs eager {rel:.3g} -> {'ok' if good else 'MISMATCH'}"
  )
  ok &= good
  # 2. What the Runner captures: replay sampling and policy noise from the RNG, metric sums.
  captured, rel = _captured_vs_eager(
    runner.update_launches, lambda: [*snapshot(), *runner.sums.values()], device, args.updates, "runner update check"
  )
  good = captured and rel <= 1e-4
  print(
    f"runner update (captured={captured}): {args.updates} updates sampled from the replay, max relative weight / "
    f"optimizer-state / metric-sum difference captured vs eager {rel:.3g} -> {'ok' if good else 'MISMATCH'}"
  )
  return ok and good


def main() -> int:
  parser = tool_args.ArgumentParser(description=__doc__.splitlines()[1])
  parser.add_argument("--env", default="half_cheetah")
  parser.add_argument("--worlds", type=int, default=1024)
  parser.add_argument("--steps", type=int, default=50)
  parser.add_argument("--updates", type=int, default=20)
  parser.add_argument("--device", default="cuda", help="CUDA device (cuda or cuda:N)")
  parser.add_argument(
    "--compile", action="store_true", help="the update checks run the update's stages under torch.compile"
  )
  parser.add_argument("--autotune", action="store_true", help="with --compile: max-autotuned matrix products")
  parser.add_argument("--bf16", action="store_true", help="the update checks run under bf16 autocast")
  parser.add_argument("--cublaslt", action="store_true", help="prefer cuBLASLt for matrix products")
  args = parser.parse_args()
  for flag, value in (("--worlds", args.worlds), ("--steps", args.steps), ("--updates", args.updates)):
    if value < 1:
      parser.error(f"{flag} must be >= 1 (got {value})")
  if args.worlds * (args.steps + 1) < CHECK_BATCH:
    parser.error(
      f"--worlds x (--steps + 1) must be at least {CHECK_BATCH}, the update checks' batch "
      f"(got {args.worlds} x {args.steps + 1}); collect more"
    )
  if args.autotune and not args.compile:
    parser.error("--autotune tunes the compiled update: pass --compile too")
  if not args.device.startswith("cuda"):
    parser.error(f"--device {args.device}: this check compares CUDA graphs with eager launches; use cuda or cuda:N")
  if not torch.cuda.is_available():
    parser.error("this check needs a CUDA GPU, and torch sees none on this machine")
  wp.config.quiet = True
  wp.config.log_level = wp.LOG_WARNING
  from diayn_warp.sim import env_names

  if args.env not in env_names():
    parser.error(f"--env {args.env}: no such env; choose one of: {', '.join(sorted(env_names()))}")
  with tempfile.TemporaryDirectory() as tmp:
    try:
      ok = check_collection(args, tmp)
      ok = check_update(args, tmp) and ok
    except CheckFailed as exc:
      print(f"FAILED: {exc}")
      return 1
  return 0 if ok else 1


if __name__ == "__main__":
  sys.exit(main())
