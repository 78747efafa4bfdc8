"""Warp kernels of DIAYN: skill resampling, the policy input, the pseudo-reward, replay sampling and Adam.

Skills are drawn from per-world uint32 RNG states on the device, so a captured graph keeps
drawing new skills on every replay.
"""

from __future__ import annotations

import warp as wp

# No kernel here is differentiated: skip generating adjoint code (as mujoco_warp does), a shorter build.
wp.set_module_options({"enable_backward": False})


# Offsets of the per-world streams, so skill and action draws never coincide with each other's or
# with the env's reset-noise draws (stream 0).
SKILL_STREAM = 1000003
ACTION_STREAM = 2000003


@wp.kernel
def init_world_rng(seed: int, stream: int, rng_out: wp.array(dtype=wp.uint32)):
  worldid = wp.tid()
  rng_out[worldid] = wp.rand_init(seed, worldid + stream)


@wp.kernel
def resample_skills(
  # Params:
  num_skills: int,
  # In:
  done_in: wp.array(dtype=wp.bool),
  # Data out:
  rng_out: wp.array(dtype=wp.uint32),
  skill_out: wp.array(dtype=wp.int32),
):
  """z ~ Uniform{0..K-1} for every world whose episode just started."""
  worldid = wp.tid()
  if not done_in[worldid]:
    return
  state = rng_out[worldid]
  skill_out[worldid] = wp.int32(wp.randi(state, 0, num_skills))
  rng_out[worldid] = state


@wp.kernel
def write_policy_input(
  # Params:
  obs_dim: int,
  # In:
  obs_in: wp.array2d(dtype=float),
  skill_in: wp.array(dtype=wp.int32),
  # Out:
  policy_obs_out: wp.array2d(dtype=float),
):
  """policy_obs[w] = concat(obs[w], one_hot(z_w))."""
  worldid, j = wp.tid()
  if j < obs_dim:
    policy_obs_out[worldid, j] = obs_in[worldid, j]
  elif j - obs_dim == skill_in[worldid]:
    policy_obs_out[worldid, j] = 1.0
  else:
    policy_obs_out[worldid, j] = 0.0


@wp.kernel
def sample_actions(
  # Params:
  log_std_min: float,
  log_std_max: float,
  # In:
  mean_in: wp.array2d(dtype=float),
  raw_log_std_in: wp.array2d(dtype=float),
  action_scale_in: wp.array(dtype=float),
  action_bias_in: wp.array(dtype=float),
  # Data out:
  rng_out: wp.array(dtype=wp.uint32),
  action_out: wp.array2d(dtype=float),
):
  """a = tanh(mean + exp(log_std) * eps) * scale + bias, eps ~ N(0, 1), for every action of a world:
  the actor's `sample_action` after its heads, with the log-std head squashed as in
  `Actor.squash_log_std`. One kernel, where torch took eleven (of ~2 us each on an H100 at
  16384 worlds, most of it launch gaps)."""
  worldid = wp.tid()
  state = rng_out[worldid]
  half_range = 0.5 * (log_std_max - log_std_min)
  for j in range(mean_in.shape[1]):
    log_std = wp.tanh(raw_log_std_in[worldid, j]) * half_range + (log_std_min + half_range)
    # eps by the inverse CDF of a uniform on (0, 1) (randf's 2**24 steps, offset half a step): wp.randn's
    # Box-Muller cosine compiles the slow path of CUDA's trig argument reduction into local memory.
    eps = wp.sqrt(2.0) * wp.erfinv(2.0 * (wp.randf(state) + 2.98023224e-08) - 1.0)
    u = mean_in[worldid, j] + wp.exp(log_std) * eps
    action_out[worldid, j] = wp.tanh(u) * action_scale_in[j] + action_bias_in[j]
  rng_out[worldid] = state


@wp.kernel
def diayn_reward(
  # Params:
  num_skills: int,
  log_p_z: float,
  # In:
  logits_in: wp.array2d(dtype=float),
  skill_in: wp.array(dtype=wp.int64),
  # Out:
  reward_out: wp.array(dtype=float),
):
  """r = log q(z|x) - log p(z), with log q the log-softmax of the discriminator's logits at z.

  The exponentials are float32 and their sum float64: closer to a float64 log-softmax than torch's
  float32 one. (Float64 exponentials, ~100 instructions each, made this kernel 11.6 us at batch 8192
  on an H100, on the critic's path.)
  """
  row = wp.tid()
  peak = logits_in[row, 0]
  for k in range(1, num_skills):
    peak = wp.max(peak, logits_in[row, k])
  total = wp.float64(0.0)
  for k in range(num_skills):
    total += wp.float64(wp.exp(logits_in[row, k] - peak))
  z = int(skill_in[row])
  reward_out[row] = float(wp.float64(logits_in[row, z] - peak) - wp.log(total) - wp.float64(log_p_z))


@wp.kernel
def gather_replay_rows(
  # In:
  draw_in: wp.array(dtype=wp.int64),
  size_in: wp.array(dtype=wp.int64),
  rows_in: wp.array2d(dtype=float),
  skills_in: wp.array(dtype=wp.int64),
  # Out:
  rows_out: wp.array2d(dtype=float),
  skills_out: wp.array(dtype=wp.int64),
):
  """Batch row r is replay row draw_r mod size, draw_r uniform on [0, 2**62): a uniform draw from
  the filled part (bias below size / 2**62), all columns and the skill in one pass. A float32 u in
  [0, 1) holds only 2**24 values, which reached at most 16.8 M rows and drew each unevenly."""
  r, col = wp.tid()
  size = size_in[0]
  src = wp.int64(0)  # row 0 while empty
  if size > wp.int64(0):
    src = draw_in[r] % size
  rows_out[r, col] = rows_in[src, col]
  if col == 0:
    skills_out[r] = skills_in[src]


@wp.kernel
def gather_replay_chains(
  # Params:
  capacity: wp.int64,
  stride: wp.int64,
  min_age: wp.int64,
  # In:
  draw_in: wp.array(dtype=wp.int64),
  size_in: wp.array(dtype=wp.int64),
  ptr_in: wp.array(dtype=wp.int64),
  rows_in: wp.array2d(dtype=float),
  skills_in: wp.array(dtype=wp.int64),
  # Out:
  rows_out: wp.array3d(dtype=float),
  skills_out: wp.array(dtype=wp.int64),
):
  """rows_out[k, r] is the replay row written k steps after batch row r's, `stride` rows later in
  the ring (the runner writes one row per world per step), and skills_out[r] row r's skill.

  Batch row r is the row of age min_age + draw_r mod (size - min_age), age counting the rows
  written after it: a uniform draw from the rows whose min_age = (n - 1) stride successors are
  written. Ring row 0 while too few rows are."""
  k, r, col = wp.tid()
  span = size_in[0] - min_age
  src = wp.int64(0)
  if span > wp.int64(0):
    age = min_age + draw_in[r] % span - wp.int64(k) * stride  # >= 0: a written row
    src = ptr_in[0] - wp.int64(1) - age
    if src < wp.int64(0):  # age < size <= capacity: one wrap at most
      src += capacity
  rows_out[k, r, col] = rows_in[src, col]
  if k == 0 and col == 0:
    skills_out[r] = skills_in[src]


@wp.kernel
def scatter_transitions(
  # In:
  capacity: wp.int64,
  ptr_in: wp.array(dtype=wp.int64),
  obs_in: wp.array2d(dtype=float),
  next_obs_in: wp.array2d(dtype=float),
  feat_in: wp.array2d(dtype=float),
  next_feat_in: wp.array2d(dtype=float),
  action_in: wp.array2d(dtype=float),
  terminated_in: wp.array(dtype=wp.bool),
  truncated_in: wp.array(dtype=wp.bool),
  valid_in: wp.array(dtype=wp.bool),
  reward_in: wp.array(dtype=float),
  skill_in: wp.array(dtype=wp.int32),
  # Out:
  rows_out: wp.array2d(dtype=float),
  skills_out: wp.array(dtype=wp.int64),
):
  """Transition r goes to replay row (ptr + r) mod capacity, read from its columns where they lie:
  [obs | next_obs | feat | next_feat | action | terminated | truncated | valid | reward (when
  reward_in has rows)], flags as 0 / 1, and the skill. One kernel per write: packing the columns
  first took a cat and a conversion per flag, 6 kernels more per collection step."""
  r, col = wp.tid()
  dst = ptr_in[0] + wp.int64(r)
  if dst >= capacity:  # ptr < capacity and r < rows <= capacity: one wrap at most (an int64 % costs ~40 instructions)
    dst -= capacity
  if col == 0:
    skills_out[dst] = wp.int64(skill_in[r])
  # Where each column block ends
  obs_end = obs_in.shape[1]
  next_obs_end = obs_end + next_obs_in.shape[1]
  feat_end = next_obs_end + feat_in.shape[1]
  next_feat_end = feat_end + next_feat_in.shape[1]
  action_end = next_feat_end + action_in.shape[1]
  value = float(0.0)
  if col < obs_end:
    value = obs_in[r, col]
  elif col < next_obs_end:
    value = next_obs_in[r, col - obs_end]
  elif col < feat_end:
    value = feat_in[r, col - next_obs_end]
  elif col < next_feat_end:
    value = next_feat_in[r, col - feat_end]
  elif col < action_end:
    value = action_in[r, col - next_feat_end]
  elif col == action_end:
    value = wp.where(terminated_in[r], 1.0, 0.0)
  elif col == action_end + 1:
    value = wp.where(truncated_in[r], 1.0, 0.0)
  elif col == action_end + 2:
    value = wp.where(valid_in[r], 1.0, 0.0)
  else:
    value = reward_in[r]
  rows_out[dst, col] = value


@wp.kernel
def advance_replay(
  # In:
  rows: wp.int64,
  capacity: wp.int64,
  # Out:
  ptr_out: wp.array(dtype=wp.int64),
  size_out: wp.array(dtype=wp.int64),
):
  """The write position and fill level after `rows` rows were written (one thread)."""
  ptr_out[0] = (ptr_out[0] + rows) % capacity
  size_out[0] = wp.min(size_out[0] + rows, capacity)


@wp.kernel
def adam_coefficients(
  # Params:
  lr: float,
  beta1: float,
  beta2: float,
  # Data out:
  step_out: wp.array(dtype=float),
  coef_out: wp.array(dtype=float),
):
  """step += 1; coef = (lr / (1 - beta1^step), 1 / sqrt(1 - beta2^step)): Adam's bias corrections,
  computed once per step on the device (the step count lives there, so a captured graph advances it)."""
  t = step_out[0] + 1.0
  step_out[0] = t
  # in float64, as torch's fused Adam does: 1 - beta2^t is small in the first steps
  t64 = wp.float64(t)
  coef_out[0] = float(wp.float64(lr) / (wp.float64(1.0) - wp.pow(wp.float64(beta1), t64)))
  coef_out[1] = float(wp.float64(1.0) / wp.sqrt(wp.float64(1.0) - wp.pow(wp.float64(beta2), t64)))


# Gradients a flat Adam step reads in place, one per parameter: their addresses travel in the
# launch's arguments (a captured graph keeps them, as it keeps the graph's own allocations).
ADAM_GRAD_SEGMENTS = 16
adam_grad_ptrs = wp.types.vector(length=ADAM_GRAD_SEGMENTS, dtype=wp.uint64)
adam_grad_ints = wp.types.vector(length=ADAM_GRAD_SEGMENTS, dtype=wp.int32)


@wp.kernel
def adam_update(
  # Params:
  beta1: float,
  beta2: float,
  eps: float,
  tau: float,
  num_segments: int,
  grad_ptr: adam_grad_ptrs,
  grad_start: adam_grad_ints,
  grad_size: adam_grad_ints,
  # In:
  coef_in: wp.array(dtype=float),
  # Data out:
  param_out: wp.array(dtype=float),
  exp_avg_out: wp.array(dtype=float),
  exp_avg_sq_out: wp.array(dtype=float),
  target_out: wp.array(dtype=float),
):
  """One Adam step of one element of a flat parameter buffer (torch.optim.Adam's update), and with
  tau > 0 the target's Polyak average toward the stepped element (torch's lerp for tau < 0.5).

  The element's gradient is read where autograd left it: segment k (a parameter) starts at
  grad_start[k] of the buffer and has grad_size[k] gradient elements at grad_ptr[k] (0: no
  gradient); the alignment padding after each has none.
  """
  i = wp.tid()
  # Unrolled with constant indices: a vector indexed by a loop variable spills to local memory,
  # which made this step ~3x slower on an H200: 55.1 vs 19.3 us.
  ptr = grad_ptr[0]
  start = grad_start[0]
  size = grad_size[0]
  for k in range(1, wp.static(ADAM_GRAD_SEGMENTS)):
    if k < num_segments and i >= grad_start[k]:
      ptr = grad_ptr[k]
      start = grad_start[k]
      size = grad_size[k]
  local = i - start
  g = float(0.0)
  if local < size and ptr != wp.uint64(0):
    grad = wp.array(ptr=ptr, shape=(size,), dtype=float)
    g = grad[local]
  m = beta1 * exp_avg_out[i] + (1.0 - beta1) * g
  v = beta2 * exp_avg_sq_out[i] + (1.0 - beta2) * g * g
  exp_avg_out[i] = m
  exp_avg_sq_out[i] = v
  p = param_out[i] - coef_in[0] * m / (wp.sqrt(v) * coef_in[1] + eps)
  param_out[i] = p
  if tau > 0.0:
    target = target_out[i]
    target_out[i] = target + tau * (p - target)
