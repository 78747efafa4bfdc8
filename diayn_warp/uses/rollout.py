"""Batched rollouts of frozen skills: one skill per world, all worlds stepping together."""

from __future__ import annotations

import dataclasses

import torch
import tqdm

from diayn_warp.sim import BatchedEnv
from diayn_warp.sim.bench import world_bytes
from diayn_warp.train.memory import check_fits, free_bytes
from diayn_warp.uses.frozen import FrozenSkills
from diayn_warp.uses.tasks import Task


@dataclasses.dataclass
class Rollout:
  skill: torch.Tensor  # [n]
  returns: torch.Tensor  # [n] task return of each world's first episode
  success: torch.Tensor  # [n] the task's success flag at any time in that episode
  obs: torch.Tensor  # [T, n, obs_dim] observations s_1..s_T (end of each step)
  com_xy: torch.Tensor  # [T, n, 2]
  lengths: torch.Tensor  # [n] steps of the first episode
  metrics: dict[str, torch.Tensor]


@torch.no_grad()
def rollout(
  env: BatchedEnv,
  skills: FrozenSkills,
  world_skill: torch.Tensor,
  task: Task,
  steps: int,
  seed: int = 0,
  noise: float = 0.0,
  progress: str | None = None,
) -> Rollout:
  """Run each world's skill for one episode of up to `steps` env steps (deterministic + noise);
  `progress`: a progress bar of the steps with this description."""
  env.reset(seed=seed)
  task.reset()
  gen = torch.Generator(device=env.torch_device).manual_seed(seed)
  n = env.num_worlds
  alive = torch.ones(n, dtype=torch.bool, device=env.torch_device)
  returns = torch.zeros(n, device=env.torch_device)
  lengths = torch.zeros(n, dtype=torch.long, device=env.torch_device)
  obs_trace = torch.zeros(steps, n, env.obs_dim, device=env.torch_device)
  xy_trace = torch.zeros(steps, n, 2, device=env.torch_device)
  success = torch.zeros(n, dtype=torch.bool, device=env.torch_device)
  metrics: dict[str, torch.Tensor] = {}
  bar = tqdm.tqdm(total=steps, desc=progress, unit="step", disable=progress is None, leave=False, dynamic_ncols=True)
  for t in range(steps):
    bar.update()
    env.step(skills.act(env.obs, world_skill, noise, gen))
    r = task.reward()
    returns += r * alive
    lengths += alive.long()
    success |= task.final_success & alive
    # After its first episode ends a world keeps stepping but its trace holds the final state; a
    # diverged world's final state is a placeholder (zeros), so it holds the one before.
    task.keep_metrics(metrics, alive)
    kept = alive & ~env.unstable
    obs_trace[t] = torch.where(kept[:, None], env.final_obs, obs_trace[t - 1] if t else env.final_obs)
    xy_trace[t] = torch.where(kept[:, None], env.final_com_xy, xy_trace[t - 1] if t else env.final_com_xy)
    alive &= ~env.done
    if not alive.any():
      obs_trace, xy_trace = obs_trace[: t + 1], xy_trace[: t + 1]
      break
  bar.close()
  return Rollout(world_skill, returns, success, obs_trace, xy_trace, lengths, metrics)


def make_env(
  skills: FrozenSkills,
  num_worlds: int,
  device: str,
  env_name: str | None = None,
  seed: int = 0,
  max_episode_steps: int | None = None,
  sized_by: str = "--worlds",
) -> BatchedEnv:
  """The bundle's env with `num_worlds` worlds (episodes of `max_episode_steps`, default the bundle's),
  once they and their rollout traces of an episode fit the device's free memory; a ValueError names
  `sized_by` (the flags that set them) if they do not."""
  kwargs = _env_kwargs(skills, env_name, max_episode_steps)
  _check_worlds_fit(kwargs, num_worlds, device, sized_by)
  return BatchedEnv(num_worlds=num_worlds, device=device, seed=seed, **kwargs)


def _check_worlds_fit(env_kwargs: dict, num_worlds: int, device: str, sized_by: str) -> None:
  # A one-world env gives the size of a world, before thousands are allocated or the
  # out-of-memory killer ends the run.
  probe = BatchedEnv(num_worlds=1, device=device, use_graph=False, **env_kwargs)
  per_world = world_bytes(probe) + 4 * env_kwargs["max_episode_steps"] * (
    probe.obs_dim + 2
  )  # its arrays, obs and x-y traces
  check_fits({f"{num_worlds:,} rollout worlds": (num_worlds * per_world, sized_by)}, device, free_bytes(device))


def _env_kwargs(skills: FrozenSkills, env_name: str | None, max_episode_steps: int | None) -> dict:
  kwargs = skills.env_kwargs()
  if env_name is not None:
    kwargs["name"] = env_name
  if max_episode_steps is not None:
    kwargs["max_episode_steps"] = max_episode_steps
  return kwargs
