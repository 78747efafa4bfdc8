#!/usr/bin/env python3
"""One table row per training run of the locomotion study, from each run's last evaluation.

    python tools/skill_study.py runs/study/*          # markdown rows for docs/results.md

Each row: the run's name and the settings the study varies, env steps, updates, wall time,
normalized accuracy, the span of the skills' mean x-velocities, and the moving skills by the env's
rule (half_cheetah: |mean x-velocity| >= 1 m/s; ant: ending >= 2 m from the start), with those
ending >= 5 m away and the compass octants they end in. The evaluation is the run's own (fresh
deterministic rollouts of every skill), not training-time numbers.
"""

from __future__ import annotations

import json
import pathlib
import sys

import tool_args

SETTINGS = (
  "skills",
  "worlds",
  "updates_per_iteration",
  "batch_size",
  "max_episode_steps",
  "include_xy",
  "terminate_when_unhealthy",
  "seed",
  "bf16",
  "compile_update",
)
NESTED = ("sac", "disc")


def settings(config: dict) -> str:
  """The settings that the study varies, those of the nested SAC and discriminator configs only
  where they differ from their defaults."""
  import dataclasses

  from diayn_warp.train import TrainConfig

  default = json.loads(json.dumps(dataclasses.asdict(TrainConfig())))  # tuples as the saved config's lists
  parts = [f"{k}={config[k]}" for k in SETTINGS if config.get(k) is not None]
  for group in NESTED:
    parts += [
      f"{group}.{k}={v}" for k, v in config.get(group, {}).items() if default[group].get(k) != v and k in default[group]
    ]
  return ", ".join(parts)


def row(run: pathlib.Path) -> str:
  config = json.loads((run / "config.json").read_text())
  records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line.strip()]
  if not records:
    raise ValueError(f"{run}: no evaluation logged yet")
  last, env = records[-1], config["env"]
  farthest = max(last["eval/per_skill_end_distance"])
  moving = (
    f"{last['eval/moving_skills']}; {last['eval/far_skills']} end >= 5 m away, in {last['eval/far_skill_octants']} "
    f"octants; farthest {farthest:.1f} m"
  )
  return (
    f"| {run.name} | {env}, {settings(config)} | {last['env_steps'] / 1e6:.1f} M | {last['updates'] / 1e3:.1f} k | "
    f"{last['wall_s']:.0f} s | {last['eval/accuracy_normalized']:.2f} | {last['eval/x_velocity_min']:.2f} .. "
    f"{last['eval/x_velocity_max']:.2f} | {moving} |"
  )


def main() -> int:
  parser = tool_args.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("runs", nargs="+", help="run directories (each with config.json and metrics.jsonl)")
  args = parser.parse_args()
  print(
    "| run | settings | env steps | updates | wall | normalized accuracy "
    "| skills' mean x-velocity, m/s | moving skills |"
  )
  print("| --- | --- | ---: | ---: | ---: | ---: | --- | --- |")
  failed = 0
  for run in map(pathlib.Path, args.runs):
    try:
      print(row(run))
    except KeyError as exc:
      print(f"skill_study.py: {run}: its last evaluation has no {exc}: a run of an older diayn-warp", file=sys.stderr)
      failed = 1
    except (OSError, ValueError) as exc:
      print(f"skill_study.py: {run}: {exc}", file=sys.stderr)
      failed = 1
  return failed


if __name__ == "__main__":
  sys.exit(main())
