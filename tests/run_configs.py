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
    "name": "half_cheetah",
    "gym_id": "HalfCheetah-v5",
    "mjcf_sha256": "0" * 64,
    "frame_skip": 5,
    "timestep": 0.01,
    "control_dt": 0.05,
    "max_episode_steps": 1000,
    "include_xy": False,
    "obs_names": [f"o{i}" for i in range(obs_dim)],
    "action_names": [f"a{i}" for i in range(act_dim)],
    "action_low": [-1.0] * act_dim,
    "action_high": [1.0] * act_dim,
  }


def small_agent(warp_kernel: bool | None = None, disc: dict | None = None, **sac):
  """A DIAYN agent on the CPU for 4-dim observations, 2-dim actions and 3 skills, 16-wide networks,
  seeded; warp_kernel=True steps its optimizers with the GPU's Warp kernels; `disc`: more
  DiscriminatorConfig fields."""
  import torch

  from diayn_warp.diayn import DIAYNAgent, FeatureSpec

  disc = DiscriminatorConfig(**{"hidden": (16,), **(disc or {})})
  torch.manual_seed(0)
  agent = DIAYNAgent(
    4,
    2,
    3,
    FeatureSpec.resolve(disc, ["a", "b", "c", "d"]),
    [-1.0, -1.0],
    [1.0, 1.0],
    SACConfig(**{"hidden": (16, 16), **sac}),
    disc,
    "cpu",
  )
  if warp_kernel is not None:
    for opt in (agent.actor_opt, agent.critic_opt, agent.disc_opt, agent.alpha_opt):
      if opt is not None:
        opt.warp_kernel = warp_kernel
  return agent


def small_agent_batch(seed: int, noise: bool = True):
  """32 rows for small_agent's update (features the observations), with noise columns unless
  noise=False; and the generator that drew them, for more columns."""
  import torch

  g = torch.Generator().manual_seed(seed)
  batch = dict(
    obs=torch.randn(32, 4, generator=g),
    next_obs=torch.randn(32, 4, generator=g),
    action=torch.rand(32, 2, generator=g),
    skill=torch.randint(0, 3, (32,), generator=g),
    terminated=torch.zeros(32),
    valid=torch.ones(32),
  )
  if noise:
    batch.update(noise_next=torch.randn(32, 2, generator=g), noise_pi=torch.randn(32, 2, generator=g))
  batch["feat"], batch["next_feat"] = batch["obs"], batch["next_obs"]
  return batch, g


def six_skills_config(out, run_name: str, **fields):
  """The learning tests' point_nav run: 6 skills, 9,600 env steps evaluated every 3,200, the CPU
  defaults otherwise; `fields` override (disc=DiscriminatorConfig(noise=0.3))."""
  return TrainConfig(
    **{
      "env": "point_nav",
      "device": "cpu",
      "out": str(out),
      "run_name": run_name,
      "skills": 6,
      "steps": 9_600,
      "log_interval": 3_200,
      "progress": False,
      **fields,
    }
  )
