#!/usr/bin/env python3
"""Where one collection step spends its time: the physics' kernels against everything around them.

    python tools/profile_collection.py --env half_cheetah --worlds 16384 --device cuda

A collection step is the actor's forward pass, the env step (action -> ctrl, frame_skip x mjw.step,
evaluation / reset / observation kernels), discriminator features, the replay write and skill
resampling. This profiles --steps calls each of bare physics (frame_skip x mjw.step alone), the env
step and the collection step under torch.profiler, each as training runs it (one replayed graph on
CUDA), and splits the kernels of each by the first of the three that launches one of its name:
physics, the env's own kernels, the collection's own. So it shows, kernel by kernel, what
bench_train.py's "x bare" column measures, and whether the physics itself costs more under the
policy's actions. On CUDA it also times, in interleaved rounds, the three graphs, variants of them
(the env step captured as the collection is, the collection without its physics or split in two)
and bare physics and the env step with fresh uniform actions. On the CPU the tables
list aten op calls and their self time (Warp's CPU kernels are not profiled).
"""

import argparse
import statistics
import sys
import tempfile

import tool_args
import torch
import warp as wp
from bench_train import _timed, append_record, check_train_config, make_runner, with_fresh_actions
from profile_update import kernel_totals, profiled_events

from diayn_warp.diayn import SACConfig

PARTS = ("physics", "env kernels", "collection's own")


def split_by_stage(totals: dict[str, dict[str, list[float]]], steps: int) -> dict:
  """Each stage's kernels per env step as rows, the longest first, each put in the part of the first
  stage that launches a kernel of its name: bare physics' are the physics, the env step's others its
  own kernels (evaluation, reset, observation), the collection's others its own (actor, replay,
  skills). Per stage and part: the kernel count and busy microseconds."""
  owner: dict[str, str] = {}
  for part, names in zip(PARTS, totals.values()):
    for name in names:
      owner.setdefault(name, part)
  result = {}
  for stage, kernels in totals.items():
    parts = {part: {"kernels": 0.0, "busy_us": 0.0, "rows": []} for part in PARTS}
    for name, (calls, us) in kernels.items():
      part = parts[owner[name]]
      part["rows"].append({"name": name, "per_step": calls / steps, "us_per_step": us / steps})
      part["kernels"] += calls / steps
      part["busy_us"] += us / steps
    for part in parts.values():
      part["rows"].sort(key=lambda row: -row["us_per_step"])
    result[stage] = {part: value for part, value in parts.items() if value["rows"]}
  return result


def _without(runner, method: str):
  """The collection's launches with one of the env's methods (its physics, its whole step) left out."""
  env = runner.env

  def launches():
    setattr(env, method, lambda: None)  # an instance attribute over the method, for this call only
    try:
      runner.collect_launches()
    finally:
      delattr(env, method)

  return launches


def profile_collection(args) -> dict:
  from diayn_warp.sim.bench import bare_physics
  from diayn_warp.train.graphs import CapturedStep

  cuda = args.device.startswith("cuda")
  sync = (lambda: torch.cuda.synchronize(args.device)) if cuda else (lambda: None)  # the run's device, not cuda:0
  tmp = tempfile.TemporaryDirectory()
  runner = make_runner(args, args.worlds, tmp.name)
  env = runner.env
  for _ in range(args.warmup):  # leave the initial pose: the physics' cost depends on the state
    runner.collect()
  # Each as it runs in training: replayed graphs on CUDA (the collection's is captured by its first
  # calls), eager launches on the CPU. The env step and bare physics keep the last action as ctrl.
  stages = {"bare physics": bare_physics(env), "env step": env.step, "collection": runner.collect}
  for fn in stages.values():
    for _ in range(3):
      fn()
  sync()
  totals = {name: kernel_totals(profiled_events(fn, args.steps, cuda, sync), cuda) for name, fn in stages.items()}
  result = {
    "env": args.env,
    "worlds": args.worlds,
    "skills": args.skills,
    "hidden": list(args.hidden),
    "device": torch.cuda.get_device_name(args.device) if cuda else "cpu",
    "frame_skip": env.spec.frame_skip,
    "graphs": runner.graph_status,
    "kernels": split_by_stage(totals, args.steps),
  }
  if cuda:
    # More stages, timed only, that tell the env step's cost inside the collection's graph apart from
    # the torch work around it: the env step alone captured the way the collection is (torch's
    # capture with Warp's inside it, not Warp's own), the collection with the physics left out, and
    # its torch work as a graph of its own followed by the env's graph.
    stages["env step, torch-captured"] = CapturedStep(env.launch_step, env.torch_device, "env step", warmup=3)
    stages["collection w/o physics"] = CapturedStep(
      _without(runner, "_physics"), env.torch_device, "no physics", warmup=3
    )
    around_env = CapturedStep(_without(runner, "launch_step"), env.torch_device, "around the env step", warmup=3)

    def split():  # the same work as the collection's, as the torch part's graph and the env's own
      around_env()
      env.step()

    stages["torch graph + env graph"] = split
    # The physics' cost depends on the actions: the same graphs with fresh uniform actions written
    # first, as bench_train.py's "full env step" row does.
    stages["bare physics, fresh actions"] = with_fresh_actions(wp.to_torch(env.data.ctrl), stages["bare physics"])
    stages["env step, fresh actions"] = with_fresh_actions(env.action, env.step)
    for fn in list(stages.values())[3:]:
      for _ in range(4):
        fn()
    times = {name: [] for name in stages}
    for _ in range(args.rounds):
      for name, fn in stages.items():
        times[name].append(_timed(fn, args.steps, sync))
    result["us_per_step"] = {name: statistics.median(t) / args.steps * 1e6 for name, t in times.items()}
  env.check_overflow()
  tmp.cleanup()
  return result


def report(r: dict, top: int) -> None:
  unit = "kernels" if r["device"] != "cpu" else "aten op calls"
  print(
    f"{r['env']}, {r['worlds']} worlds, {r['skills']} skills, hidden {tuple(r['hidden'])}, {r['device']}, "
    f"frame_skip {r['frame_skip']}, graphs {r['graphs']}"
  )
  print(f"{'stage':<14}{'part':<18}{unit + '/step':>16}{'busy us/step':>14}")
  for stage, parts in r["kernels"].items():
    for part, value in parts.items():
      print(f"{stage:<14}{part:<18}{value['kernels']:>16.1f}{value['busy_us']:>14.1f}")
  if "us_per_step" in r:
    bare = r["us_per_step"]["bare physics"]
    print(f"{'graph replay':<30}{'us/step':>10}{'x bare':>8}{'env steps/s':>14}")
    for name, us in r["us_per_step"].items():
      print(f"{name:<30}{us:>10.1f}{bare / us:>8.3f}{r['worlds'] / us * 1e6:>14,.0f}")
  for part in PARTS[1:]:
    rows = r["kernels"]["collection"].get(part, {"rows": []})["rows"]
    if rows:
      print(f"{'us/step':>10}{'calls':>7}  the collection's {unit}: {part}, longest first")
      for row in rows[:top]:
        print(f"{row['us_per_step']:>10.1f}{row['per_step']:>7.1f}  {row['name'][:100]}")
  sys.stdout.flush()


def main() -> int:
  parser = tool_args.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("--env", default="half_cheetah")
  parser.add_argument("--worlds", type=int, default=16384)
  parser.add_argument("--skills", type=int, default=50)
  parser.add_argument("--hidden", type=int, nargs="+", default=[256, 256, 256])
  parser.add_argument("--device", default=None)
  parser.add_argument("--steps", type=int, default=20, help="env steps profiled (and per timed round)")
  parser.add_argument("--rounds", type=int, default=3, help="(CUDA) interleaved timing rounds (medians reported)")
  parser.add_argument("--warmup", type=int, default=100, help="untimed collection steps first")
  parser.add_argument("--top", type=int, default=20, help="kernels listed")
  parser.add_argument("--out", default=None, help="append the result as a JSON line to this file")
  args = parser.parse_args()
  args.device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
  if min(args.steps, args.rounds, args.top, args.worlds) < 1 or args.warmup < 0:
    parser.error(
      f"--steps, --rounds, --top and --worlds must be >= 1 and --warmup >= 0 "
      f"(got {args.steps}, {args.rounds}, {args.top}, {args.worlds}, {args.warmup})"
    )
  # What make_runner's TrainConfig reads beside these: the update's settings, unused here.
  args.batch, args.update_order, args.cublaslt = 1, SACConfig.update_order, False
  wp.config.quiet = True
  wp.config.log_level = wp.LOG_WARNING
  check_train_config(parser, args, [args.worlds])
  r = profile_collection(args)
  report(r, args.top)
  append_record(args.out, r)
  return 0


if __name__ == "__main__":
  sys.exit(main())
