"""Networks: MLP trunks, the tanh-Gaussian skill-conditioned actor, twin Q critics, discriminator."""

from __future__ import annotations

import math

import torch
from torch import nn


def trunk(in_dim: int, hidden: tuple[int, ...]) -> nn.Sequential:
  """Linear + ReLU layers of the given widths."""
  layers: list[nn.Module] = []
  for width in hidden:
    layers += [nn.Linear(in_dim, width), nn.ReLU()]
    in_dim = width
  return nn.Sequential(*layers)


def mlp(in_dim: int, hidden: tuple[int, ...], out_dim: int) -> nn.Sequential:
  return nn.Sequential(*trunk(in_dim, hidden), nn.Linear(hidden[-1] if hidden else in_dim, out_dim))


class Actor(nn.Module):
  """pi(a | s, z): tanh-squashed Gaussian, scaled to the action bounds."""

  def __init__(self, in_dim: int, act_dim: int, hidden, action_low, action_high, log_std_range=(-5.0, 2.0)):
    super().__init__()
    self.trunk = trunk(in_dim, hidden)
    self.mean = nn.Linear(hidden[-1], act_dim)
    self.log_std = nn.Linear(hidden[-1], act_dim)
    low, high = torch.as_tensor(action_low, dtype=torch.float32), torch.as_tensor(action_high, dtype=torch.float32)
    self.register_buffer("action_scale", (high - low) / 2)
    self.register_buffer("action_bias", (high + low) / 2)
    self.log_std_min, self.log_std_max = log_std_range

  def squash_log_std(self, raw: torch.Tensor) -> torch.Tensor:
    """Smoothly squash the log-std head into its range (keeps gradients alive at the bounds)."""
    return self.log_std_min + 0.5 * (self.log_std_max - self.log_std_min) * (torch.tanh(raw) + 1)

  def heads(self, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    return self.mean(h), self.squash_log_std(self.log_std(h))

  def distribution_params(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    return self.heads(self.trunk(x))

  def sample(self, x: torch.Tensor, noise: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Reparameterised action and its log-probability (from the pre-tanh sample).

    `noise` (standard normal, [batch, act_dim]) replaces the fresh draw, for reproducible checks.
    The density is computed in float32 even when the trunk ran in bfloat16.
    """
    mean, log_std = (t.float() for t in self.distribution_params(x))
    std = log_std.exp()
    u = mean + std * (torch.randn_like(mean) if noise is None else noise)
    # log N(u; mean, std) minus the log-det of a = scale * tanh(u) + bias
    log_prob = (-0.5 * ((u - mean) / std) ** 2 - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
    log_prob = log_prob - (2 * (math.log(2) - u - nn.functional.softplus(-2 * u))).sum(-1)
    log_prob = log_prob - torch.log(self.action_scale).sum()
    return torch.tanh(u) * self.action_scale + self.action_bias, log_prob

  def deterministic(self, x: torch.Tensor) -> torch.Tensor:
    mean, _ = self.distribution_params(x)
    return torch.tanh(mean.float()) * self.action_scale + self.action_bias

  def forward(self, x: torch.Tensor) -> torch.Tensor:
    return self.deterministic(x)


class TwinQ(nn.Module):
  """Two independent Q(s, z, a) heads; the minimum fights overestimation."""

  def __init__(self, in_dim: int, act_dim: int, hidden):
    super().__init__()
    self.q1 = mlp(in_dim + act_dim, hidden, 1)
    self.q2 = mlp(in_dim + act_dim, hidden, 1)

  def forward(self, x: torch.Tensor, a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    xa = torch.cat([x, a.to(x.dtype)], dim=-1)
    return self.q1(xa).squeeze(-1).float(), self.q2(xa).squeeze(-1).float()


class Discriminator(nn.Module):
  """q(z | features): logits over the K skills."""

  def __init__(self, feat_dim: int, num_skills: int, hidden):
    super().__init__()
    self.net = mlp(feat_dim, hidden, num_skills)

  def forward(self, features: torch.Tensor) -> torch.Tensor:
    return self.net(features)
