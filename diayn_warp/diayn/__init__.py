"""DIAYN: skill sampling and reward kernels, SAC + discriminator, replay."""

from diayn_warp.diayn.agent import DIAYNAgent
from diayn_warp.diayn.losses import diayn_reward
from diayn_warp.diayn.config import DiscriminatorConfig, SACConfig
from diayn_warp.diayn.features import FeatureSpec
from diayn_warp.diayn.replay import ReplayBuffer
from diayn_warp.diayn.skills import SkillSampler, policy_input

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
