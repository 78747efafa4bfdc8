"""The registry of batched environments, each with the semantics of its Gymnasium v5 twin.

Defaults below are Gymnasium 1.4's v5 constructor defaults (frame_skip, weights, ranges, noise);
nconmax / njmax are per-world allocations with headroom over the peaks seen in rollouts.
"""

from __future__ import annotations

import dataclasses
import functools
import math

from diayn_warp.sim import assets
from diayn_warp.sim.types import (
  EnvSpec,
  HealthSpec,
  MovingMeasure,
  MovingRule,
  NoiseKind,
  ObsBlock,
  ObsSource,
  PositionSource,
  RewardSpec,
  UnknownEnvError,
)

_REGISTRY: dict[str, EnvSpec] = {}


# A planar runner moves when it keeps up 1 m/s either way (issue 41's half_cheetah count).
_RUNS = MovingRule(MovingMeasure.X_VELOCITY, 1.0)


def register(spec: EnvSpec) -> EnvSpec:
  """Add an env to the registry (also the extension point for user-defined envs)."""
  if spec.name in _REGISTRY:
    raise ValueError(f"env {spec.name!r} is already registered")
  _REGISTRY[spec.name] = spec
  return spec


def env_names() -> list[str]:
  return sorted(_REGISTRY)


def get_spec(name: str) -> EnvSpec:
  try:
    return _REGISTRY[name]
  except KeyError:
    raise UnknownEnvError(f"unknown env {name!r}; choose one of: {', '.join(env_names())}") from None


def _qpos_qvel(skip: int, qvel_clip: float = math.inf):
  def blocks(include_xy: bool) -> tuple[ObsBlock, ...]:
    return (
      ObsBlock(ObsSource.QPOS, 0 if include_xy else skip, "qpos"),
      ObsBlock(ObsSource.QVEL, 0, "qvel", clip=qvel_clip),
    )

  return blocks


def _ant_blocks(include_xy: bool) -> tuple[ObsBlock, ...]:
  return _qpos_qvel(2)(include_xy) + (ObsBlock(ObsSource.CFRC_EXT, 1, "cfrc_ext", clip=1.0),)


def _humanoid_blocks(include_xy: bool) -> tuple[ObsBlock, ...]:
  return _qpos_qvel(2)(include_xy) + (
    ObsBlock(ObsSource.CINERT, 1, "cinert"),
    ObsBlock(ObsSource.CVEL, 1, "cvel"),
    ObsBlock(ObsSource.QFRC_ACTUATOR, 6, "qfrc_actuator"),
    ObsBlock(ObsSource.CFRC_EXT, 1, "cfrc_ext"),
  )


register(
  EnvSpec(
    name="half_cheetah",
    load_xml=functools.partial(assets.gymnasium_xml, "half_cheetah.xml"),
    frame_skip=5,
    obs_blocks_fn=_qpos_qvel(1),
    reset_noise_scale=0.1,
    qvel_noise=NoiseKind.NORMAL,
    health=HealthSpec(terminate_when_unhealthy=False),
    reward=RewardSpec(forward_weight=1.0, ctrl_cost_weight=0.1),
    nconmax=48,
    njmax=160,
    gym_id="HalfCheetah-v5",
    moving=_RUNS,
    description="planar cheetah runner (Gymnasium HalfCheetah-v5)",
  )
)

register(
  dataclasses.replace(
    _REGISTRY["half_cheetah"],
    name="cheetah_hurdle",
    load_xml=assets.cheetah_hurdle_xml,
    nconmax=64,
    njmax=224,
    gym_id=None,
    description="half_cheetah on a track with 0.25 m hurdles every 3 m (for the hurdle task)",
  )
)

register(
  EnvSpec(
    name="hopper",
    load_xml=functools.partial(assets.gymnasium_xml, "hopper.xml"),
    frame_skip=4,
    obs_blocks_fn=_qpos_qvel(1, qvel_clip=10.0),
    reset_noise_scale=5e-3,
    qvel_noise=NoiseKind.UNIFORM,
    health=HealthSpec(
      z_index=1,
      z_range=(0.7, math.inf),
      angle_index=2,
      angle_range=(-0.2, 0.2),
      state_start=2,
      state_range=(-100.0, 100.0),
    ),
    reward=RewardSpec(forward_weight=1.0, ctrl_cost_weight=1e-3, healthy_reward=1.0),
    nconmax=16,
    njmax=64,
    gym_id="Hopper-v5",
    moving=_RUNS,
    description="planar one-legged hopper (Gymnasium Hopper-v5)",
  )
)

register(
  EnvSpec(
    name="walker2d",
    load_xml=functools.partial(assets.gymnasium_xml, "walker2d_v5.xml"),
    frame_skip=4,
    obs_blocks_fn=_qpos_qvel(1, qvel_clip=10.0),
    reset_noise_scale=5e-3,
    qvel_noise=NoiseKind.UNIFORM,
    health=HealthSpec(z_index=1, z_range=(0.8, 2.0), angle_index=2, angle_range=(-1.0, 1.0)),
    reward=RewardSpec(forward_weight=1.0, ctrl_cost_weight=1e-3, healthy_reward=1.0),
    nconmax=24,
    njmax=96,
    gym_id="Walker2d-v5",
    moving=_RUNS,
    description="planar biped walker (Gymnasium Walker2d-v5)",
  )
)

register(
  EnvSpec(
    name="ant",
    load_xml=functools.partial(assets.gymnasium_xml, "ant.xml"),
    frame_skip=5,
    obs_blocks_fn=_ant_blocks,
    reset_noise_scale=0.1,
    qvel_noise=NoiseKind.NORMAL,
    health=HealthSpec(z_index=2, z_range=(0.2, 1.0), require_finite=True, inclusive=True),
    reward=RewardSpec(
      forward_weight=1.0,
      ctrl_cost_weight=0.5,
      healthy_reward=1.0,
      contact_cost_weight=5e-4,
      contact_force_clip=1.0,
      position_source=PositionSource.BODY_XPOS,
      main_body=1,
    ),
    nconmax=48,
    njmax=192,
    gym_id="Ant-v5",
    needs_cfrc_ext=True,
    moving=MovingRule(MovingMeasure.END_DISTANCE, 2.0),  # issue 41's ant count
    description="quadruped on a plane (Gymnasium Ant-v5)",
  )
)

register(
  EnvSpec(
    name="humanoid",
    load_xml=assets.humanoid_xml,
    frame_skip=5,
    obs_blocks_fn=_humanoid_blocks,
    reset_noise_scale=1e-2,
    qvel_noise=NoiseKind.UNIFORM,
    health=HealthSpec(z_index=2, z_range=(1.0, 2.0)),
    reward=RewardSpec(
      forward_weight=1.25,
      ctrl_cost_weight=0.1,
      healthy_reward=5.0,
      contact_cost_weight=5e-7,
      contact_cost_max=10.0,
      position_source=PositionSource.MASS_CENTER,
    ),
    nconmax=48,
    njmax=192,
    gym_id="Humanoid-v5",
    needs_cfrc_ext=True,
    description="3-D humanoid (Gymnasium Humanoid-v5; PGS solver switched to Newton)",
  )
)

register(
  EnvSpec(
    name="point_nav",
    load_xml=assets.point_nav_xml,
    frame_skip=1,
    obs_blocks_fn=_qpos_qvel(2),
    reset_noise_scale=0.1,
    qvel_noise=NoiseKind.UNIFORM,
    health=HealthSpec(terminate_when_unhealthy=False),
    reward=RewardSpec(forward_weight=1.0, ctrl_cost_weight=0.0),
    nconmax=1,
    njmax=8,
    planar_xy=True,
    include_xy_default=True,
    max_episode_steps=100,
    # Half the 4 m from the start to a wall: an untrained policy drifts 0.2-0.9 m in its 10 s
    # episode, a learnt skill (up to 1 m/s) reaches a wall (tests/test_diayn.py measures both).
    moving=MovingRule(MovingMeasure.END_DISTANCE, 2.0),
    description="2-D point mass on a bounded 8 m x 8 m plane, actions are target velocities",
  )
)
