"""Gymnasium adapters: a VectorEnv over all worlds and a single-world Env.

Autoreset is SAME_STEP: a world that terminates or truncates is reset inside the same `step`, the
returned observation is the first of its new episode, and the terminal observation is in
``infos["final_obs"]``. Unlike Gymnasium's own vector envs, which store an object array,
``final_obs`` here is a dense float32 array [num_envs, obs_dim] holding every env's end-of-step
observation (for envs that did not finish it equals the returned observation);
``infos["_final_obs"]`` masks the envs that finished. Worlds whose physics diverged, or whose action
held a NaN, an infinity or an entry beyond 1e10, are reset with ``truncated=True``, reward 0, and
flagged in ``infos["unstable"]``, their final observation zeros: drop those transitions.
The other infos (reward terms, x_velocity, unstable) are the step's own, also for finished envs;
``com_xy`` is the new episode's, ``final_com_xy`` the terminal one. As in Gymnasium, ``infos["final_info"]``
holds a finished env's terminal infos (``com_xy`` there is the terminal one), each key masked by its
``_key`` entry, and ``infos["_final_info"]`` masks the envs that finished. Gymnasium 1.4's vector
observation wrappers (NormalizeObservation, TransformObservation, ...) refuse SAME_STEP envs; its reward
and action wrappers and RecordEpisodeStatistics work.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from diayn_warp.sim.batched_env import BatchedEnv
from diayn_warp.sim.env_config import EnvConfig
from diayn_warp.sim.registry import env_names, get_spec

GYM_NAMESPACE = "diayn_warp"


def _spaces(env: BatchedEnv) -> tuple[gym.spaces.Box, gym.spaces.Box]:
  obs_space = gym.spaces.Box(-np.inf, np.inf, (env.obs_dim,), dtype=np.float32)
  act_space = gym.spaces.Box(env.action_low, env.action_high, dtype=np.float32)
  return obs_space, act_space


def _check_render_mode(render_mode: str | None) -> None:
  if render_mode is not None:
    raise ValueError(
      f"render_mode {render_mode!r}: these envs do not render; pass render_mode=None, and render "
      "trained skills with diayn-warp render"
    )


def _first_seed(seed, config: dict):
  """The first reset's seed: the one given, else the config's (when set), else a fresh random one.

  The config's seed is passed again: building the env already drew its worlds' first episodes from
  that stream, so a reset without it would start the second ones (and differ from reset(seed=it))."""
  if seed is None:
    seed = config["seed"] if "seed" in config else int(np.random.default_rng().integers(1 << 31))
  return seed


def _check_open(adapter) -> BatchedEnv:
  if adapter.env is None:
    raise RuntimeError(f"{type(adapter).__name__} is closed")
  return adapter.env


def _infos(env: BatchedEnv) -> dict[str, Any]:
  return {
    **{f"reward_{k}": v.cpu().numpy().copy() for k, v in env.reward_terms.items()},
    "x_velocity": env.xy_velocity[:, 0].cpu().numpy().copy(),
    "com_xy": env.com_xy.cpu().numpy().copy(),
    "unstable": env.unstable.cpu().numpy().copy(),
  }


class WarpVectorEnv(VectorEnv):
  """All worlds of a BatchedEnv as a gymnasium VectorEnv (numpy in and out)."""

  metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}

  def __init__(
    self,
    name: str = "point_nav",
    num_envs: int = 16,
    device: str | None = None,
    render_mode: str | None = None,
    **config,
  ):
    _check_render_mode(render_mode)
    self.env = BatchedEnv(EnvConfig(name=name, num_worlds=num_envs, device=device, **config))
    self._config, self._seeded = config, False
    self.num_envs = num_envs
    self.single_observation_space, self.single_action_space = _spaces(self.env)
    self.observation_space = batch_space(self.single_observation_space, num_envs)
    self.action_space = batch_space(self.single_action_space, num_envs)

  def reset(self, *, seed: int | None = None, options: dict | None = None):
    mask = (options or {}).get("reset_mask")
    if isinstance(seed, (list, tuple, np.ndarray)):  # Gymnasium's vector API allows one per env
      raise TypeError(
        f"seed must be one integer for all worlds (got {type(seed).__name__}); the worlds draw "
        "their own streams from it"
      )
    env = _check_open(self)
    given = None if mask is None else np.asarray(mask)
    if given is not None and given.dtype == np.bool_ and not given.any():
      # As Gymnasium's vector envs: a reset of no env is a caller's mistake (the env's own reset checks the rest).
      raise ValueError("options['reset_mask'] must hold at least one True; to reset no env, do not call reset")
    if not self._seeded:  # as WarpEnv: two envs made without a seed do not start alike
      seed, self._seeded = _first_seed(seed, self._config), True
    env.reset(mask=mask, seed=seed)
    if seed is not None:  # np_random / np_random_seed, as VectorEnv.reset sets them
      super().reset(seed=int(seed))
    return env.obs.cpu().numpy().copy(), {}

  def step(self, actions):
    env = _check_open(self)
    env.step(np.asarray(actions, dtype=np.float32))
    infos = _infos(env)
    infos["final_obs"] = env.final_obs.cpu().numpy().copy()
    infos["final_com_xy"] = env.final_com_xy.cpu().numpy().copy()
    done = env.done.cpu().numpy().copy()
    infos["_final_obs"] = done
    # Arrays of their own, as Gymnasium's are: a wrapper that edits one in place leaves the others.
    final_info = {
      **{k: v.copy() for k, v in infos.items() if k.startswith("reward_") or k in ("x_velocity", "unstable")},
      "com_xy": infos["final_com_xy"].copy(),
    }
    infos["final_info"] = {**final_info, **{f"_{k}": done.copy() for k in final_info}}
    infos["_final_info"] = done.copy()
    return (
      env.obs.cpu().numpy().copy(),
      env.reward.cpu().numpy().copy(),
      env.terminated.cpu().numpy().copy(),
      env.truncated.cpu().numpy().copy(),
      infos,
    )

  def close_extras(self, **kwargs) -> None:
    self.env = None  # the worlds' device memory (and captured graph) goes with the BatchedEnv


class WarpEnv(gym.Env):
  """One world of a BatchedEnv as a gymnasium Env (call reset() after an episode ends)."""

  metadata = {"render_modes": []}

  def __init__(self, name: str = "point_nav", device: str | None = "cpu", render_mode: str | None = None, **config):
    _check_render_mode(render_mode)
    self.env = BatchedEnv(EnvConfig(name=name, num_worlds=1, device=device, **config))
    self.observation_space, self.action_space = _spaces(self.env)
    self._config, self._seeded = config, False

  def reset(self, *, seed: int | None = None, options: dict | None = None):
    env = _check_open(self)
    if not self._seeded:
      seed, self._seeded = _first_seed(seed, self._config), True
    env.reset(seed=seed)
    super().reset(seed=None if seed is None else int(seed))  # after _first_seed: a config seed seeds np_random too
    return env.obs[0].cpu().numpy().copy(), {}

  def step(self, action):
    env = _check_open(self)
    action = np.asarray(action, dtype=np.float32)
    if action.shape != self.action_space.shape:  # a (1,) action would drive every actuator
      raise ValueError(f"action must have shape {self.action_space.shape} (got {action.shape})")
    env.step(action[None])
    # The world was already reset inside step: its info, as its observation, is the terminal one's.
    infos = {**{k: v[0] for k, v in _infos(env).items()}, "com_xy": env.final_com_xy[0].cpu().numpy().copy()}
    return (
      env.final_obs[0].cpu().numpy().copy(),
      float(env.reward[0]),
      bool(env.terminated[0]),
      bool(env.truncated[0]),
      infos,
    )

  def close(self) -> None:
    self.env = None  # the world's memory goes with the BatchedEnv
    super().close()


def gym_id(name: str) -> str:
  return f"{GYM_NAMESPACE}/{name}-v0"


# The world's own time limit under gym.make, which always wraps the env in a TimeLimit (the
# registered limit, or the caller's max_episode_steps): the wrapper ends episodes, at any length.
WRAPPED_LIMIT = 2**31 - 1


def make_wrapped_env(**kwargs) -> WarpEnv:
  """gym.make's entry point: a WarpEnv whose episodes its TimeLimit wrapper ends."""
  return WarpEnv(**{"max_episode_steps": WRAPPED_LIMIT, **kwargs})


def register_gym_envs() -> None:
  """Register every env as `diayn_warp/<name>-v0` (gym.make and gym.make_vec)."""
  for name in env_names():
    env_id = gym_id(name)
    if env_id in gym.registry:
      continue
    gym.register(
      id=env_id,
      entry_point=f"{__name__}:make_wrapped_env",
      vector_entry_point=f"{__name__}:WarpVectorEnv",  # make_vec hands it the limit as max_episode_steps
      max_episode_steps=get_spec(name).max_episode_steps,  # as Gymnasium's v5 specs state theirs
      kwargs={"name": name},
      disable_env_checker=True,
    )
