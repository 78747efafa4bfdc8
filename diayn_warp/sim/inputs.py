"""Checks of what callers hand a BatchedEnv (seeds, actions), done on the host before any launch."""

from __future__ import annotations

import numpy as np
import torch

SEED_LIMIT = 2**32  # the noise streams take 32-bit seeds; a larger one would wrap onto a smaller one


def is_integer(value) -> bool:
  """A Python or numpy integer, not a bool."""
  return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def check_seed(seed) -> int:
  """A seed as the kernels take it: a Python or numpy integer in [0, 2**32)."""
  if not is_integer(seed):
    raise TypeError(f"seed must be an integer in [0, 2**32) (got {type(seed).__name__} {seed!r})")
  if not 0 <= seed < SEED_LIMIT:
    raise ValueError(f"seed must lie in [0, 2**32) (got {seed})")  # larger ones would wrap onto smaller ones
  return int(seed)


def offset_seed(seed: int, offset: int) -> int:
  """A second stream's seed derived from a run's (an evaluation's): wraps within [0, 2**32)."""
  return (seed + offset) % SEED_LIMIT


def as_actions(action, num_worlds: int, act_dim: int) -> torch.Tensor:
  """`action` as a float32 tensor of exactly [num_worlds, act_dim], detached: no broadcasting of a
  single action over every world, nor one value over every actuator."""
  action = torch.as_tensor(action, dtype=torch.float32).detach()
  if tuple(action.shape) != (num_worlds, act_dim):
    raise ValueError(f"action must have shape ({num_worlds}, {act_dim}), one row per world (got {tuple(action.shape)})")
  return action
