"""Simulation layer: batched MuJoCo-Warp envs with Gymnasium v5 semantics, on CUDA or CPU."""

# First, before Warp initialises: no banner, module-load lines or no-driver notice (DIAYN_WARP_VERBOSE=1 shows them).
from diayn_warp.sim import quiet  # noqa: F401, I001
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
