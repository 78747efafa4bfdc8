"""Skill evaluation on fresh rollouts: every skill, deterministic actions, its own worlds.

Measured over every state a world visits in its first episode (the rollout stops once every world's
has ended: a world that falls and resets would mix a new start into its skill's states), scored as
in training: s' (the state after each step)
for a discriminator on next_state, s (the state before it) for one on state:
accuracy (raw and normalized), the I(S;Z) lower bound E[log q(z|s) - log p(z)], per-skill
accuracy, the effective number of skills exp(H(argmax_z q)) (how evenly the discriminator's
guesses spread over the skills: K when even, right or wrong; accuracy tells which), x-y coverage
(1 m cells), and per skill mean x-velocity, end position, end distance from the start and first
episode length, with what shows movement (movement_metrics). A diverged world's step (its features
zeros, its x-y a placeholder) counts in none of them.
"""

from __future__ import annotations

import math

import torch

from diayn_warp.diayn.agent import DIAYNAgent
from diayn_warp.diayn.skills import SkillSampler
from diayn_warp.sim import BatchedEnv
from diayn_warp.sim.types import MovingMeasure, MovingRule


def done_check_interval(env: BatchedEnv) -> int:
  """Evaluation steps between reads of "has every world finished its first episode": on CUDA the
  read is a host sync that would drain the GPU's queue each step, so every 64th."""
  return 64 if env.is_cuda else 1


FAR_DISTANCE = 5.0  # m: issue 41's ant target counts the skills that end this far from the start
OCTANTS = ("E", "NE", "N", "NW", "W", "SW", "S", "SE")  # 45-degree sectors centred on the compass points


def octant(displacement: torch.Tensor) -> torch.Tensor:
  """The compass octant (index into OCTANTS) of each x-y displacement [n, 2]. Sectors are centred
  on the compass points, so a skill running along an axis stays in one whatever its sway."""
  angle = torch.atan2(displacement[:, 1], displacement[:, 0])
  return torch.floor(angle / (math.pi / 4) + 0.5).long() % 8


def skill_means(x: torch.Tensor, world_skill: torch.Tensor, k: int) -> torch.Tensor:
  """The mean of x [n, ...] over each skill's worlds: [k, ...]."""
  sums = torch.zeros((k, *x.shape[1:]), dtype=x.dtype, device=x.device).index_add_(0, world_skill, x)
  return sums / torch.bincount(world_skill, minlength=k).view(-1, *[1] * (x.dim() - 1))


def movement_metrics(
  start: torch.Tensor,
  end: torch.Tensor,
  x_velocity: torch.Tensor,
  world_skill: torch.Tensor,
  k: int,
  moving: MovingRule,
) -> dict:
  """Per skill its mean x-velocity and end distance (the norm of its rollouts' mean end - start
  displacement, the end of eval/per_skill_end_xy), and over the skills: how many move by the env's
  rule, the x-velocity span, how many end >= FAR_DISTANCE from the start and in how many octants
  those ends lie. start, end [n, 2] and x_velocity [n] (each rollout's mean) are per world."""
  velocity = skill_means(x_velocity, world_skill, k)
  displacement = skill_means(end - start, world_skill, k)
  distance = displacement.norm(dim=1)
  measure = velocity.abs() if moving.measure is MovingMeasure.X_VELOCITY else distance
  far = distance >= FAR_DISTANCE
  return {
    "eval/moving_skills": int((measure >= moving.threshold).sum()),
    "eval/x_velocity_min": float(velocity.min()),
    "eval/x_velocity_max": float(velocity.max()),
    "eval/far_skills": int(far.sum()),
    "eval/far_skill_octants": int(torch.unique(octant(displacement[far])).numel()),
    "eval/per_skill_x_velocity": velocity.tolist(),
    "eval/per_skill_end_distance": distance.tolist(),
  }


class Evaluator:
  """Fresh deterministic rollouts of every skill on an env of its own; `episode` holds the settings
  that shape its episodes (TrainConfig.episode_options(): the training env's)."""

  def __init__(
    self,
    env_name: str,
    agent: DIAYNAgent,
    episodes_per_skill: int,
    steps: int,
    device: str,
    seed: int,
    episode: dict,
    use_graph: bool = True,
  ):
    self.agent = agent
    self.num_skills = agent.num_skills
    self.steps = steps
    self.seed = seed
    n = self.num_skills * episodes_per_skill
    self.env = BatchedEnv(
      name=env_name,
      num_worlds=n,
      device=device,
      seed=seed,
      use_graph=use_graph,
      **episode,
    )
    self.moving = self.env.spec.moving
    self.skills = SkillSampler(self.env, self.num_skills, seed)
    self.world_skill = torch.arange(n, device=self.env.torch_device) % self.num_skills

  @torch.no_grad()
  def run(self) -> dict:
    env, agent, k = self.env, self.agent, self.num_skills
    env.reset(seed=self.seed)  # same starts every time: evaluations are comparable
    self.skills.set_skills(self.world_skill)
    z = self.world_skill
    correct = torch.zeros(env.num_worlds, device=env.torch_device)
    log_q = torch.zeros(env.num_worlds, device=env.torch_device)
    predicted = torch.zeros(k, device=env.torch_device)
    x_velocity = torch.zeros(env.num_worlds, device=env.torch_device)
    trace = torch.zeros(self.steps, env.num_worlds, 2, device=env.torch_device)
    kept = torch.zeros(self.steps, env.num_worlds, dtype=torch.bool, device=env.torch_device)
    count = torch.zeros(env.num_worlds, device=env.torch_device)
    start = env.com_xy.clone()
    end = start.clone()  # a world that diverges at once ends where it started
    on_state = agent.disc_cfg.on == "state"
    in_first_episode = torch.ones(env.num_worlds, dtype=torch.bool, device=env.torch_device)
    check_every = done_check_interval(env)
    for t in range(self.steps):
      if on_state:
        feats = agent.features.extract(env.obs, env.com_xy).clone()  # s, before the step overwrites it
      env.step(agent.act(self.skills.policy_obs, deterministic=True))
      if not on_state:
        feats = agent.features.extract(env.final_obs, env.final_com_xy)
      logp = torch.log_softmax(agent.discriminator(feats), dim=-1)
      guess = logp.argmax(-1)
      # A diverged world's step is no state: zeroed features, placeholder x-y (0, 0).
      valid = in_first_episode & ~env.unstable
      v = valid.float()
      count += v
      correct += (guess == z).float() * v
      log_q += logp.gather(1, z[:, None]).squeeze(1) * v
      predicted += torch.bincount(guess, weights=v, minlength=k)
      x_velocity += env.xy_velocity[:, 0] * v
      trace[t], kept[t] = env.final_com_xy, valid
      end = torch.where(valid[:, None], env.final_com_xy, end)
      in_first_episode &= ~env.done
      # Steps after every world's first episode count for nothing: a later check gives the same figures.
      if t % check_every == check_every - 1 and not bool(in_first_episode.any()):
        break
      self.skills.rewrite_policy_input()
    per_world_acc = correct / count.clamp_min(1)
    accuracy = float(per_world_acc.mean())
    marginal = predicted / predicted.sum()
    entropy = float(-(marginal * marginal.clamp_min(1e-12).log()).sum())
    mi = float((log_q / count.clamp_min(1)).mean()) + math.log(k)
    cells = torch.unique(torch.floor(trace[kept]), dim=0).shape[0]
    return {
      "eval/accuracy": accuracy,
      "eval/accuracy_normalized": (accuracy - 1 / k) / (1 - 1 / k),
      "eval/mi_bound_nats": mi,
      "eval/mi_bound_fraction": mi / math.log(k),
      "eval/effective_skills": math.exp(entropy),
      "eval/coverage_cells": int(cells),
      "eval/per_skill_accuracy": skill_means(per_world_acc, z, k).tolist(),
      "eval/per_skill_end_xy": skill_means(end, z, k).tolist(),
      # Steps of each skill's first episode: a skill that ends its episode early (an ant that jumps
      # out of its healthy range) is told apart by few states and goes nowhere.
      "eval/per_skill_episode_steps": skill_means(count, z, k).tolist(),
      **movement_metrics(start, end, x_velocity / count.clamp_min(1), z, k, self.moving),
    }
