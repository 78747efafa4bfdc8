"""BatchedEnv: N MuJoCo-Warp worlds stepping together, exposed as torch tensors that share memory.

One env step is: actions -> ctrl, frame_skip physics steps, (rne_postconstraint), our evaluation
kernel, the terminal observation, a masked reset of finished worlds, the forward-pass stages the
observation reads (only when a world was reset) and the observation the next step starts from
(those launches are step_launches.py's). This whole body is captured once and replayed: as a
CUDA graph on the GPU, and with Warp's CPU graph replay on the CPU, where launching ~100 kernels
from Python per step used to cost 20-40x the replay (8 worlds: point_nav 7.9 -> 0.18 ms per
step, ant 335 -> 15 ms; bitwise identical results). `use_graph=False` runs the same launches
eagerly.

Tensors returned by the properties are views into device memory that the next step overwrites:
clone what you keep.
"""

from __future__ import annotations

import dataclasses
import logging
import math

import mujoco
import mujoco_warp as mjw
import numpy as np
import torch
import warp as wp

from diayn_warp.sim import assets, kernels
from diayn_warp.sim.devices import resolve_device
from diayn_warp.sim.env_config import EnvConfig
from diayn_warp.sim.inputs import as_actions, check_seed
from diayn_warp.sim.obs_layout import observation_layout
from diayn_warp.sim.registry import get_spec
from diayn_warp.sim.step_launches import StepLaunches
from diayn_warp.sim.streams import current_warp_stream
from diayn_warp.sim.types import EnvSpec, ObsSource, SimulationOverflowError

log = logging.getLogger(__name__)

_OVERFLOW_CONSTRAINTS = int(mjw.OverflowType.NEFC | mjw.OverflowType.NJMAX_NNZ)
_OVERFLOW_CONTACTS = int(mjw.OverflowType.BROADPHASE | mjw.OverflowType.NARROWPHASE)


class BatchedEnv(StepLaunches):
  """N worlds of one registered env on one Warp device, with torch views of every output."""

  def __init__(self, config: EnvConfig | None = None, **overrides):
    config = dataclasses.replace(config or EnvConfig(), **overrides)
    config.validate()
    self.config = config
    self.spec: EnvSpec = get_spec(config.name)
    self.device = resolve_device(config.device)
    self.is_cuda = self.device.startswith("cuda")
    self.num_worlds = config.num_worlds
    self.max_episode_steps = config.max_episode_steps or self.spec.max_episode_steps
    include_xy = self.spec.include_xy_default if config.include_xy is None else config.include_xy
    self.include_xy = include_xy
    health = self.spec.health
    if config.terminate_when_unhealthy is not None:
      health = dataclasses.replace(health, terminate_when_unhealthy=config.terminate_when_unhealthy)
    self.terminate_when_unhealthy = health.terminate_when_unhealthy
    self.nconmax = config.nconmax or self.spec.nconmax
    self.njmax = config.njmax or self.spec.njmax

    self.xml = self.spec.load_xml()
    self.mj_model = assets.compile_model(self.xml)  # half_cheetah's settotalmass without MuJoCo's warning
    mjm = self.mj_model
    if config.cone is not None:
      mjm.opt.cone = mujoco.mjtCone.mjCONE_ELLIPTIC if config.cone == "elliptic" else mujoco.mjtCone.mjCONE_PYRAMIDAL
    self.nq, self.nv, self.nu, self.na, self.nbody = mjm.nq, mjm.nv, mjm.nu, mjm.na, mjm.nbody
    self.dt = float(mjm.opt.timestep) * self.spec.frame_skip
    self.action_low = mjm.actuator_ctrlrange[:, 0].astype(np.float32).copy()
    self.action_high = mjm.actuator_ctrlrange[:, 1].astype(np.float32).copy()
    layout = observation_layout(self.spec, mjm, self.spec.obs_blocks_fn(include_xy))
    self.obs_names = [row.name for row in layout]
    self.obs_clip = [float(row.clip) for row in layout]  # the symmetric bound of each entry (inf: none)
    self._needs_cvel = any(row.source == ObsSource.CVEL for row in layout)
    self.obs_dim = len(layout)
    self.act_dim = self.nu

    # The env's constant parameters, one struct that the evaluate, reset and after-reset kernels take.
    self._params = kernels.env_params(self.spec, self.dt, self.max_episode_steps, health)

    self._wp_device = wp.get_device(self.device)
    self.torch_device = torch.device(self.device)
    with wp.ScopedDevice(self._wp_device):
      self.model = mjw.put_model(mjm)
      self.model.opt.warn_overflow = 0  # we report overflows ourselves, once, with a fix
      self.data = mjw.make_data(mjm, nworld=self.num_worlds, nconmax=self.nconmax, njmax=self.njmax)
      self._allocate(layout)
    self._stream = self._wp_device.stream if self.is_cuda else None
    self._graph = None
    self._conditional_forward = True
    self._steps_since_check = 0
    self.use_graph = config.use_graph is None or config.use_graph

    # First launch compiles and loads every module; capture needs them loaded.
    self._run(self._step_body)
    self._reinitialize(config.seed)
    if self.use_graph:
      self._capture()

  # ----------------------------------------------------------------------------------- set-up
  def _allocate(self, layout) -> None:
    n = self.num_worlds
    self._obs_source = wp.array([r.source for r in layout], dtype=int)
    self._obs_a = wp.array([r.index_a for r in layout], dtype=int)
    self._obs_b = wp.array([r.index_b for r in layout], dtype=int)
    self._obs_clip = wp.array([min(r.clip, kernels.FLOAT32_BIG) for r in layout], dtype=float)
    self._action = wp.zeros((n, self.nu), dtype=float)
    self._obs = wp.zeros((n, self.obs_dim), dtype=float)
    self._final_obs = wp.zeros((n, self.obs_dim), dtype=float)
    self._rewards = {k: wp.zeros(n, dtype=float) for k in ("total", "forward", "ctrl", "contact", "healthy")}
    self._xy_velocity = wp.zeros(n, dtype=wp.vec2)
    self._prev_xy = wp.zeros(n, dtype=wp.vec2)
    self._com_xy = wp.zeros(n, dtype=wp.vec2)
    self._final_com_xy = wp.zeros(n, dtype=wp.vec2)
    self._terminated = wp.zeros(n, dtype=wp.bool)
    self._truncated = wp.zeros(n, dtype=wp.bool)
    self._unstable = wp.zeros(n, dtype=wp.bool)
    self._done = wp.zeros(n, dtype=wp.bool)
    self._episode_step = wp.zeros(n, dtype=int)
    self._any_done = wp.zeros(1, dtype=wp.int32)
    self._overflow_seen = wp.zeros(n, dtype=int)
    self._peak_counts = wp.zeros(3, dtype=int)
    self._rng = wp.zeros(n, dtype=wp.uint32)

    t = wp.to_torch
    self.action = t(self._action)
    self.obs = t(self._obs)
    self.final_obs = t(self._final_obs)
    self.reward = t(self._rewards["total"])
    self.reward_terms = {k: t(v) for k, v in self._rewards.items() if k != "total"}
    self.xy_velocity = t(self._xy_velocity)
    self.com_xy = t(self._com_xy)
    self.final_com_xy = t(self._final_com_xy)
    self.terminated = t(self._terminated)
    self.truncated = t(self._truncated)
    self.unstable = t(self._unstable)
    self.done = t(self._done)
    self.episode_step = t(self._episode_step)
    self.qpos = t(self.data.qpos)
    self.qvel = t(self.data.qvel)
    self.rng_state = t(self._rng)

  def _reinitialize(self, seed: int) -> None:
    """Fresh episodes in every world, noise streams seeded, counters cleared."""
    self.data.overflow.zero_()
    self._overflow_seen.zero_()
    self._peak_counts.zero_()
    self._done.fill_(True)
    self._seed_worlds(seed)
    self._run(self._reset_body)
    for arr in (self._terminated, self._truncated, self._unstable, self._done, *self._rewards.values()):
      arr.zero_()
    wp.copy(self._final_obs, self._obs)
    wp.copy(self._final_com_xy, self._com_xy)

  def _capture(self) -> None:
    # Conditional graph nodes (skip the forward pass when no world finished) need CUDA 12.4+;
    # without them the forward pass runs every step, and without capture at all we run eagerly.
    # On the CPU, Warp records the launches (and the branch) and replays them from native code.
    for conditional in (True, False):
      self._conditional_forward = conditional
      try:
        self._graph = self._record_graph(self._step_body)
        return
      except Exception as exc:  # pragma: no cover - depends on the driver
        log.warning("graph capture on %s (conditional forward=%s) failed: %s", self.device, conditional, exc)
    self._conditional_forward = True
    self.use_graph = False

  def _record_graph(self, body):
    """`body`'s launches captured on this env's stream, as a Warp graph. The launches inside name no
    device (MuJoCo-Warp's name none): without the scope they would go to Warp's default device,
    cuda:0 on a machine with a GPU, whatever this env's."""
    with wp.ScopedDevice(self._wp_device), wp.ScopedCapture(device=self._wp_device, stream=self._stream) as capture:
      body()
    return capture.graph

  def _torch_stream(self) -> wp.Stream:
    """Warp's (kept) handle on torch's current stream."""
    return current_warp_stream(self.torch_device)

  def _run(self, body) -> None:
    """Run Warp launches on this env's stream, ordered after and before the caller's torch work."""
    if self.is_cuda:
      with wp.ScopedDevice(self._wp_device):  # the stream waits need this device's context current
        torch_stream = self._torch_stream()
        self._stream.wait_stream(torch_stream)
        with wp.ScopedStream(self._stream):
          body()
        torch_stream.wait_stream(self._stream)
    else:
      with wp.ScopedDevice(self._wp_device):
        body()

  def run_on_torch_stream(self, body) -> None:
    """Run Warp launches interleaved with torch work, all on torch's current stream."""
    with wp.ScopedDevice(self._wp_device):
      if self.is_cuda:
        with wp.ScopedStream(self._torch_stream(), sync_enter=False, sync_exit=False):
          body()
      else:
        body()

  # ----------------------------------------------------------------------- seams for other modules
  # What diayn/ (skills), train/ and sim/bench.py use of the env's Warp side, under public names.
  @property
  def wp_device(self) -> wp.context.Device:
    """The Warp device the worlds live on."""
    return self._wp_device

  @property
  def stream(self) -> wp.Stream | None:
    """The Warp stream the env's launches and graphs run on (None on the CPU)."""
    return self._stream

  @property
  def done_flags(self) -> wp.array:
    """Per-world flags (Warp bool) of the worlds that finished in the last step and were reset."""
    return self._done

  @property
  def obs_array(self) -> wp.array:
    """The current observations as the Warp array that `obs` views."""
    return self._obs

  def run(self, body) -> None:
    """Run Warp launches on this env's stream, ordered after and before the caller's torch work."""
    self._run(body)

  def physics(self) -> None:
    """frame_skip bare `mjw.step`s of every world, nothing else (issue inside `run` or a capture)."""
    self._physics()

  def record_graph(self, body):
    """`body`'s launches captured on this env's stream and device, as a Warp graph."""
    return self._record_graph(body)

  # --------------------------------------------------------------------------- public API
  @property
  def conditional_forward(self) -> bool:
    """Whether the step skips the forward refresh when no world finished (a conditional graph node
    on CUDA 12.4+, a recorded branch on the CPU)."""
    return self._conditional_forward

  def step(self, action: torch.Tensor | np.ndarray | None = None) -> None:
    """Advance every world one env step; finished worlds are reset in the same step.

    `action` ([num_worlds, act_dim]) is copied into `self.action`; pass None when you wrote
    `self.action` in place. Afterwards `final_obs` / `final_com_xy` hold each world's state at the
    end of the step (terminal for finished worlds), `obs` / `com_xy` the one the next step starts
    from. A world whose physics diverged (`unstable`, reported as truncated) has zeros there: it
    reached no state worth keeping. An action entry that is NaN, infinite or beyond 1e10 in
    magnitude counts the same (flagged, truncated, reward 0, reset), as its ctrl cost would be NaN
    or -inf: no world ever reports a non-finite reward.
    """
    if action is not None:
      self.action.copy_(as_actions(action, self.num_worlds, self.act_dim), non_blocking=True)
    if self._graph is not None:
      self._run(lambda: wp.capture_launch(self._graph, stream=self._stream))
    else:
      self._run(self._step_body)
    self.count_step()

  def launch_step(self) -> None:
    """Issue one env step's launches on the current (torch and Warp) stream, for an outer capture.

    The caller owns stream order and `count_step()`; `step()` is the one-call form. On the CPU,
    where nothing captures around it, the env's recorded graph is replayed instead.
    """
    if self._graph is not None and not self.is_cuda:
      wp.capture_launch(self._graph)
    else:
      self._step_body()

  def count_step(self) -> None:
    """Host bookkeeping after a step: every overflow_check_interval steps, read the overflow flags."""
    self._steps_since_check += 1
    if self._steps_since_check >= self.config.overflow_check_interval:
      self.check_overflow()

  def reset(self, mask: torch.Tensor | np.ndarray | None = None, seed: int | None = None) -> None:
    """Reset the worlds in `mask` (all when None); `seed` re-seeds their noise streams.

    The other worlds keep their state (qpos, qvel, contacts, step counts); the forward pass after
    the reset recomputes, for every world, what follows from the state (body poses, inertias)."""
    if seed is not None:
      seed = check_seed(seed)
    if mask is not None:
      mask = torch.as_tensor(mask, device=self.torch_device)
      if mask.dtype != torch.bool:  # an index list or 0/1 floats would cast to a different set of worlds
        raise ValueError(
          f"reset mask must be booleans, one per world (got dtype {mask.dtype}); pass e.g. "
          "np.array([True, False, ...]) or `done`"
        )
      if mask.shape != (self.num_worlds,):
        raise ValueError(f"reset mask must have shape ({self.num_worlds},), got {tuple(mask.shape)}")
    self.synchronize()
    if mask is None:
      self.done.fill_(True)
    else:
      self.done.copy_(mask)

    def seed_and_reset():  # on the env's stream, after torch's writes of `done`
      if seed is not None:
        self._seed_worlds(seed)
      self._reset_body()

    self._run(seed_and_reset)
    # Worlds outside the mask keep their state, so their terminal observation is their observation.
    self.final_obs.copy_(self.obs)
    self.final_com_xy.copy_(self.com_xy)
    for arr in (self._terminated, self._truncated, self._unstable, self._done):
      arr.zero_()
    self.synchronize()

  def set_state(self, qpos, qvel, qacc_warmstart=None) -> None:
    """Put every world in the given state (as Gymnasium's set_state) and observe it."""
    self.synchronize()
    self.qpos.copy_(torch.as_tensor(qpos, dtype=torch.float32).expand(self.num_worlds, self.nq))
    self.qvel.copy_(torch.as_tensor(qvel, dtype=torch.float32).expand(self.num_worlds, self.nv))
    if qacc_warmstart is not None:
      warm = torch.as_tensor(qacc_warmstart, dtype=torch.float32).expand(self.num_worlds, self.nv)
      wp.to_torch(self.data.qacc_warmstart).copy_(warm)
    self.done.fill_(True)

    def body():
      self._forward()
      self._after_reset()
      self._observe(self._obs, mask=None)

    self._run(body)
    self.done.zero_()
    self.synchronize()

  def describe(self) -> dict:
    """JSON-ready facts a downstream user of a trained policy needs about this env."""
    from diayn_warp.sim.assets import mjcf_sha256

    mjm = self.mj_model
    return {
      "name": self.spec.name,
      "gym_id": self.spec.gym_id,
      "mjcf_sha256": mjcf_sha256(self.xml),
      "frame_skip": self.spec.frame_skip,
      "timestep": float(mjm.opt.timestep),
      "control_dt": self.dt,
      "max_episode_steps": self.max_episode_steps,
      "include_xy": self.include_xy,
      "terminate_when_unhealthy": self.terminate_when_unhealthy,
      "obs_names": list(self.obs_names),
      "obs_clip": [c if math.isfinite(c) else None for c in self.obs_clip],  # JSON has no inf
      "action_names": [
        mujoco.mj_id2name(mjm, mujoco.mjtObj.mjOBJ_ACTUATOR, i) or f"actuator{i}" for i in range(mjm.nu)
      ],
      "action_low": self.action_low.tolist(),
      "action_high": self.action_high.tolist(),
    }

  _STATE_FIELDS = ("qpos", "qvel", "qacc_warmstart", "act", "ctrl", "time")

  def state_dict(self) -> dict[str, torch.Tensor]:
    """Everything the next steps depend on: physics state, episode counters, noise streams."""
    self.synchronize()
    state = {f"data.{k}": wp.to_torch(getattr(self.data, k)).clone() for k in self._STATE_FIELDS}
    for name in ("obs", "final_obs", "com_xy", "final_com_xy", "episode_step", "rng_state"):
      state[name] = getattr(self, name).clone()
    state["prev_xy"] = wp.to_torch(self._prev_xy).clone()
    return state

  def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
    self.synchronize()
    for k in self._STATE_FIELDS:
      wp.to_torch(getattr(self.data, k)).copy_(state[f"data.{k}"])
    for name in ("obs", "final_obs", "com_xy", "final_com_xy", "episode_step", "rng_state"):
      getattr(self, name).copy_(state[name])
    wp.to_torch(self._prev_xy).copy_(state["prev_xy"])
    self.synchronize()

  def check_overflow(self) -> None:
    """Raise SimulationOverflowError if any world ran out of contacts or constraint rows."""
    self._steps_since_check = 0
    self.synchronize()
    flags = int(np.bitwise_or.reduce(self._overflow_seen.numpy()))
    if not flags:
      return
    nacon, ncollision, nefc = (int(x) for x in self._peak_counts.numpy())
    name = self.spec.name
    if flags & _OVERFLOW_CONSTRAINTS:
      fit = _round_up(max(nefc, self.njmax + 1) * 1.25)
      raise SimulationOverflowError(
        f"{name}: constraint rows overflowed (a world needed {nefc} with njmax={self.njmax} per world); "
        f"rebuild the env with njmax={fit}"
      )
    if flags & _OVERFLOW_CONTACTS:
      peak = max(nacon, ncollision)
      fit = _round_up(max(peak / self.num_worlds, self.nconmax + 1) * 1.25)
      raise SimulationOverflowError(
        f"{name}: contacts overflowed ({peak} over {self.num_worlds} worlds with nconmax={self.nconmax} "
        f"per world); rebuild the env with nconmax={fit}"
      )
    raise SimulationOverflowError(f"{name}: MuJoCo-Warp reported overflow bits {flags:#x} (see mjw.OverflowType)")

  def peak_counts(self) -> dict[str, int]:
    """Running maxima of contacts (all worlds), collision candidates and constraint rows (one world)."""
    nacon, ncollision, nefc = (int(x) for x in self._peak_counts.numpy())
    return {"nacon": nacon, "ncollision": ncollision, "nefc": nefc}

  def synchronize(self) -> None:
    """Wait for this env's work, whether it ran on its own stream or on torch's."""
    if self.is_cuda:
      wp.synchronize_stream(self._stream)
      torch.cuda.current_stream(self.torch_device).synchronize()

  @property
  def captured(self) -> bool:
    return self._graph is not None


def _round_up(x: float, multiple: int = 8) -> int:
  return int(math.ceil(x / multiple) * multiple)
