#!/usr/bin/env python3
"""One table row per training run of the locomotion study, from each run's last evaluation.

    python tools/skill_study.py runs/study/*          # markdown rows for docs/results.md

Each row: the run's name and the flags that differ from train's defaults, env steps, updates, wall
time, normalized accuracy, the span of the skills' mean x-velocities, and the moving skills: for
half_cheetah those with |mean x-velocity| >= 1 m/s; for ant those ending >= 2 m from the start
(also >= 5 m, and how many of the 8 compass octants those end in). The evaluation is the run's own
(fresh deterministic rollouts of every skill, --eval-steps long), not training-time numbers.
"""

from __future__ import annotations

import json
import math
import pathlib
import sys

import tool_args

SETTINGS = ("skills", "worlds", "updates_per_iteration", "batch_size", "max_episode_steps", "include_xy", "seed", "bf16",
            "compile_update")  # fmt: skip
NESTED = ("sac", "disc")


def octant(x: float, y: float) -> int:
  """The compass octant (0..7, counter-clockwise from +x) of a direction."""
  return int(((math.atan2(y, x) + 2 * math.pi) % (2 * math.pi)) // (math.pi / 4)) % 8


def motion(env: str, record: dict) -> dict:
  """Moving-skill figures of one evaluation record."""
  vx = record.get("eval/per_skill_x_velocity", [])
  ends = record.get("eval/per_skill_end_xy", [])
  dist = [math.hypot(x, y) for x, y in ends]
  far = [(x, y) for (x, y), d in zip(ends, dist) if d >= 5.0]
  out = {"vx_min": min(vx, default=math.nan), "vx_max": max(vx, default=math.nan),
         "fast": sum(abs(v) >= 1.0 for v in vx), "end_2m": sum(d >= 2.0 for d in dist), "end_5m": len(far),
         "octants_5m": len({octant(x, y) for x, y in far}), "end_max": max(dist, default=math.nan)}  # fmt: skip
  out["moving"] = out["end_2m"] if env.startswith("ant") else out["fast"]
  return out


def settings(config: dict) -> str:
  """The settings that the study varies, those of the nested SAC and discriminator configs only
  where they differ from their defaults."""
  import dataclasses

  from diayn_warp.train import TrainConfig

  default = json.loads(json.dumps(dataclasses.asdict(TrainConfig())))  # tuples as the saved config's lists
  parts = [f"{k}={config[k]}" for k in SETTINGS if config.get(k) is not None]
  for group in NESTED:
    parts += [f"{group}.{k}={v}" for k, v in config.get(group, {}).items() if default[group].get(k) != v and k in default[group]]
  return ", ".join(parts)


def row(run: pathlib.Path) -> str:
  config = json.loads((run / "config.json").read_text())
  records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line.strip()]
  if not records:
    raise ValueError(f"{run}: no evaluation logged yet")
  last, env = records[-1], config["env"]
  m = motion(env, last)
  moving = (f"{m['moving']} (>= 2 m); {m['end_5m']} >= 5 m in {m['octants_5m']} octants; farthest {m['end_max']:.1f} m"
            if env.startswith("ant") else f"{m['moving']} (abs vx >= 1 m/s)")  # fmt: skip
  return (f"| {run.name} | {env}, {settings(config)} | {last['env_steps'] / 1e6:.1f} M | {last['updates'] / 1e3:.1f} k | "
          f"{last['wall_s']:.0f} s | {last['eval/accuracy_normalized']:.2f} | {m['vx_min']:.2f} .. {m['vx_max']:.2f} | {moving} |")


def main() -> int:
  parser = tool_args.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("runs", nargs="+", help="run directories (each with config.json and metrics.jsonl)")
  args = parser.parse_args()
  print("| run | settings | env steps | updates | wall | normalized accuracy | skills' mean x-velocity, m/s | moving skills |")
  print("| --- | --- | ---: | ---: | ---: | ---: | --- | --- |")
  failed = 0
  for run in map(pathlib.Path, args.runs):
    try:
      print(row(run))
    except (OSError, ValueError, KeyError) as exc:
      print(f"skill_study.py: {run}: {exc}", file=sys.stderr)
      failed = 1
  return failed


if __name__ == "__main__":
  sys.exit(main())
