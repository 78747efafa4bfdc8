"""Best skill for a task: roll out every skill in parallel worlds and rank them by task return
(with the task's own measures beside it: hurdles cleared, waypoints reached)."""

from __future__ import annotations

import json
import pathlib

import torch

from diayn_warp import outputs
from diayn_warp.atomic import write_text
from diayn_warp.cli_configs import BestSkillConfig  # noqa: F401  (the command's config, importable without torch)
from diayn_warp.sim import resolve_device
from diayn_warp.uses.frozen import FrozenSkills
from diayn_warp.uses.rollout import make_env, rollout
from diayn_warp.uses.tasks import make_task, task_env_name


def best_skill(cfg: BestSkillConfig, path: pathlib.Path | None = None) -> dict:
  """Rank the skills; the ranking goes to `path` (finetune's run directory), or by default to
  OUT/RUN_NAME/best_skill.json, a fresh folder (outputs.run_dir)."""
  cfg.validate()
  device = resolve_device(cfg.device)
  announce = path is None
  if path is None:
    path = outputs.run_dir(cfg.out, cfg.run_name, f"best-skill-{cfg.task}", cfg.overwrite) / "best_skill.json"
  skills = FrozenSkills.load(cfg.bundle, device)
  k = skills.num_skills
  env_name = task_env_name(cfg.task, skills.env_name)
  env = make_env(
    skills,
    k * cfg.episodes,
    device,
    env_name,
    cfg.seed,
    max_episode_steps=cfg.steps,
    sized_by="--episodes (per skill) or --steps",
  )
  task = make_task(cfg.task, env)
  if announce:
    print(f"best-skill: ranking {k} skills on {cfg.task}, writing to {path}", flush=True)
  steps = env.max_episode_steps
  world_skill = torch.arange(k * cfg.episodes, device=env.torch_device) % k
  result = rollout(
    env, skills, world_skill, task, steps, cfg.seed, progress="rolling out every skill" if cfg.progress else None
  )

  def by_skill(values: torch.Tensor) -> torch.Tensor:
    """[k, episodes] of per-world values: world w runs skill w % k in its episode w // k."""
    return values.float().view(cfg.episodes, k).T

  per_skill = by_skill(result.returns)
  mean, std = per_skill.mean(1), per_skill.std(1) if cfg.episodes > 1 else torch.zeros(k, device=env.torch_device)
  order = torch.argsort(mean, descending=True).tolist()
  mean, std = mean.tolist(), std.tolist()  # to the host once, not a read per skill
  # A success rate only where the task has a goal to meet (a v5 reward or +x velocity has none).
  success = by_skill(result.success).mean(1).tolist() if task.has_success else [None] * k
  # The task's own measures at each episode's end (hurdles cleared, waypoints reached), per skill.
  measures = {name: by_skill(value).mean(1).tolist() for name, value in result.metrics.items()}
  rows = [
    {
      "rank": i + 1,
      "skill": z,
      "mean_return": mean[z],
      "std_return": std[z],
      "success_rate": success[z],
      "measures": {name: per[z] for name, per in measures.items()},
    }
    for i, z in enumerate(order)
  ]
  report = {
    "bundle": str(cfg.bundle),
    "task": cfg.task,
    "env": env_name,
    "episodes_per_skill": cfg.episodes,
    "steps": steps,
    "best_skill": order[0],
    "ranking": rows,
  }
  write_text(path, json.dumps(report, indent=2))
  print(f"task {cfg.task} on {env_name}: {k} skills x {cfg.episodes} episodes of {steps} steps")
  print(
    "rank  skill  mean return    std" + ("  success" if task.has_success else "") + "".join(f"  {n}" for n in measures)
  )
  for row in rows[: min(k, 10)]:
    line = f"{row['rank']:>4}  {row['skill']:>5}  {row['mean_return']:>11.3f}  {row['std_return']:>5.2f}"
    line += f"  {row['success_rate']:>7.2f}" if task.has_success else ""
    print(line + "".join(f"  {value:>{len(name)}.2f}" for name, value in row["measures"].items()))
  print(f"best skill: {order[0]}; ranking written to {path}")
  return report
