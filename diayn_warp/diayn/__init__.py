"""DIAYN: skill sampling and reward kernels, SAC + discriminator, replay.

The names are imported when first used: `diayn_warp.diayn.config` (what the CLI parses with)
loads without torch or warp."""

import importlib

_WHERE = {
  "DIAYNAgent": "agent",
  "diayn_reward": "losses",
  "DiscriminatorConfig": "config",
  "SACConfig": "config",
  "FeatureSpec": "features",
  "ReplayBuffer": "replay",
  "SkillSampler": "skills",
  "policy_input": "skills",
}

__all__ = [
  "DIAYNAgent",
  "DiscriminatorConfig",
  "FeatureSpec",
  "ReplayBuffer",
  "SACConfig",
  "SkillSampler",
  "diayn_reward",
  "policy_input",
]


def __getattr__(name: str):
  if name in _WHERE:
    return getattr(importlib.import_module(f"{__name__}.{_WHERE[name]}"), name)
  raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
