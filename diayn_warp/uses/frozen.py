"""Frozen skills on the training device: the bundle's actor and discriminator as torch modules.

Rollouts of thousands of worlds want the policy on the GPU beside the physics, so uses of a
bundle rebuild its networks from weights.safetensors (checked against the manifest's sha256, and
by SkillLibrary.load against the ONNX models: the same networks, finite) instead of going through
onnxruntime.
"""

from __future__ import annotations

import dataclasses
import pathlib

import torch

from diayn_warp.bundle.load import load_agent_weights, load_prefixed, load_weights, training_config
from diayn_warp.diayn.networks import Actor, Discriminator
from skill_library import SkillLibrary

__all__ = ["FrozenSkills", "load_agent_weights", "load_prefixed", "training_config"]


@dataclasses.dataclass
class FrozenSkills:
  library: SkillLibrary
  actor: Actor
  discriminator: Discriminator
  device: torch.device

  @classmethod
  def load(cls, path: str | pathlib.Path, device: str | torch.device) -> FrozenSkills:
    lib = SkillLibrary.load(path)
    cfg = training_config(lib)
    in_dim = lib.obs_dim + lib.num_skills
    actor = Actor(
      in_dim, lib.act_dim, cfg.sac.hidden, lib.action_low, lib.action_high, (cfg.sac.log_std_min, cfg.sac.log_std_max)
    )
    discriminator = Discriminator(lib.feat_dim, lib.num_skills, cfg.disc.hidden, cfg.disc.normalize)
    weights = load_weights(lib)
    load_prefixed(actor, weights, "actor")
    load_prefixed(discriminator, weights, "discriminator")
    device = torch.device(device)
    return cls(
      lib, actor.to(device).eval().requires_grad_(False), discriminator.to(device).eval().requires_grad_(False), device
    )

  @property
  def num_skills(self) -> int:
    return self.library.num_skills

  @property
  def env_name(self) -> str:
    return self.library.manifest["env"]["name"]

  def policy_input(self, obs: torch.Tensor, skill: torch.Tensor) -> torch.Tensor:
    one_hot = torch.nn.functional.one_hot(skill.long(), self.num_skills).to(obs.dtype)
    return torch.cat([obs, one_hot], dim=-1)

  @torch.no_grad()
  def act(self, obs: torch.Tensor, skill: torch.Tensor, noise: float = 0.0, generator=None) -> torch.Tensor:
    """Deterministic skill action, plus optional Gaussian action noise (clipped to the bounds)."""
    action = self.actor.deterministic(self.policy_input(obs, skill))
    if noise > 0:
      action = action + noise * torch.randn(action.shape, device=action.device, generator=generator)
      action = torch.max(
        torch.min(action, self.actor.action_bias + self.actor.action_scale),
        self.actor.action_bias - self.actor.action_scale,
      )
    return action

  def env_kwargs(self) -> dict:
    env = self.library.manifest["env"]
    return {"name": env["name"], "max_episode_steps": env["max_episode_steps"], "include_xy": env["include_xy"]}
