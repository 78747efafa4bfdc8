"""The math of one DIAYN update, as plain functions: SAC on the DIAYN reward, and the discriminator.

    x  = [s,  one_hot(z)]                          the skill-conditioned policy input (and x' for s')
    r  = log q(z | f(s')) - log p(z)               the DIAYN reward, from the discriminator before its step
    y  = r + gamma (1 - terminated) (min Q'(x', a') - alpha log pi(a' | x')),   a' ~ pi(. | x')
    L_critic = mean (Q1(x, a) - y)^2 + (Q2(x, a) - y)^2
    L_actor  = mean alpha log pi(a~ | x) - min Q(x, a~),                         a~ ~ pi(. | x)
    L_alpha  = -log alpha * mean (log pi(a~ | x) + target entropy)
    L_disc   = mean cross_entropy(q(. | f(s')), z)

With n-step returns (sac.n_step = n > 1) the target follows the row's world for up to n steps:

    y  = sum_{k<m} gamma^k r_k + gamma^m (1 - terminated_{m-1}) V(x'_{m-1})

with r_k the reward of its k-th later row (the same discriminator, the same skill) and m <= n the
rows up to its episode's end (the first terminated or truncated row) and before an invalid row.
Only the critic's target changes: every loss stays on the sampled rows.

Terminations cut the bootstrap; truncations (time limits) do not. Every mean is over the batch's
valid rows (a diverged world's transition has weight 0). Autocast, streams, optimizer steps and
graph capture are the scheduler's business (diayn/update.py), not these functions'.
"""

from __future__ import annotations

import torch
import warp as wp
from torch import nn

from diayn_warp.diayn import kernels
from diayn_warp.sim.streams import launch_stream, warp_device

_SUM_ROWS = 128  # rows per partial sum of a compiled batch sum


def mean_weights(valid: torch.Tensor) -> torch.Tensor:
  """valid / number of valid rows: each masked mean is then one product and one sum."""
  valid = valid.float()
  return valid / batch_sum(valid).clamp_min(1.0)


def batch_sum(x: torch.Tensor) -> torch.Tensor:
  # Inductor runs a sum of <= 8192 elements in a single Triton program, one SM at work (132 and
  # 64 us for the critic's and actor's losses at batch 8192 on an H100); 128-row partial sums
  # first spread it over the GPU.
  if torch.compiler.is_compiling() and x.numel() > _SUM_ROWS and x.numel() % _SUM_ROWS == 0:
    return x.reshape(-1, _SUM_ROWS).sum(1).sum()
  return x.sum()


def weighted_mean(x: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
  """The masked mean of x, with weights from `mean_weights`."""
  return batch_sum(x * weights)


def diayn_reward(
  logits: torch.Tensor, skill: torch.Tensor, log_p_z: float, out: torch.Tensor | None = None
) -> torch.Tensor:
  """r = log_softmax(logits)[z] - log p(z), computed by our Warp kernel on the tensors' device and
  current stream (into `out`, float32 [batch], when given)."""
  logits = logits.detach().float().contiguous()
  skill = skill.detach().long().contiguous()
  if out is None:
    out = torch.empty(logits.shape[0], dtype=torch.float32, device=logits.device)
  wp.launch(
    kernels.diayn_reward,
    logits.shape[0],
    inputs=[logits.shape[1], float(log_p_z), wp.from_torch(logits), wp.from_torch(skill, dtype=wp.int64)],
    outputs=[wp.from_torch(out)],
    device=warp_device(logits.device),
    stream=launch_stream(logits.device),
  )
  return out


def discriminator_loss(discriminator: nn.Module, features: torch.Tensor, skill: torch.Tensor, weights: torch.Tensor):
  """(cross-entropy of q(z | features), accuracy of its argmax, the logits detached: the reward's input)."""
  logits = discriminator(features).float()
  loss = weighted_mean(nn.functional.cross_entropy(logits, skill, reduction="none"), weights)
  with torch.no_grad():
    accuracy = weighted_mean((logits.argmax(-1) == skill).float(), weights)
  return loss, accuracy, logits.detach()


@torch.no_grad()
def soft_bootstrap(
  actor,
  critic_target,
  x_next: torch.Tensor,
  terminated: torch.Tensor,
  alpha: torch.Tensor,
  gamma: float | torch.Tensor,
  noise: torch.Tensor,
) -> torch.Tensor:
  """gamma * (1 - terminated) * V(s', z), V the soft value of the target critic under the policy
  (gamma: one per row for n-step targets, gamma^m)."""
  next_action, next_logp = actor.sample(x_next, noise)
  q1, q2 = critic_target(x_next, next_action)
  return gamma * (1.0 - terminated) * (torch.min(q1, q2) - alpha * next_logp)


def nstep_chain(
  next_obs: torch.Tensor,
  terminated: torch.Tensor,
  truncated: torch.Tensor,
  later_next_obs: torch.Tensor,
  later_terminated: torch.Tensor,
  later_truncated: torch.Tensor,
  later_valid: torch.Tensor,
  gamma: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
  """Where each row's n-step target bootstraps, from its columns and its n - 1 successors' ([n - 1,
  batch, ...]): (in_chain [n - 1, batch] bool, the next obs and terminated flag of the chain's last
  row, gamma^m for a chain of m rows). A later row is in the chain when every row before it is
  neither terminated nor truncated (the next row is another episode's, of another skill maybe)
  and it is valid (not a diverged world's)."""
  in_chain, open_ = [], (terminated == 0) & (truncated == 0)
  last_next_obs, last_terminated = next_obs, terminated
  discount = torch.full_like(terminated, gamma)
  for k in range(later_valid.shape[0]):  # later row k is the chain's row k + 1
    joins = open_ & (later_valid[k] != 0)
    in_chain.append(joins)
    last_next_obs = torch.where(joins[:, None], later_next_obs[k], last_next_obs)
    last_terminated = torch.where(joins, later_terminated[k], last_terminated)
    discount = torch.where(joins, gamma ** (k + 2), discount)
    open_ = joins & (later_terminated[k] == 0) & (later_truncated[k] == 0)
  return torch.stack(in_chain), last_next_obs, last_terminated, discount


def later_return(later_reward: torch.Tensor, in_chain: torch.Tensor, gamma: float) -> torch.Tensor:
  """sum_{1 <= k < m} gamma^k r_k: the discounted rewards of the chain's later rows (rows past its
  end add nothing, whatever their reward)."""
  total = torch.zeros_like(later_reward[0])
  for k in range(later_reward.shape[0]):
    total = total + gamma ** (k + 1) * torch.where(in_chain[k], later_reward[k], 0.0)
  return total


def critic_loss(
  q1: torch.Tensor,
  q2: torch.Tensor,
  bootstrap: torch.Tensor,
  reward: torch.Tensor,
  weights: torch.Tensor,
  later: torch.Tensor | None = None,
):
  """(the twin critics' squared TD error against reward (+ the n-step `later` return) + bootstrap,
  mean Q1, mean reward)."""
  target = reward + bootstrap if later is None else reward + later + bootstrap
  loss = weighted_mean((q1 - target) ** 2 + (q2 - target) ** 2, weights)
  return loss, weighted_mean(q1.detach(), weights), weighted_mean(reward.detach(), weights)


def actor_loss(
  actor,
  critic,
  x: torch.Tensor,
  weights: torch.Tensor,
  log_alpha: torch.Tensor,
  target_entropy: float,
  noise: torch.Tensor,
):
  """(the actor's loss, the policy's entropy, alpha's loss, alpha's gradient in log alpha).

  log_alpha is detached here; alpha's gradient is returned rather than back-propagated, so its
  step needs no backward pass of its own. Gradients reach the critic's weights unless the caller
  freezes them (the scheduler does: the actor's loss must not train the critic)."""
  new_action, logp = actor.sample(x, noise)
  q1, q2 = critic(x, new_action)
  loss = weighted_mean(log_alpha.exp() * logp - torch.min(q1, q2), weights)
  logp = logp.detach()
  alpha_grad = -weighted_mean(logp + target_entropy, weights)
  return loss, -weighted_mean(logp, weights), log_alpha * alpha_grad, alpha_grad
