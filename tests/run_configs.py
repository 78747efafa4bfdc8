"""Small configs the CPU tests train with."""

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
