"""What the discriminator sees: the full observation, the x-y centre of mass, or chosen obs entries."""

from __future__ import annotations

import dataclasses

import torch

from diayn_warp.diayn.config import DiscriminatorConfig


@dataclasses.dataclass(frozen=True)
class FeatureSpec:
  """A resolved discriminator input: how to cut features out of (obs, com_xy)."""

  kind: str  # "obs" | "xy" | "indices"
  dim: int
  indices: tuple[int, ...] = ()
  names: tuple[str, ...] = ()
  # Index tensors per device: indexing with a Python list copies it host -> device on every call,
  # a sync that a CUDA graph capture refuses.
  _device_indices: dict = dataclasses.field(default_factory=dict, init=False, repr=False, compare=False)

  @classmethod
  def resolve(cls, config: DiscriminatorConfig, obs_names: list[str]) -> FeatureSpec:
    config.validate(len(obs_names))
    if config.input == "xy":
      return cls("xy", 2, names=("com_x", "com_y"))
    if config.input == "indices":
      idx = tuple(int(i) for i in config.indices)
      return cls("indices", len(idx), idx, tuple(obs_names[i] for i in idx))
    return cls("obs", len(obs_names), tuple(range(len(obs_names))), tuple(obs_names))

  def extract(self, obs: torch.Tensor, com_xy: torch.Tensor) -> torch.Tensor:
    if self.kind == "xy":
      return com_xy
    if self.kind == "indices":
      idx = self._device_indices.get(obs.device)
      if idx is None:
        idx = self._device_indices[obs.device] = torch.tensor(self.indices, dtype=torch.long, device=obs.device)
      return obs.index_select(1, idx)
    return obs

  def to_json(self) -> dict:
    return {"kind": self.kind, "dim": self.dim, "indices": list(self.indices), "names": list(self.names)}
