"""Per-world skills on the device: resampled by a Warp kernel when an episode starts."""

from __future__ import annotations

import torch
import warp as wp

from diayn_warp.diayn import kernels
from diayn_warp.sim import BatchedEnv


class SkillSampler:
  """Holds z for every world of an env and the policy input concat(obs, one_hot(z))."""

  def __init__(self, env: BatchedEnv, num_skills: int, seed: int):
    if num_skills < 2:
      raise ValueError(f"skills must be >= 2 (got {num_skills})")
    self.env = env
    self.num_skills = num_skills
    n, device = env.num_worlds, env.wp_device
    self._skill = wp.zeros(n, dtype=wp.int32, device=device)
    self._rng = wp.zeros(n, dtype=wp.uint32, device=device)
    self._policy_obs = wp.zeros((n, env.obs_dim + num_skills), dtype=float, device=device)
    self._all = wp.full(n, True, dtype=wp.bool, device=device)
    self.skill = wp.to_torch(self._skill)
    self.rng_state = wp.to_torch(self._rng)
    self.policy_obs = wp.to_torch(self._policy_obs)
    # the env's first_world: the skill streams of its worlds' places in a run spread over processes
    first = env.config.first_world
    wp.launch(
      kernels.init_world_rng, n, inputs=[seed, kernels.SKILL_STREAM + first], outputs=[self._rng], device=device
    )
    self.resample(everywhere=True)

  def resample(self, everywhere: bool = False) -> None:
    """Draw new skills for worlds that just finished (all with everywhere) and rewrite the input."""
    env = self.env
    done = self._all if everywhere else env.done_flags
    env.run(lambda: self.launch_resample(done))

  def launch_resample(self, done: wp.array | None = None) -> None:
    """Issue the resampling launches on the current stream (default mask: the env's done flags)."""
    env = self.env
    done = env.done_flags if done is None else done
    wp.launch(kernels.resample_skills, env.num_worlds, inputs=[self.num_skills, done], outputs=[self._rng, self._skill])
    self.write_policy_input()

  def write_policy_input(self) -> None:
    env = self.env
    wp.launch(
      kernels.write_policy_input,
      (env.num_worlds, env.obs_dim + self.num_skills),
      inputs=[env.obs_dim, env.obs_array, self._skill],
      outputs=[self._policy_obs],
    )

  def set_skills(self, skills: torch.Tensor) -> None:
    """Fix each world's skill (evaluation, rendering) and rewrite the policy input."""
    self.skill.copy_(skills.to(self.skill))
    self.rewrite_policy_input()

  def rewrite_policy_input(self) -> None:
    """Rewrite the policy input from the env's current observations, on the env's device and stream."""
    self.env.run(self.write_policy_input)


def policy_input(obs: torch.Tensor, skill: torch.Tensor, num_skills: int) -> torch.Tensor:
  """The same concat(obs, one_hot(z)) in torch, for replayed batches."""
  return torch.cat([obs, torch.nn.functional.one_hot(skill.long(), num_skills).to(obs.dtype)], dim=-1)
