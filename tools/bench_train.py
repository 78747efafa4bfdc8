#!/usr/bin/env python3
"""Training throughput against bare physics, measured interleaved in one process on one device.

    python tools/bench_train.py --env half_cheetah --worlds 16384 --batch 8192 --device cuda

For each world count it builds one training Runner and times, in alternating rounds on the same
worlds: bare graph-captured physics (mjw.step x frame_skip) with the ctrl left as it is and with
fresh uniform actions written first (the physics' cost depends on the actions and on the state
they lead to, and the rounds share the worlds), the full env step, collection with
the policy (actor forward + env step + discriminator features + replay insert + skill
resampling) eager and as one CUDA graph, gradient updates at --batch (eager, captured, captured
with bf16 autocast; with --compile also captured with the update's stages under torch.compile, in
fp32 and, on CUDA, under bf16 autocast; --autotune max-autotunes their matrix products), and
end-to-end training (captured collection + the configured updates).
Env-step rates are printed with their ratio to bare physics. Memory per world: the bytes of the env's
arrays (exact) and, on CUDA, over the world count with the replay excluded, the device memory the
process holds after the run (allocator caches, graphs and the context too) and the live allocations
of torch and Warp's memory pool (caches not counted). With several world counts, the live
allocations' growth per added world is printed too: the fixed costs cancel in it.
Figures belong in docs/benchmarks.md with card, command and date.
"""

import argparse
import gc
import json
import statistics
import sys
import tempfile
import time

import tool_args
import torch
import warp as wp


def _timed(fn, calls: int, sync) -> float:
  sync()
  start = time.perf_counter()
  for _ in range(calls):
    fn()
  sync()
  return time.perf_counter() - start


def _device_used(device) -> int:
  free, total = torch.cuda.mem_get_info(device)
  return total - free


def _live_bytes(device) -> int:
  """Bytes of live allocations: torch's (CUDA graph pools included) and Warp's memory pool's. Blocks a
  freed runner leaves cached in either pool are not counted, unlike in _device_used."""
  live = torch.cuda.memory_allocated(device)
  if wp.is_mempool_enabled(device):
    live += wp.get_mempool_used_mem_current(device)
  return live


def growth_per_world(records: list[dict]) -> list[tuple[int, int, float]]:
  """(worlds before, worlds after, bytes per added world) between consecutive world counts' live
  allocations, replay excluded: the fixed costs (networks, the update's graph pool, the CUDA context)
  cancel, so this is what a world costs."""
  rows = sorted((r for r in records if "live_bytes" in r), key=lambda r: r["worlds"])
  return [
    (
      a["worlds"],
      b["worlds"],
      ((b["live_bytes"] - b["replay_bytes"]) - (a["live_bytes"] - a["replay_bytes"])) / (b["worlds"] - a["worlds"]),
    )
    for a, b in zip(rows, rows[1:])
    if b["worlds"] > a["worlds"]
  ]


def _update_with(runner, **settings):
  """runner's update with these agent attributes swapped in for the call (the other rows keep theirs,
  even when a capture fails)."""
  agent = runner.agent

  def update():
    saved = {key: getattr(agent, key) for key in settings}
    for key, value in settings.items():
      setattr(agent, key, value)
    try:
      runner.update_launches()
    finally:
      for key, value in saved.items():
        setattr(agent, key, value)

  return update


def fill_replay(runner, batch: int) -> None:
  """Collect until the replay holds one batch: Runner.update does nothing before that."""
  while runner.replay.size < batch:
    runner.collect()


def with_fresh_actions(actions: torch.Tensor, step):
  """`step` after fresh uniform actions in [-1, 1] are written into `actions` (one torch kernel)."""

  def stepped():
    actions.uniform_(-1, 1)
    step()

  return stepped


def append_record(path: str | None, record: dict) -> None:
  """Append a result as one JSON line (nothing without a path)."""
  if path:
    with open(path, "a") as f:
      f.write(json.dumps(record) + "\n")


def add_update_arguments(parser: argparse.ArgumentParser) -> None:
  """--update-order and --cublaslt, read by make_runner, and --autotune, for the compiled update."""
  from diayn_warp.diayn.config import UPDATE_ORDERS, SACConfig

  parser.add_argument("--update-order", default=SACConfig.update_order, choices=UPDATE_ORDERS, help="sac.update_order")
  parser.add_argument(
    "--cublaslt", action="store_true", help="prefer cuBLASLt for matrix products (TrainConfig.cublaslt)"
  )
  parser.add_argument(
    "--autotune",
    action="store_true",
    help="compiled updates with max-autotuned matrix products (TrainConfig.compile_autotune)",
  )


def check_update_arguments(parser: argparse.ArgumentParser, args) -> None:
  """What TrainConfig.validate says of --compile-autotune, for the tools' --autotune (a usage error)."""
  if args.autotune and not args.compile:
    parser.error("--autotune tunes the compiled update: pass --compile too")
  if args.autotune and not args.device.startswith("cuda"):
    parser.error("--autotune tunes CUDA matrix products: use it with --device cuda")


def train_config(args, num_worlds: int, out_dir: str):
  """The TrainConfig the measurements use: args.env, .skills, .batch, .hidden (actor, critics and
  discriminator alike), .update_order, .cublaslt and .device; updates from the first step, no evaluation or export."""
  from diayn_warp.diayn import DiscriminatorConfig, SACConfig
  from diayn_warp.train import TrainConfig

  hidden = tuple(args.hidden)
  cfg = TrainConfig(
    env=args.env,
    skills=args.skills,
    worlds=num_worlds,
    device=args.device,
    out=out_dir,
    run_name="bench",
    batch_size=args.batch,
    learning_starts=0,
    buffer_size=max(4 * num_worlds, args.batch),
    progress=False,
    export=False,
    eval_steps=1,
    eval_episodes_per_skill=1,
    cublaslt=args.cublaslt,
    sac=SACConfig(hidden=hidden, update_order=args.update_order),
    disc=DiscriminatorConfig(hidden=hidden),
  )
  return cfg


def make_runner(args, num_worlds: int, out_dir: str):
  from diayn_warp.train import Runner

  return Runner(train_config(args, num_worlds, out_dir))


def check_train_config(parser: argparse.ArgumentParser, args, world_counts) -> None:
  """The measurements' TrainConfig and --out validated before any work: a bad value is a one-line usage error."""
  from diayn_warp.checks import appendable_file

  # Before the config's own checks, which would name its flags (--sac.hidden, --batch-size).
  if min(args.hidden) < 1:
    parser.error(f"--hidden needs positive widths (got {' '.join(map(str, args.hidden))})")
  if args.batch < 1:
    parser.error(f"--batch must be >= 1 (got {args.batch})")
  try:
    appendable_file("out", args.out)
    for n in world_counts:
      train_config(args, n, tempfile.gettempdir()).resolved()
  except ValueError as exc:
    parser.error(str(exc))


def bench(args, num_worlds: int) -> dict:
  from diayn_warp.sim.bench import array_bytes, bare_physics
  from diayn_warp.train.graphs import CapturedStep

  device = args.device
  cuda = device.startswith("cuda")
  used_before = _device_used(device) if cuda else 0
  live_before = _live_bytes(device) if cuda else 0
  hidden = tuple(args.hidden)
  tmp = tempfile.TemporaryDirectory()
  runner = make_runner(args, num_worlds, tmp.name)
  env, agent = runner.env, runner.agent
  sync = (lambda: torch.cuda.synchronize(device)) if cuda else (lambda: None)  # the run's device, not the current one
  for _ in range(args.warmup):  # leave the initial pose (throughput depends on the state)
    runner.collect()
  fill_replay(runner, args.batch)  # else "end-to-end training" would time collection alone

  bare = bare_physics(env)
  bare_fresh_actions = with_fresh_actions(wp.to_torch(env.data.ctrl), bare)  # held actions make physics cheaper
  env_step = with_fresh_actions(env.action, env.step)

  def collect_eager():
    runner.use_graphs = False
    runner.collect()
    runner.use_graphs = cuda

  def iteration():
    runner.collect()
    runner.update()

  stages = {
    "bare physics": bare,
    "bare physics, fresh actions": bare_fresh_actions,
    "full env step": env_step,
    "collection, eager": collect_eager,
  }
  if cuda:
    stages["collection, one CUDA graph"] = runner.collect
  stages["end-to-end training"] = iteration
  update_stages = {}
  if not args.no_updates:
    update_stages["updates, eager"] = runner.update_launches
    if cuda:
      update_stages["updates, CUDA graph"] = CapturedStep(runner.update_launches, env.torch_device, "update", warmup=3)

      update_stages["updates, CUDA graph, bf16"] = CapturedStep(
        _update_with(runner, bf16=True), env.torch_device, "update bf16", warmup=3
      )
    if args.compile:
      try:
        update = _update_with(runner, stages=agent.compiled_stages(autotune=args.autotune))
      except ValueError as exc:
        print(f"--compile: {exc}; the compiled-update row is skipped")
      else:
        name = ("updates, CUDA graph, compiled" if cuda else "updates, compiled") + (
          ", autotuned" if args.autotune else ""
        )
        update_stages[name] = CapturedStep(update, env.torch_device, "update compiled", warmup=3) if cuda else update
        if cuda:  # its own compiled stages: autocast is part of what gets compiled
          update = _update_with(runner, stages=agent.compiled_stages(autotune=args.autotune), bf16=True)
          update_stages[name + ", bf16"] = CapturedStep(update, env.torch_device, "update compiled bf16", warmup=3)

  for fn in list(stages.values()) + list(update_stages.values()):
    for _ in range(4):  # compile, warm up and capture outside the timed rounds
      fn()
  sync()
  times = {name: [] for name in [*stages, *update_stages]}
  for _ in range(args.rounds):
    for name, fn in stages.items():
      times[name].append(_timed(fn, args.steps, sync))
    for name, fn in update_stages.items():
      times[name].append(_timed(fn, args.update_calls, sync))
  env.check_overflow()

  result = {
    "env": args.env,
    "worlds": num_worlds,
    "skills": args.skills,
    "hidden": list(hidden),
    "batch": args.batch,
    "device": torch.cuda.get_device_name(device) if cuda else "cpu",
    "graphs": runner.graph_status,
    "frame_skip": env.spec.frame_skip,
    "env_steps_per_s": {},
    "updates_per_s": {},
  }
  for name in stages:
    result["env_steps_per_s"][name] = num_worlds * args.steps / statistics.median(times[name])
  for name in update_stages:
    result["updates_per_s"][name] = args.update_calls / statistics.median(times[name])
  for name, step in update_stages.items():
    if isinstance(step, CapturedStep) and not step.captured:
      result["updates_per_s"][name + f" (capture failed: {step.failed})"] = result["updates_per_s"].pop(name)
  replay_bytes = runner.replay.nbytes
  result["replay_bytes"] = replay_bytes
  result["env_array_bytes_per_world"] = array_bytes(env, runner.skills) / num_worlds
  if cuda:
    used = _device_used(device) - used_before
    result["gpu_bytes_per_world"] = (used - replay_bytes) / num_worlds
    result["live_bytes"] = _live_bytes(device) - live_before
    result["live_bytes_per_world"] = (result["live_bytes"] - replay_bytes) / num_worlds
  tmp.cleanup()
  return result


def report(r: dict) -> None:
  bare = r["env_steps_per_s"]["bare physics"]
  print(
    f"\n{r['env']}, {r['worlds']} worlds, {r['skills']} skills, hidden {tuple(r['hidden'])}, batch {r['batch']}, "
    f"{r['device']}, graphs {r['graphs']}"
  )
  print(f"{'stage':<34}{'env steps/s':>14}{'x bare':>8}{'physics steps/s':>17}")
  for name, value in r["env_steps_per_s"].items():
    print(f"{name:<34}{value:>14,.0f}{value / bare:>8.2f}{value * r['frame_skip']:>17,.0f}")
  for name, value in r["updates_per_s"].items():
    print(f"{name + ' (batch ' + str(r['batch']) + ')':<34}{value:>14,.1f} updates/s")
  print(
    f"env arrays per world (MuJoCo-Warp data and model, our buffers): "
    f"{r['env_array_bytes_per_world'] / 1024:,.1f} KiB; "
    f"replay {r['replay_bytes'] / 2**20:,.0f} MiB"
  )
  if "gpu_bytes_per_world" in r:
    print(
      f"device memory in use per world (replay excluded; allocator caches, graphs and context included): "
      f"{r['gpu_bytes_per_world'] / 1024:,.1f} KiB"
    )
    print(
      f"live allocations per world (torch tensors and graph pools, Warp's pool; replay excluded): "
      f"{r['live_bytes_per_world'] / 1024:,.1f} KiB"
    )
  sys.stdout.flush()


def main() -> int:
  parser = tool_args.ArgumentParser(description=__doc__.splitlines()[1])
  parser.add_argument("--env", default="half_cheetah")
  parser.add_argument("--worlds", type=int, nargs="+", default=[16384])
  parser.add_argument("--skills", type=int, default=50)
  parser.add_argument("--batch", type=int, default=8192)
  parser.add_argument("--hidden", type=int, nargs="+", default=[256, 256, 256])
  parser.add_argument("--device", default=None)
  add_update_arguments(parser)
  parser.add_argument("--steps", type=int, default=20, help="env steps per timed round")
  parser.add_argument("--update-calls", type=int, default=50, help="updates per timed round")
  parser.add_argument("--rounds", type=int, default=3, help="interleaved rounds (medians reported)")
  parser.add_argument("--warmup", type=int, default=100, help="untimed collection steps first")
  parser.add_argument("--no-updates", action="store_true", help="skip the update-rate rows")
  parser.add_argument(
    "--compile",
    action="store_true",
    help="add rows with the update's stages under torch.compile (on CUDA: fp32 and bf16)",
  )
  parser.add_argument("--out", default=None, help="append results as JSON lines to this file")
  args = parser.parse_args()
  args.device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
  check_update_arguments(parser, args)
  for flag, value in (("--steps", args.steps), ("--update-calls", args.update_calls), ("--rounds", args.rounds)):
    if value < 1:
      parser.error(f"{flag} must be >= 1 (got {value})")
  if args.warmup < 0:
    parser.error(f"--warmup must be >= 0 (got {args.warmup})")
  wp.config.quiet = True  # before the config check, which may initialise Warp
  wp.config.log_level = wp.LOG_WARNING
  check_train_config(parser, args, args.worlds)
  records = []
  for n in args.worlds:
    # Give the last runner's memory back first, so that this world count's "in use" figure starts
    # from a clean baseline (torch's caching allocator would keep its blocks and hide ours).
    gc.collect()
    if torch.cuda.is_available():
      torch.cuda.empty_cache()
    r = bench(args, n)
    report(r)
    append_record(args.out, r)
    records.append(r)
  for low, high, per_world in growth_per_world(records):
    print(f"live allocations per added world, {low} -> {high} worlds (fixed costs cancel): {per_world / 1024:,.1f} KiB")
  return 0


if __name__ == "__main__":
  sys.exit(main())
