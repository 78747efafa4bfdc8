"""Skill evaluation on fresh rollouts: every skill, deterministic actions, its own worlds.

Measured over every state a world visits in its first episode (the rollout stops once every world's
has ended: a world that falls and resets would mix a new start into its skill's states), scored as
in training: s' (the state after each step)
for a discriminator on next_state, s (the state before it) for one on state:
accuracy (raw and normalized), the I(S;Z) lower bound E[log q(z|s) - log p(z)], per-skill
accuracy, the effective number of skills exp(H(argmax_z q)) (how evenly the discriminator's
guesses spread over the skills: K when even, right or wrong; accuracy tells which), x-y coverage
(1 m cells), and per skill mean x-velocity and end position. A diverged world's step (its
features zeros, its x-y a placeholder) counts in none of them.
"""

from __future__ import annotations

import math

import torch

from diayn_warp.diayn.agent import DIAYNAgent
from diayn_warp.diayn.skills import SkillSampler
from diayn_warp.sim import BatchedEnv


class Evaluator:
  def __init__(self, env_name: str, agent: DIAYNAgent, episodes_per_skill: int, steps: int, device: str, seed: int,
               max_episode_steps: int, include_xy: bool | None, use_graph: bool = True):  # fmt: skip
    self.agent = agent
    self.num_skills = agent.num_skills
    self.steps = steps
    self.seed = seed
    n = self.num_skills * episodes_per_skill
    self.env = BatchedEnv(
      name=env_name, num_worlds=n, device=device, seed=seed, max_episode_steps=max_episode_steps, include_xy=include_xy,
      use_graph=use_graph,
    )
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
    end = env.com_xy.clone()  # a world that diverges at once ends where it started
    on_state = agent.disc_cfg.on == "state"
    in_first_episode = torch.ones(env.num_worlds, dtype=torch.bool, device=env.torch_device)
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
      if not bool(in_first_episode.any()):
        break
      self.skills.rewrite_policy_input()
    per_world_acc = correct / count.clamp_min(1)
    per_skill = lambda x: torch.zeros(k, device=x.device).index_add_(0, z, x) / torch.bincount(z, minlength=k)  # noqa: E731
    accuracy = float(per_world_acc.mean())
    marginal = predicted / predicted.sum()
    entropy = float(-(marginal * marginal.clamp_min(1e-12).log()).sum())
    mi = float((log_q / count.clamp_min(1)).mean()) + math.log(k)
    cells = torch.unique(torch.floor(trace[kept]), dim=0).shape[0]
    end_xy = torch.stack([per_skill(end[:, 0]), per_skill(end[:, 1])], dim=1)
    return {
      "eval/accuracy": accuracy,
      "eval/accuracy_normalized": (accuracy - 1 / k) / (1 - 1 / k),
      "eval/mi_bound_nats": mi,
      "eval/mi_bound_fraction": mi / math.log(k),
      "eval/effective_skills": math.exp(entropy),
      "eval/coverage_cells": int(cells),
      "eval/per_skill_accuracy": per_skill(per_world_acc).tolist(),
      "eval/per_skill_x_velocity": per_skill(x_velocity / count.clamp_min(1)).tolist(),
      "eval/per_skill_end_xy": end_xy.tolist(),
    }
