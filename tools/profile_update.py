#!/usr/bin/env python3
"""Where one SAC + discriminator update spends its time: kernels per update and how long they run.

    python tools/profile_update.py --env half_cheetah --worlds 1024 --batch 8192 --device cuda [--compile] [--bf16]

Runs --updates updates eagerly under torch.profiler and prints, per update, the CUDA kernels
launched and the time they kept the GPU busy (split into matrix products and the rest), with the
kernels that take the longest. On CUDA it also times the same update replayed as one CUDA graph:
the replay time minus the busy time is what the kernels' launches and dependencies cost inside
the graph, the part that fewer kernels lower and faster matmuls do not. On the CPU it reports aten
op calls and their self time instead of kernels (for trying the tool without a GPU).
"""

import argparse
import sys
import tempfile
import time

import tool_args
import torch
import warp as wp
from bench_train import (
  add_update_arguments,
  append_record,
  check_train_config,
  check_update_arguments,
  fill_replay,
  make_runner,
)
from torch.profiler import ProfilerActivity, profile

# Substrings of the kernel names of cuBLAS / CUTLASS matrix products, inductor's Triton matrix-product
# templates (autotuned; their epilogues hold the fused bias, ReLU, casts) and torch's CPU matmul ops.
_MATMUL = (
  "gemm",
  "cutlass",
  "nvjet",
  "xmma",
  "sm90_",
  "sm80_",
  "ampere_",
  "cublas",
  "triton_tem_",
  "aten::mm",
  "aten::addmm",
  "aten::bmm",
  "aten::baddbmm",
)


def _self_time_us(event) -> float:
  # torch >= 2.4 names it self_device_time_total; older releases self_cuda_time_total
  return getattr(event, "self_device_time_total", None) or getattr(event, "self_cuda_time_total", 0.0)


def gpu_kernel_totals(events) -> dict[str, list[float]]:
  """Kernel name -> [calls, self microseconds] over the profile's GPU events.

  A record_function range (the optimizers' "Optimizer.step#...") also shows on the GPU's timeline,
  spanning the kernels it launched: a user annotation, not a kernel, so not busy time. Matching
  by name alone would drop inductor's Triton kernels, whose launches it wraps in a CPU range of
  the kernel's own name; the name match stays only for torch builds that do not mark annotations.
  """
  cpu_ranges = {e.key for e in events if e.device_type == torch.autograd.DeviceType.CPU}

  def annotation(e) -> bool:
    marked = getattr(e, "is_user_annotation", None)
    return marked if marked is not None else (e.key in cpu_ranges and not e.key.startswith("triton_"))

  return {
    e.key: [e.count, _self_time_us(e)]
    for e in events
    if e.device_type == torch.autograd.DeviceType.CUDA and not annotation(e)
  }


def profiled_events(fn, calls: int, cuda: bool, sync):
  """torch.profiler's averaged events over `calls` calls of fn (CPU, and CUDA when `cuda`)."""
  activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if cuda else [])
  with profile(activities=activities) as prof:
    for _ in range(calls):
      fn()
    sync()
  return prof.key_averages()


def kernel_totals(events, cuda: bool) -> dict[str, list[float]]:
  """name -> [calls, self microseconds]: the CUDA kernels, or on the CPU, its counterpart, the aten
  op calls (composite ones included) with their self time."""
  if cuda:
    return gpu_kernel_totals(events)
  return {e.key: [e.count, e.self_cpu_time_total] for e in events if e.key.startswith("aten::")}


def _per_update_rows(totals: dict[str, list[float]], updates: int) -> list[dict]:
  """name -> [calls, microseconds] over `updates` updates as rows per update, the longest first."""
  rows = [
    {"name": name, "per_update": calls / updates, "us_per_update": us / updates} for name, (calls, us) in totals.items()
  ]
  return sorted(rows, key=lambda row: -row["us_per_update"])


def inductor_settings(pairs: list[str]) -> dict:
  """KEY=VALUE strings as torch._inductor.config settings: VALUE a Python literal (else a string)
  of the setting's type (an int does for a float)."""
  import ast

  import torch._inductor.config as inductor_config

  settings = {}
  for pair in pairs:
    key, sep, text = pair.partition("=")
    if not sep or key not in inductor_config._config:  # dotted keys too (triton.cudagraphs)
      raise ValueError(f"--inductor {pair!r}: expected KEY=VALUE with KEY a torch._inductor.config setting")
    try:
      value = ast.literal_eval(text)
    except (ValueError, SyntaxError):
      value = text
    default = inductor_config._config[key].default
    if default is not None and not _same_kind(value, default):
      raise ValueError(f"--inductor {pair!r}: {key} takes a {type(default).__name__} (its default is {default!r})")
    settings[key] = value
  return settings


def _same_kind(value, default) -> bool:
  if isinstance(value, bool) or isinstance(default, bool):  # bool is an int to isinstance
    return isinstance(value, bool) and isinstance(default, bool)
  if isinstance(default, float):
    return isinstance(value, (int, float))
  return isinstance(value, type(default))


def stream_priorities(pairs: list[str]) -> dict[str, int]:
  """STREAM=PRIORITY strings: STREAM main (the one the update is captured on) or one of the agent's
  side streams, PRIORITY an int, lower runs first where kernels of several streams wait for the GPU
  (CUDA clamps it to the device's range; 0 is the default and the lowest)."""
  if not pairs:
    return {}
  from diayn_warp.diayn.agent import DIAYNAgent  # here: a baseline tree's agent may predate SIDE_STREAMS

  streams = ("main", *DIAYNAgent.SIDE_STREAMS)
  priorities = {}
  for pair in pairs:
    name, sep, text = pair.partition("=")
    try:
      value = int(text)
    except ValueError:
      value = None
    if not sep or name not in streams or value is None:
      raise ValueError(f"--priority {pair!r}: expected STREAM=INT with STREAM one of {', '.join(streams)}")
    priorities[name] = value
  return priorities


def _captured(fn, device, name: str, priorities: dict[str, int]):
  """`fn` as a CapturedStep, on a stream of priorities["main"] if given. Without it the call is one
  that a baseline tree's CapturedStep (older than its priority argument) takes too."""
  from diayn_warp.train.graphs import CapturedStep

  if "main" in priorities:
    return CapturedStep(fn, device, name, warmup=3, priority=priorities["main"])
  return CapturedStep(fn, device, name, warmup=3)


def profile_update(args) -> dict:
  cuda = args.device.startswith("cuda")
  sync = (lambda: torch.cuda.synchronize(args.device)) if cuda else (lambda: None)  # the run's device, not cuda:0
  tmp = tempfile.TemporaryDirectory()
  runner = make_runner(args, args.worlds, tmp.name)
  fill_replay(runner, args.batch)  # rows to sample from
  agent = runner.agent
  if args.compile:
    agent.stages = agent.compiled_stages(autotune=args.autotune, inductor=args.inductor_config)
  agent.bf16 = args.bf16 and cuda
  if args.streams != "side":
    from diayn_warp.diayn.update import UpdateSchedule

    agent.schedule = UpdateSchedule(args.streams)
  update = runner.update_launches
  for _ in range(5):  # compile and warm up outside the profile
    update()
  sync()

  events = profiled_events(update, args.updates, cuda, sync)
  totals = kernel_totals(events, cuda)  # name -> [calls, self microseconds]
  op_totals: dict[str, list[float]] = {}  # aten op -> [calls, microseconds of the kernels it launched]
  if cuda:
    # Which torch ops own that time: each op's kernels, launched by the op itself (self) -- names a
    # kernel row like "direct_copy" or "reduce_kernel" by the op that made it.
    for e in events:
      if e.device_type == torch.autograd.DeviceType.CPU and e.key.startswith("aten::") and _self_time_us(e) > 0:
        op_totals[e.key] = [e.count, _self_time_us(e)]
  n = args.updates
  rows = _per_update_rows(totals, n)
  matmul = [row for row in rows if any(tag in row["name"].lower() for tag in _MATMUL)]
  device_name = torch.cuda.get_device_name(args.device) if cuda else "cpu"
  result = {
    "env": args.env,
    "batch": args.batch,
    "hidden": list(args.hidden),
    "skills": args.skills,
    "compile": args.compile,
    "streams": args.streams,
    "update_order": args.update_order,
    "autotune": args.autotune,
    "cublaslt": args.cublaslt,
    "inductor": args.inductor_config,
    "stream_priorities": args.priorities,
    "bf16": agent.bf16,
    "device": device_name,
    "kernels_per_update": sum(row["per_update"] for row in rows),
    "busy_us_per_update": sum(row["us_per_update"] for row in rows),
    "matmul_kernels_per_update": sum(row["per_update"] for row in matmul),
    "matmul_us_per_update": sum(row["us_per_update"] for row in matmul),
    "top": rows[: args.top],
    "top_ops": _per_update_rows(op_totals, n)[: args.top],
  }
  if cuda:
    side = {name: p for name, p in args.priorities.items() if name != "main"}
    if side:
      agent.use_stream_priorities(side)
    graph = _captured(update, runner.env.torch_device, "update", args.priorities)
    result["graph_us_per_update"] = _replay_us(graph, args.updates, sync)
    result["graph_captured"] = graph.captured
    if args.timeline:
      result["timeline"] = _timeline(runner, update, args.updates, sync, args.priorities)
  tmp.cleanup()
  return result


def _replay_us(step, replays: int, sync) -> float:
  """Microseconds per call of a CapturedStep, after its warm-up calls and capture."""
  for _ in range(4):
    step()
  sync()
  start = time.perf_counter()
  for _ in range(replays):
    step()
  sync()
  return (time.perf_counter() - start) / replays * 1e6


def _timeline(runner, update, replays: int, sync, priorities: dict[str, int]) -> dict:
  """The update captured again with timer stamps around its parts (update_timeline.py)."""
  from update_timeline import UpdateTimeline

  timeline = UpdateTimeline(runner.agent, runner.env.torch_device)
  stamped = _captured(timeline.instrument(update), runner.env.torch_device, "stamped update", priorities)
  stamped_us = _replay_us(stamped, replays, sync)
  stamps = []
  for _ in range(replays):
    stamped()
    stamps.append(timeline.read())
  return {"stamped_us_per_update": stamped_us, "captured": stamped.captured, "rows": timeline.table(stamps)}


def report(r: dict) -> None:
  unit = "kernels" if r["device"] != "cpu" else "aten op calls"
  print(
    f"{r['env']}, batch {r['batch']}, hidden {tuple(r['hidden'])}, {r['skills']} skills, {r['device']}, "
    f"compiled stages {r['compile']} (autotune {r['autotune']}), bf16 {r['bf16']}, cuBLASLt {r['cublaslt']}, "
    f"streams {r.get('streams', 'side')}, inductor {r.get('inductor') or 'defaults'}, "
    f"stream priorities {r.get('stream_priorities') or 'defaults'}"
  )
  print(f"{unit} per update: {r['kernels_per_update']:.0f} ({r['matmul_kernels_per_update']:.0f} matrix products)")
  print(f"busy per update: {r['busy_us_per_update']:.1f} us ({r['matmul_us_per_update']:.1f} us in matrix products)")
  if "graph_us_per_update" in r:
    idle = r["graph_us_per_update"] - r["busy_us_per_update"]
    print(
      f"one CUDA graph replay per update: {r['graph_us_per_update']:.1f} us "
      f"({1e6 / r['graph_us_per_update']:.0f} updates/s; "
      f"captured {r['graph_captured']}); not busy {idle:.1f} us, {idle / r['kernels_per_update']:.2f} us per kernel"
    )
  if "timeline" in r:
    from update_timeline import print_table

    print_table(r["timeline"]["rows"], r["graph_us_per_update"], r["timeline"]["stamped_us_per_update"])
  for key, title in (("top", "name"), ("top_ops", "torch op (GPU time of the kernels it launched)")):
    if r.get(key):
      print(f"{'us/update':>10}{'calls':>7}  {title}")
      for row in r[key]:
        print(f"{row['us_per_update']:>10.1f}{row['per_update']:>7.1f}  {row['name'][:100]}")
  sys.stdout.flush()


def main() -> int:
  parser = tool_args.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("--env", default="half_cheetah")
  parser.add_argument(
    "--worlds", type=int, default=1024, help="worlds that fill the replay (the update's cost does not depend on them)"
  )
  parser.add_argument("--skills", type=int, default=50)
  parser.add_argument("--batch", type=int, default=8192)
  parser.add_argument("--hidden", type=int, nargs="+", default=[256, 256, 256])
  parser.add_argument("--device", default=None)
  add_update_arguments(parser)
  parser.add_argument("--updates", type=int, default=20, help="updates profiled (and graph replays timed)")
  parser.add_argument("--compile", action="store_true", help="the update's stages under torch.compile")
  parser.add_argument("--bf16", action="store_true", help="bf16 autocast (CUDA only)")
  parser.add_argument(
    "--inductor",
    action="append",
    default=[],
    metavar="KEY=VALUE",
    help="a torch._inductor.config setting for the compiled stages, over theirs (e.g. combo_kernels=False); repeatable",
  )
  parser.add_argument(
    "--timeline",
    action="store_true",
    help="(CUDA) also replay the update with GPU timer stamps around its parts: which stream runs what, when",
  )
  parser.add_argument(
    "--priority",
    action="append",
    default=[],
    metavar="STREAM=INT",
    help="(CUDA) a priority for one of the update's streams (main, actor, disc, target): lower runs first "
    "when their kernels contend, 0 is the default; repeatable",
  )
  parser.add_argument(
    "--streams",
    choices=("side", "single"),
    default="side",
    help="the update's branches on side streams (the trainer's) or all on one stream",
  )
  parser.add_argument("--top", type=int, default=15, help="kernels listed")
  parser.add_argument("--out", default=None, help="append the result as a JSON line to this file")
  args = parser.parse_args()
  args.device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
  if args.updates < 1 or args.batch < 1 or args.top < 1:
    parser.error(f"--updates, --batch and --top must be >= 1 (got {args.updates}, {args.batch}, {args.top})")
  if args.bf16 and not args.device.startswith("cuda"):
    parser.error(
      f"--bf16 autocasts CUDA matrix products and does nothing on {args.device}: drop it, or use --device cuda"
    )
  check_update_arguments(parser, args)
  if args.timeline and not args.device.startswith("cuda"):
    parser.error("--timeline stamps a captured CUDA graph: use it with --device cuda")
  if args.inductor and not args.compile:
    parser.error("--inductor sets up the compiled update: pass --compile too")
  if args.priority and not args.device.startswith("cuda"):
    parser.error("--priority orders CUDA streams: use it with --device cuda")
  try:
    args.inductor_config = inductor_settings(args.inductor)
    args.priorities = stream_priorities(args.priority)
  except ValueError as exc:
    parser.error(str(exc))
  wp.config.quiet = True  # before the config check, which may initialise Warp
  wp.config.log_level = wp.LOG_WARNING
  check_train_config(parser, args, [args.worlds])
  r = profile_update(args)
  report(r)
  append_record(args.out, r)
  return 0


if __name__ == "__main__":
  sys.exit(main())
