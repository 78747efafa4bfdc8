"""Loading bundles and checkpoints back on the torch side: the training config a bundle records,
its weights into torch modules, and an agent from a checkpoint's state."""

from __future__ import annotations

import numpy as np
import torch
from safetensors.torch import load_file

from diayn_warp.checks import one_line
from diayn_warp.diayn.agent import DIAYNAgent
from diayn_warp.diayn.features import FeatureSpec
from diayn_warp.train.config import TrainConfig
from skill_library import SkillLibrary, schema


def training_config(lib: SkillLibrary) -> TrainConfig:
  """The training config a bundle records in its manifest."""
  return TrainConfig.from_json(
    lib.manifest["training"]["config"], source=f"{lib.source}: manifest.json training.config"
  )


def load_prefixed(module: torch.nn.Module, weights: dict[str, torch.Tensor], prefix: str) -> None:
  """Load the `prefix.*` tensors of a bundle's weights.safetensors into a module."""
  tensors = {k[len(prefix) + 1 :]: v for k, v in weights.items() if k.startswith(prefix + ".")}
  try:  # modules upgrade older layouts themselves (TwinQ: schema-1 critics)
    module.load_state_dict(tensors)
  except RuntimeError as exc:
    raise ValueError(
      f"weights.safetensors: the {prefix!r} tensors do not match this diayn-warp's network "
      f"({one_line(exc)}); re-export the bundle with this version"
    ) from None


def load_weights(lib: SkillLibrary, device: str | torch.device = "cpu") -> dict[str, torch.Tensor]:
  """A bundle's weights.safetensors as torch tensors on `device`."""
  return load_file(str(lib.path / schema.WEIGHTS), device=str(device))


def load_agent_weights(agent, lib: SkillLibrary, names: tuple[str, ...], device: str | torch.device = "cpu") -> None:
  """Load a bundle's weights into the named networks of a DIAYNAgent, and its temperature."""
  weights = load_weights(lib, device)
  for name in names:
    load_prefixed(getattr(agent, name), weights, name)
  if "log_alpha" in weights:  # the temperature the soft critics were learnt under, tuned or fixed
    with torch.no_grad():
      agent.log_alpha.copy_(weights["log_alpha"].reshape(()))


def agent_from_state(state: dict, config: TrainConfig, env_info: dict) -> DIAYNAgent:
  features = FeatureSpec.resolve(config.disc, env_info["obs_names"])
  agent = DIAYNAgent(
    len(env_info["obs_names"]),
    len(env_info["action_low"]),
    config.skills,
    features,
    np.array(env_info["action_low"]),
    np.array(env_info["action_high"]),
    config.sac,
    config.disc,
    "cpu",
  )
  try:
    agent.load_state_dict(state["agent"])
  except RuntimeError as exc:  # networks that do not match the checkpoint's own config: a damaged or edited file
    raise ValueError(
      f"the checkpoint's networks do not match its config ({one_line(exc)}); export from an unedited checkpoint"
    ) from None
  return agent
