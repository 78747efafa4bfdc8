"""Small configs the CPU tests train with, and a made-up env description for bundles of untrained agents."""

from diayn_warp.diayn import DiscriminatorConfig, SACConfig
from diayn_warp.train import TrainConfig


def small_run_config(tmp_path, **kw):
  base = dict(env="point_nav", device="cpu", out=str(tmp_path), progress=False, seed=0)
  base.update(kw)
  return TrainConfig(**base)


def tiny_sac():
  return SACConfig(hidden=(64, 64))


def tiny_disc():
  return DiscriminatorConfig(hidden=(64, 64))


def bundle_env_info(obs_dim, act_dim):
  return {
    "name": "half_cheetah", "gym_id": "HalfCheetah-v5", "mjcf_sha256": "0" * 64, "frame_skip": 5, "timestep": 0.01,
    "control_dt": 0.05, "max_episode_steps": 1000, "include_xy": False,
    "obs_names": [f"o{i}" for i in range(obs_dim)], "action_names": [f"a{i}" for i in range(act_dim)],
    "action_low": [-1.0] * act_dim, "action_high": [1.0] * act_dim,
  }  # fmt: skip
