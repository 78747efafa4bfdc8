"""Simulation layer: batched MuJoCo-Warp envs with Gymnasium v5 semantics, on CUDA or CPU."""

from diayn_warp.sim.batched_env import BatchedEnv
from diayn_warp.sim.devices import default_device, resolve_device
from diayn_warp.sim.env_config import EnvConfig
from diayn_warp.sim.gym_adapters import WarpEnv, WarpVectorEnv, gym_id, register_gym_envs
from diayn_warp.sim.registry import env_names, get_spec, register
from diayn_warp.sim.types import EnvSpec, SimulationOverflowError, UnknownEnvError

register_gym_envs()

__all__ = [
  "WarpEnv",
  "WarpVectorEnv",
  "gym_id",
  "BatchedEnv",
  "EnvConfig",
  "EnvSpec",
  "SimulationOverflowError",
  "UnknownEnvError",
  "default_device",
  "resolve_device",
  "env_names",
  "get_spec",
  "register",
]
