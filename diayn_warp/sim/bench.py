"""Env throughput: bare `mjw.step` x frame_skip beside the full env step, interleaved in one process.

Throughput depends on the state (worlds gain contacts as they leave their initial pose), so the two
are measured in alternating rounds on the same worlds and the medians compared.
"""

from __future__ import annotations

import json
import statistics
import time
from collections.abc import Callable

import torch
import warp as wp

from diayn_warp.sim.batched_env import BatchedEnv
from diayn_warp.sim.devices import resolve_device


def _timed(fn, steps: int, sync) -> float:
  sync()
  start = time.perf_counter()
  for _ in range(steps):
    fn()
  sync()
  return time.perf_counter() - start


def bare_physics(env: BatchedEnv) -> Callable[[], None]:
  """One call = frame_skip bare `mjw.step`s of env's worlds, nothing else; captured and replayed
  when the env step is (so the two are compared like with like)."""
  if not env.captured:
    return lambda: env.run(env.physics)
  graph = env.record_graph(env.physics)
  return lambda: env.run(lambda: wp.capture_launch(graph, stream=env.stream))


def array_bytes(*objects) -> int:
  """Bytes of the distinct Warp arrays held by these objects and the MuJoCo-Warp / diayn_warp
  structs they reference (an env: its mjw Data, Model and our buffers). Exact, unlike device
  memory in use, which also counts allocator caches, graphs and the CUDA context."""
  seen: set[int] = set()

  def walk(obj) -> int:
    if id(obj) in seen:
      return 0
    seen.add(id(obj))
    if isinstance(obj, wp.array):
      return obj.capacity or 0
    if isinstance(obj, (list, tuple)):
      return sum(walk(v) for v in obj)
    if type(obj).__module__.startswith(("mujoco_warp", "diayn_warp")) and hasattr(obj, "__dict__"):
      return sum(walk(v) for v in vars(obj).values())
    return 0

  return sum(walk(o) for o in objects)


def world_bytes(env: BatchedEnv) -> float:
  """Warp array bytes one of the env's worlds holds: all of its arrays but its model, which the
  worlds share."""
  return (array_bytes(env) - array_bytes(env.model)) / env.num_worlds


def measure(name: str, num_worlds: int, device: str, steps: int, rounds: int, warmup: int) -> dict:
  env = BatchedEnv(name=name, num_worlds=num_worlds, device=device)
  action = torch.zeros(num_worlds, env.act_dim, device=env.torch_device)
  for _ in range(warmup):
    env.action.uniform_(-1, 1)
    env.step()
  env.action.copy_(action)

  bare = bare_physics(env)
  bare()  # its graph's first replay (loading it onto the device) is not part of a timed round
  env.synchronize()
  bare_times, env_times = [], []
  for _ in range(rounds):
    bare_times.append(_timed(bare, steps, env.synchronize))
    env_times.append(_timed(env.step, steps, env.synchronize))
  fs = env.spec.frame_skip
  bare_t, env_t = statistics.median(bare_times), statistics.median(env_times)
  result = {
    "env": name,
    "worlds": num_worlds,
    "device": torch.cuda.get_device_name(env.torch_device) if env.is_cuda else "cpu",
    "frame_skip": fs,
    "graph": env.captured,
    "bare_physics_steps_per_s": num_worlds * fs * steps / bare_t,
    "env_steps_per_s": num_worlds * steps / env_t,
    "env_physics_steps_per_s": num_worlds * fs * steps / env_t,
  }
  result["env_vs_bare"] = result["env_physics_steps_per_s"] / result["bare_physics_steps_per_s"]
  env.check_overflow()
  return result


def run(config) -> list[dict]:
  """The bench-env command (config: cli_configs.BenchEnvConfig, which sim does not import: the CLI sits above it)."""
  config.validate()
  device = resolve_device(config.device)
  results = []
  header = f"{'env':<13}{'worlds':>8}{'bare phys/s':>14}{'env steps/s':>14}{'env phys/s':>14}{'env/bare':>9}"
  print(header, flush=True)
  for name in config.envs:
    for n in config.worlds:
      r = measure(name, n, device, config.steps, config.rounds, config.warmup)
      results.append(r)
      print(
        f"{name:<13}{n:>8}{r['bare_physics_steps_per_s']:>14,.0f}{r['env_steps_per_s']:>14,.0f}"
        f"{r['env_physics_steps_per_s']:>14,.0f}{r['env_vs_bare']:>9.2f}",
        flush=True,
      )
      if config.out:
        with open(config.out, "a") as f:
          f.write(json.dumps(r) + "\n")
  return results
