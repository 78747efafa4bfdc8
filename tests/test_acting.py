"""The collection's action draw (a Warp kernel after the actor's heads) against the actor's distribution."""

import math

import pytest
import torch

from diayn_warp.diayn.acting import ActionSampler
from diayn_warp.diayn.networks import Actor


def _actor() -> Actor:
  """3 action dims with asymmetric bounds; log-std heads fixed per dim (std 0.07, 0.5, 1.2) and
  small means, so the draws stay off tanh's flat ends and atanh recovers them well."""
  actor = Actor(5, 3, (16,), [-2.0, -1.0, 0.0], [2.0, 1.0, 0.5])
  with torch.no_grad():
    actor.mean.weight.mul_(0.3)
    actor.log_std.weight.zero_()
    actor.log_std.bias.copy_(torch.atanh((torch.log(torch.tensor([0.07, 0.5, 1.2])) + 1.5) / 3.5))
  return actor


def test_drawn_actions_follow_the_actors_squashed_gaussian():
  actor, n = _actor(), 20_000
  x = torch.randn(n, 5, generator=torch.Generator().manual_seed(0))
  sampler = ActionSampler(actor, n, "cpu", seed=3)
  actions = torch.empty(n, 3)
  sampler.launch(x, actions)
  with torch.no_grad():
    mean, log_std = actor.distribution_params(x)
  assert torch.allclose(log_std[0], torch.log(torch.tensor([0.07, 0.5, 1.2])), atol=1e-5)
  low, high = torch.tensor([-2.0, -1.0, 0.0]), torch.tensor([2.0, 1.0, 0.5])
  assert bool(((actions > low) & (actions < high)).all())
  # The noise behind each action: standard normal, independent across dims and worlds.
  u = torch.atanh(((actions - actor.action_bias) / actor.action_scale).double().clamp(-1 + 1e-7, 1 - 1e-7))
  eps = (u - mean.double()) / log_std.double().exp()
  assert eps.mean(0).abs().max() < 0.03 and (eps.std(0) - 1).abs().max() < 0.03  # 3 sigma: 0.021 and 0.015
  assert abs((eps.abs() < 1).double().mean().item() - 0.6827) < 0.01
  corr = torch.corrcoef(eps.T)
  assert (corr - torch.eye(3, dtype=corr.dtype)).abs().max() < 0.03


def test_draws_go_on_from_the_streams_state_and_repeat_from_the_same_seed():
  actor, n = _actor(), 64
  x = torch.randn(n, 5, generator=torch.Generator().manual_seed(1))
  first, second, again = torch.empty(n, 3), torch.empty(n, 3), torch.empty(n, 3)
  sampler = ActionSampler(actor, n, "cpu", seed=3)
  start = sampler.rng_state.clone()
  sampler.launch(x, first)
  sampler.launch(x, second)
  assert not torch.equal(sampler.rng_state, start)
  assert (first - second).abs().min() > 0  # new noise on every launch, for every action
  ActionSampler(actor, n, "cpu", seed=3).launch(x, again)
  assert torch.equal(again, first)
  other = torch.empty(n, 3)
  ActionSampler(actor, n, "cpu", seed=4).launch(x, other)
  assert not torch.equal(other, first)
  # A sampler of the last 16 worlds, at first_world 48 (one process of a distributed run), draws their noise.
  tail = torch.empty(16, 3)
  ActionSampler(actor, 16, "cpu", seed=3, first_world=48).launch(x[48:], tail)
  assert torch.equal(tail, first[48:])
  with pytest.raises(ValueError, match=r"^actions of shape \(64, 2\): expected \[64, 3\] \(worlds, action dims\)$"):
    sampler.launch(x, torch.empty(n, 2))


def test_a_log_std_at_its_floor_leaves_the_deterministic_action():
  """The kernel's log-std squash is the actor's: a head far below its range gives std e^-5."""
  actor, n = _actor(), 256
  with torch.no_grad():
    actor.log_std.bias.fill_(-30.0)
  x = torch.randn(n, 5, generator=torch.Generator().manual_seed(2))
  actions = torch.empty(n, 3)
  ActionSampler(actor, n, "cpu", seed=0).launch(x, actions)
  with torch.no_grad():
    deterministic = actor.deterministic(x)
  gap = (actions - deterministic).abs() / actor.action_scale
  assert gap.max() < 5 * math.exp(-5.0) and gap.max() > 0
