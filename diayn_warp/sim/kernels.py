"""Warp kernels of the env step: evaluation (rewards, health, guard), masked reset, observation.

Conventions follow mujoco_warp: inputs grouped as model / data in / data out with `_in` / `_out`
suffixes; the env's constant parameters travel as one `EnvParams` struct. Per-world random state
lives in a uint32 device array (one stream per world), so a captured CUDA graph keeps drawing fresh
numbers on every replay.
"""

from __future__ import annotations

import math

import warp as wp

# ObsSource and PositionSource are IntEnums: the kernels compare against their members directly.
from diayn_warp.sim.types import EnvSpec, HealthSpec, NoiseKind, ObsSource, PositionSource

# No kernel here is differentiated: skip generating adjoint code (as mujoco_warp does), a shorter build.
wp.set_module_options({"enable_backward": False})

# Beyond this magnitude a state counts as diverged, as in MuJoCo's mjMAXVAL check.
INSTABILITY_LIMIT = 1.0e10

# Warp's float parameters are float32: an infinite bound of the spec is passed as the largest float32.
FLOAT32_BIG = 3.0e38


@wp.struct
class EnvParams:
  """An env's constant parameters: its EnvSpec's numbers, the control dt and the time limit.

  Built once per env (`env_params`) and passed by value, one kernel argument instead of two dozen.
  """

  dt: float  # control dt: timestep * frame_skip
  max_episode_steps: int
  # Forward reward: the x-y position it differentiates.
  position_source: int  # a PositionSource
  main_body: int  # for PositionSource.BODY_XPOS
  planar_xy: bool  # qpos[0:2] are x and y
  # Task-reward weights.
  forward_weight: float
  ctrl_cost_weight: float
  healthy_reward: float
  contact_cost_weight: float
  contact_force_clip: float
  contact_cost_max: float
  # Health rules (an index of -1 turns its rule off).
  z_index: int
  z_lo: float
  z_hi: float
  angle_index: int
  angle_lo: float
  angle_hi: float
  state_start: int
  state_lo: float
  state_hi: float
  require_finite: bool
  inclusive: bool
  terminate_when_unhealthy: bool
  # Reset noise.
  reset_noise_scale: float
  qvel_normal: bool  # qvel noise scale * N(0, 1), else U(-scale, scale)


def _finite_range(bounds: tuple[float, float]) -> tuple[float, float]:
  """A spec's (lo, hi) with infinities as the largest float32."""
  lo, hi = bounds
  lo = max(lo, -FLOAT32_BIG) if math.isfinite(lo) else -FLOAT32_BIG
  hi = min(hi, FLOAT32_BIG) if math.isfinite(hi) else FLOAT32_BIG
  return lo, hi


def env_params(spec: EnvSpec, dt: float, max_episode_steps: int, health: HealthSpec | None = None) -> EnvParams:
  """The EnvParams of one env: `spec`'s numbers (with `health` for its health rules, where given),
  its control `dt` and its time limit."""
  h, r = health or spec.health, spec.reward
  p = EnvParams()
  p.dt = dt
  p.max_episode_steps = max_episode_steps
  p.position_source = int(r.position_source)
  p.main_body = r.main_body
  p.planar_xy = spec.planar_xy
  p.forward_weight = r.forward_weight
  p.ctrl_cost_weight = r.ctrl_cost_weight
  p.healthy_reward = r.healthy_reward
  p.contact_cost_weight = r.contact_cost_weight
  p.contact_force_clip = min(r.contact_force_clip, FLOAT32_BIG)
  p.contact_cost_max = min(r.contact_cost_max, FLOAT32_BIG)
  p.z_index = h.z_index
  p.z_lo, p.z_hi = _finite_range(h.z_range)
  p.angle_index = h.angle_index
  p.angle_lo, p.angle_hi = _finite_range(h.angle_range)
  p.state_start = h.state_start
  p.state_lo, p.state_hi = _finite_range(h.state_range)
  p.require_finite = h.require_finite
  p.inclusive = h.inclusive
  p.terminate_when_unhealthy = h.terminate_when_unhealthy
  p.reset_noise_scale = spec.reset_noise_scale
  p.qvel_normal = spec.qvel_noise == NoiseKind.NORMAL
  return p


@wp.kernel
def init_rng(seed: int, first_world: int, reset_in: wp.array(dtype=bool), rng_out: wp.array(dtype=wp.uint32)):
  worldid = wp.tid()
  if reset_in[worldid]:  # a world outside a masked reset keeps its stream
    rng_out[worldid] = wp.rand_init(seed, first_world + worldid)


@wp.func
def _is_bad(x: float) -> bool:
  return not wp.isfinite(x) or wp.abs(x) > INSTABILITY_LIMIT


@wp.func
def _in_range(x: float, lo: float, hi: float, inclusive: bool) -> bool:
  if inclusive:
    return lo <= x and x <= hi
  return lo < x and x < hi


@wp.func
def _world_xy(
  # Model:
  body_mass: wp.array2d(dtype=float),
  nbody: int,
  # Env parameters:
  params: EnvParams,
  # Data in:
  qpos_in: wp.array2d(dtype=float),
  xpos_in: wp.array2d(dtype=wp.vec3),
  xipos_in: wp.array2d(dtype=wp.vec3),
  # In:
  worldid: int,
) -> wp.vec2:
  """The x-y position that the forward reward differentiates."""
  if params.position_source == PositionSource.BODY_XPOS:
    p = xpos_in[worldid, params.main_body]
    return wp.vec2(p[0], p[1])
  if params.position_source == PositionSource.MASS_CENTER:
    return _mass_center(body_mass, nbody, xipos_in, worldid)
  if params.planar_xy:
    return wp.vec2(qpos_in[worldid, 0], qpos_in[worldid, 1])
  return wp.vec2(qpos_in[worldid, 0], 0.0)


@wp.func
def _mass_center(
  body_mass: wp.array2d(dtype=float), nbody: int, xipos_in: wp.array2d(dtype=wp.vec3), worldid: int
) -> wp.vec2:
  num = wp.vec3(0.0)
  den = float(0.0)
  mid = worldid % body_mass.shape[0]
  for b in range(nbody):
    mass = body_mass[mid, b]
    num += mass * xipos_in[worldid, b]
    den += mass
  return wp.vec2(num[0] / den, num[1] / den)


@wp.func
def _com_xy(
  body_mass: wp.array2d(dtype=float),
  nbody: int,
  qpos_in: wp.array2d(dtype=float),
  xipos_in: wp.array2d(dtype=wp.vec3),
  worldid: int,
  planar_xy: bool,
) -> wp.vec2:
  if planar_xy:
    return wp.vec2(qpos_in[worldid, 0], qpos_in[worldid, 1])
  return _mass_center(body_mass, nbody, xipos_in, worldid)


@wp.kernel
def evaluate_step(
  # Model:
  body_mass: wp.array2d(dtype=float),
  nbody: int,
  nq: int,
  nv: int,
  nu: int,
  # Env parameters:
  params: EnvParams,
  # Data in:
  qpos_in: wp.array2d(dtype=float),
  qvel_in: wp.array2d(dtype=float),
  qacc_in: wp.array2d(dtype=float),
  xpos_in: wp.array2d(dtype=wp.vec3),
  xipos_in: wp.array2d(dtype=wp.vec3),
  cfrc_ext_in: wp.array2d(dtype=wp.spatial_vector),
  nacon_in: wp.array(dtype=int),
  ncollision_in: wp.array(dtype=int),
  nefc_in: wp.array(dtype=int),
  overflow_in: wp.array(dtype=int),
  action_in: wp.array2d(dtype=float),
  episode_step_in: wp.array(dtype=int),
  # Data out:
  reward_out: wp.array(dtype=float),
  reward_forward_out: wp.array(dtype=float),
  reward_ctrl_out: wp.array(dtype=float),
  reward_contact_out: wp.array(dtype=float),
  reward_healthy_out: wp.array(dtype=float),
  xy_velocity_out: wp.array(dtype=wp.vec2),
  prev_xy_out: wp.array(dtype=wp.vec2),
  com_xy_out: wp.array(dtype=wp.vec2),
  final_com_xy_out: wp.array(dtype=wp.vec2),
  terminated_out: wp.array(dtype=wp.bool),
  truncated_out: wp.array(dtype=wp.bool),
  unstable_out: wp.array(dtype=wp.bool),
  done_out: wp.array(dtype=wp.bool),
  episode_step_out: wp.array(dtype=int),
  any_done_out: wp.array(dtype=wp.int32),
  overflow_seen_out: wp.array(dtype=int),
  peak_counts_out: wp.array(dtype=int),
):
  """Rewards, health, termination and the instability guard after the physics steps: a world whose
  state or action holds a NaN, an infinity or a value past INSTABILITY_LIMIT is flagged unstable,
  reported truncated, earns 0 and is reset (its reward is never non-finite).

  prev_xy_out is read (position before the step) and overwritten (position after it).
  peak_counts_out holds the running maxima of [nacon, ncollision, nefc].
  """
  worldid = wp.tid()

  # Instability guard: diverged worlds are reset and their transition is marked invalid.
  unstable = bool(False)
  finite = bool(True)
  for i in range(nq):
    x = qpos_in[worldid, i]
    finite = finite and wp.isfinite(x)
    unstable = unstable or _is_bad(x)
  for i in range(nv):
    x = qvel_in[worldid, i]
    finite = finite and wp.isfinite(x)
    unstable = unstable or _is_bad(x) or _is_bad(qacc_in[worldid, i])
  # An action entry that is NaN, infinite or past the limit (1e30: its square is inf in float32) is a
  # diverged world too: the ctrl cost would be NaN or -inf, and the clipped ctrl hide it from the state.
  for i in range(nu):
    unstable = unstable or _is_bad(action_in[worldid, i])

  # Health, as Gymnasium v5 defines it per env.
  healthy = bool(True)
  if params.require_finite:
    healthy = healthy and finite
  if params.z_index >= 0:
    z = qpos_in[worldid, params.z_index]
    healthy = healthy and _in_range(z, params.z_lo, params.z_hi, params.inclusive)
  if params.angle_index >= 0:
    angle = qpos_in[worldid, params.angle_index]
    healthy = healthy and _in_range(angle, params.angle_lo, params.angle_hi, params.inclusive)
  if params.state_start >= 0:
    # state_vector() = concat(qpos, qvel); entries from state_start on must lie in the range.
    for i in range(params.state_start, nq + nv):
      x = float(0.0)
      if i < nq:
        x = qpos_in[worldid, i]
      else:
        x = qvel_in[worldid, i - nq]
      healthy = healthy and _in_range(x, params.state_lo, params.state_hi, params.inclusive)

  # Task-reward terms.
  xy = _world_xy(body_mass, nbody, params, qpos_in, xpos_in, xipos_in, worldid)
  xy_velocity = (xy - prev_xy_out[worldid]) / params.dt
  ctrl_cost = float(0.0)
  for i in range(nu):
    a = action_in[worldid, i]
    ctrl_cost += a * a
  ctrl_cost *= params.ctrl_cost_weight
  contact_cost = float(0.0)
  if params.contact_cost_weight > 0.0:
    for b in range(nbody):
      f = cfrc_ext_in[worldid, b]
      for k in range(6):
        c = wp.clamp(f[k], -params.contact_force_clip, params.contact_force_clip)
        contact_cost += c * c
    contact_cost = wp.min(contact_cost * params.contact_cost_weight, params.contact_cost_max)
  survive = float(0.0)
  if healthy:
    survive = params.healthy_reward
  forward = params.forward_weight * xy_velocity[0]

  step = episode_step_in[worldid] + 1
  terminated = params.terminate_when_unhealthy and not healthy
  truncated = step >= params.max_episode_steps
  # Never a non-finite reward: a term that overflowed anyway is a diverged world's.
  unstable = unstable or not wp.isfinite(forward + survive - ctrl_cost - contact_cost)
  if unstable:
    # A diverged world carries no usable transition: report it as cut off, never as terminal.
    terminated = False
    truncated = True
    forward = 0.0
    ctrl_cost = 0.0
    contact_cost = 0.0
    survive = 0.0
    xy_velocity = wp.vec2(0.0)
  done = terminated or truncated

  reward_forward_out[worldid] = forward
  reward_ctrl_out[worldid] = -ctrl_cost
  reward_contact_out[worldid] = -contact_cost
  reward_healthy_out[worldid] = survive
  reward_out[worldid] = forward + survive - ctrl_cost - contact_cost
  xy_velocity_out[worldid] = xy_velocity
  prev_xy_out[worldid] = xy
  com = _com_xy(body_mass, nbody, qpos_in, xipos_in, worldid, params.planar_xy)
  if unstable:
    com = wp.vec2(0.0)  # a diverged world's x-y (a DIAYN+prior feature) must not poison a replay buffer
  com_xy_out[worldid] = com  # a reset below overwrites it for finished worlds
  final_com_xy_out[worldid] = com
  terminated_out[worldid] = terminated
  truncated_out[worldid] = truncated
  unstable_out[worldid] = unstable
  done_out[worldid] = done
  episode_step_out[worldid] = step
  if done:
    any_done_out[0] = 1

  # Overflow bookkeeping stays on the device; the host reads it every few hundred steps.
  overflow_seen_out[worldid] = overflow_seen_out[worldid] | overflow_in[worldid]
  wp.atomic_max(peak_counts_out, 2, nefc_in[worldid])
  if worldid == 0:
    wp.atomic_max(peak_counts_out, 0, nacon_in[0])
    wp.atomic_max(peak_counts_out, 1, ncollision_in[0])


@wp.kernel
def reset_worlds(
  # Model:
  qpos0: wp.array2d(dtype=float),
  nq: int,
  nv: int,
  nu: int,
  na: int,
  nbody: int,
  # Env parameters:
  params: EnvParams,
  # In:
  reset_in: wp.array(dtype=wp.bool),
  # Data out:
  rng_out: wp.array(dtype=wp.uint32),
  qpos_out: wp.array2d(dtype=float),
  qvel_out: wp.array2d(dtype=float),
  qacc_out: wp.array2d(dtype=float),
  qacc_warmstart_out: wp.array2d(dtype=float),
  qfrc_applied_out: wp.array2d(dtype=float),
  ctrl_out: wp.array2d(dtype=float),
  act_out: wp.array2d(dtype=float),
  act_dot_out: wp.array2d(dtype=float),
  xfrc_applied_out: wp.array2d(dtype=wp.spatial_vector),
  cfrc_ext_out: wp.array2d(dtype=wp.spatial_vector),
  qfrc_actuator_out: wp.array2d(dtype=float),
  time_out: wp.array(dtype=float),
  episode_step_out: wp.array(dtype=int),
):
  """Masked reset to qpos0 plus v5 reset noise; touches only worlds whose flag is set."""
  worldid = wp.tid()
  if not reset_in[worldid]:
    return
  state = rng_out[worldid]
  noise_scale = params.reset_noise_scale
  mid = worldid % qpos0.shape[0]
  for i in range(nq):
    qpos_out[worldid, i] = qpos0[mid, i] + noise_scale * (2.0 * wp.randf(state) - 1.0)
  for i in range(nv):
    if params.qvel_normal:
      qvel_out[worldid, i] = noise_scale * wp.randn(state)
    else:
      qvel_out[worldid, i] = noise_scale * (2.0 * wp.randf(state) - 1.0)
    qacc_out[worldid, i] = 0.0
    qacc_warmstart_out[worldid, i] = 0.0
    qfrc_applied_out[worldid, i] = 0.0
    qfrc_actuator_out[worldid, i] = 0.0
  for i in range(nu):
    ctrl_out[worldid, i] = 0.0
  for i in range(na):
    act_out[worldid, i] = 0.0
    act_dot_out[worldid, i] = 0.0
  for b in range(nbody):
    xfrc_applied_out[worldid, b] = wp.spatial_vector(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    cfrc_ext_out[worldid, b] = wp.spatial_vector(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
  time_out[worldid] = 0.0
  episode_step_out[worldid] = 0
  rng_out[worldid] = state


@wp.kernel
def after_reset(
  # Model:
  body_mass: wp.array2d(dtype=float),
  nbody: int,
  # Env parameters:
  params: EnvParams,
  # Data in:
  qpos_in: wp.array2d(dtype=float),
  xpos_in: wp.array2d(dtype=wp.vec3),
  xipos_in: wp.array2d(dtype=wp.vec3),
  reset_in: wp.array(dtype=wp.bool),
  # Data out:
  prev_xy_out: wp.array(dtype=wp.vec2),
  com_xy_out: wp.array(dtype=wp.vec2),
):
  """Reference positions of freshly reset worlds, read after their forward pass."""
  worldid = wp.tid()
  if not reset_in[worldid]:
    return
  prev_xy_out[worldid] = _world_xy(body_mass, nbody, params, qpos_in, xpos_in, xipos_in, worldid)
  com_xy_out[worldid] = _com_xy(body_mass, nbody, qpos_in, xipos_in, worldid, params.planar_xy)


@wp.func
def _obs_entry(
  source: int,
  a: int,
  b: int,
  worldid: int,
  qpos_in: wp.array2d(dtype=float),
  qvel_in: wp.array2d(dtype=float),
  cfrc_ext_in: wp.array2d(dtype=wp.spatial_vector),
  cinert_in: wp.array2d(dtype=wp.types.vector(length=10, dtype=float)),
  cvel_in: wp.array2d(dtype=wp.spatial_vector),
  qfrc_actuator_in: wp.array2d(dtype=float),
) -> float:
  if source == ObsSource.QPOS:
    return qpos_in[worldid, a]
  if source == ObsSource.QVEL:
    return qvel_in[worldid, a]
  if source == ObsSource.CFRC_EXT:
    return cfrc_ext_in[worldid, a][b]
  if source == ObsSource.CINERT:
    return cinert_in[worldid, a][b]
  if source == ObsSource.CVEL:
    return cvel_in[worldid, a][b]
  return qfrc_actuator_in[worldid, a]


@wp.kernel
def observe(
  # Observation layout (one row per entry):
  obs_source: wp.array(dtype=int),
  obs_index_a: wp.array(dtype=int),
  obs_index_b: wp.array(dtype=int),
  obs_clip: wp.array(dtype=float),
  # Data in:
  qpos_in: wp.array2d(dtype=float),
  qvel_in: wp.array2d(dtype=float),
  cfrc_ext_in: wp.array2d(dtype=wp.spatial_vector),
  cinert_in: wp.array2d(dtype=wp.types.vector(length=10, dtype=float)),
  cvel_in: wp.array2d(dtype=wp.spatial_vector),
  qfrc_actuator_in: wp.array2d(dtype=float),
  # In:
  use_mask: bool,
  mask_in: wp.array(dtype=wp.bool),
  fallback_in: wp.array2d(dtype=float),
  zero_unstable: bool,
  unstable_in: wp.array(dtype=wp.bool),
  # Data out:
  obs_out: wp.array2d(dtype=float),
):
  """obs[w] from the data; with use_mask, worlds outside the mask copy fallback[w] instead; with
  zero_unstable, diverged worlds observe zeros."""
  worldid, j = wp.tid()
  if use_mask:
    if not mask_in[worldid]:
      obs_out[worldid, j] = fallback_in[worldid, j]
      return
  if zero_unstable:
    if unstable_in[worldid]:
      # Finite but huge values (1e20: past the instability limit, inside the clip) would still turn
      # the losses of the rows that carry them, masked by a zero weight, into NaN.
      obs_out[worldid, j] = 0.0
      return
  x = _obs_entry(
    obs_source[j],
    obs_index_a[j],
    obs_index_b[j],
    worldid,
    qpos_in,
    qvel_in,
    cfrc_ext_in,
    cinert_in,
    cvel_in,
    qfrc_actuator_in,
  )
  if not wp.isfinite(x):
    x = 0.0  # a diverged world's terminal observation must not poison a replay buffer
  c = obs_clip[j]
  obs_out[worldid, j] = wp.clamp(x, -c, c)
