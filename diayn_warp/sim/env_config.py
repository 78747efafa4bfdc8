"""EnvConfig: how to build a batched env, checked before any device memory is allocated."""

from __future__ import annotations

import dataclasses

from diayn_warp.sim.inputs import check_seed, is_integer
from diayn_warp.sim.registry import get_spec


@dataclasses.dataclass
class EnvConfig:
  """How to build a batched env."""

  name: str = "point_nav"
  """Registered env name (see `diayn_warp.sim.env_names()`)."""
  num_worlds: int = 16
  """Number of parallel worlds."""
  device: str | None = None
  """'cuda', 'cuda:N' or 'cpu'; default: cuda when available, else cpu."""
  seed: int = 0
  """Seed of the per-world reset-noise streams."""
  first_world: int = 0
  """Index of the first of these worlds among the worlds of several envs, one per training process: world i draws the reset noise of world first_world + i, so no two processes repeat each other."""
  max_episode_steps: int | None = None
  """Time limit in env steps; default: the env's (1000 for the Gymnasium envs, as in v5)."""
  include_xy: bool | None = None
  """Keep the x (and y) position in the observation; default: the env's (off, as in v5)."""
  terminate_when_unhealthy: bool | None = None
  """End a world's episode when it leaves the env's healthy range (Gymnasium v5's rule); default: the env's (on for hopper, walker2d, ant and humanoid). Off, an unhealthy world runs on to the time limit, without the healthy reward."""
  nconmax: int | None = None
  """Contacts allocated per world; default: the env's."""
  njmax: int | None = None
  """Constraint rows allocated per world; default: the env's."""
  cone: str | None = None
  """Friction cone override, 'pyramidal' or 'elliptic'; default: the MJCF's (Gymnasium: pyramidal)."""
  use_graph: bool | None = None
  """Capture the env step once and replay it (CUDA graph on GPU, Warp's graph replay on CPU); default: on."""
  overflow_check_interval: int = 200
  """Steps between host reads of the overflow counters (each read is a device sync)."""

  def validate(self) -> None:
    get_spec(self.name)  # raises UnknownEnvError with the list of names
    check_seed(self.seed)
    if not is_integer(self.num_worlds):
      raise TypeError(f"num_worlds must be an integer (got {type(self.num_worlds).__name__} {self.num_worlds!r})")
    if self.num_worlds < 1:
      raise ValueError(f"num_worlds must be >= 1 (got {self.num_worlds})")
    if not is_integer(self.first_world) or not 0 <= self.first_world <= 2**31 - 1 - self.num_worlds:
      raise ValueError(
        f"first_world must be an integer in [0, 2**31 - num_worlds) (got {self.first_world!r})"
      )  # int32 offsets
    if self.max_episode_steps is not None and self.max_episode_steps < 1:
      raise ValueError(f"max_episode_steps must be >= 1 (got {self.max_episode_steps})")
    for field in ("nconmax", "njmax"):
      value = getattr(self, field)
      if value is not None and value < 1:
        raise ValueError(f"{field} must be >= 1 (got {value})")
    if self.cone not in (None, "pyramidal", "elliptic"):
      raise ValueError(f"cone must be 'pyramidal' or 'elliptic' (got {self.cone!r})")
    if self.overflow_check_interval < 1:
      raise ValueError(f"overflow_check_interval must be >= 1 (got {self.overflow_check_interval})")
