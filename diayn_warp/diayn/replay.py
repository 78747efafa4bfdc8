"""Replay buffer on the training device: fixed-size torch tensors written as a ring."""

from __future__ import annotations

import torch


class ReplayBuffer:
  """Rows of (obs, next_obs, feat, next_feat, skill, action, terminated, truncated, valid[, reward])."""

  def __init__(self, capacity: int, obs_dim: int, feat_dim: int, act_dim: int, device, store_reward: bool = False):
    if capacity < 1:
      raise ValueError(f"replay capacity must be >= 1 (got {capacity})")
    self.capacity = capacity
    self.device = torch.device(device)
    f32 = dict(dtype=torch.float32, device=self.device)
    self.storage: dict[str, torch.Tensor] = {
      "obs": torch.zeros(capacity, obs_dim, **f32),
      "next_obs": torch.zeros(capacity, obs_dim, **f32),
      "feat": torch.zeros(capacity, feat_dim, **f32),
      "next_feat": torch.zeros(capacity, feat_dim, **f32),
      "action": torch.zeros(capacity, act_dim, **f32),
      "skill": torch.zeros(capacity, dtype=torch.int64, device=self.device),
      "terminated": torch.zeros(capacity, **f32),
      "truncated": torch.zeros(capacity, **f32),
      "valid": torch.zeros(capacity, **f32),
    }
    if store_reward:
      self.storage["reward"] = torch.zeros(capacity, **f32)
    self.ptr = 0
    self.size = 0

  def add(self, **rows: torch.Tensor) -> None:
    """Append a batch of rows (all keys of the storage, same leading size)."""
    n = next(iter(rows.values())).shape[0]
    if n > self.capacity:
      raise ValueError(f"a batch of {n} rows does not fit a replay buffer of {self.capacity}")
    idx = (torch.arange(n, device=self.device) + self.ptr) % self.capacity
    for key, buf in self.storage.items():
      buf.index_copy_(0, idx, rows[key].to(buf.dtype).reshape(n, *buf.shape[1:]))
    self.ptr = (self.ptr + n) % self.capacity
    self.size = min(self.size + n, self.capacity)

  def sample(self, batch_size: int, generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
    idx = torch.randint(0, self.size, (batch_size,), device=self.device, generator=generator)
    return {key: buf[idx] for key, buf in self.storage.items()}

  def state_dict(self) -> dict:
    return {"ptr": self.ptr, "size": self.size, **{k: v[: self.size].clone() for k, v in self.storage.items()}}

  def load_state_dict(self, state: dict) -> None:
    self.ptr, self.size = int(state["ptr"]), int(state["size"])
    for key, buf in self.storage.items():
      buf[: self.size].copy_(state[key].to(buf.device))
