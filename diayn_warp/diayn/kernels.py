"""Warp kernels of DIAYN: skill resampling, the policy input, the pseudo-reward, replay sampling and Adam.

Skills are drawn from per-world uint32 RNG states on the device, so a captured graph keeps
drawing new skills on every replay.
"""

from __future__ import annotations

import warp as wp


@wp.kernel
def init_skill_rng(seed: int, rng_out: wp.array(dtype=wp.uint32)):
  worldid = wp.tid()
  # Offset the stream so skill draws never coincide with the env's reset-noise draws.
  rng_out[worldid] = wp.rand_init(seed, worldid + 1000003)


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
def scatter_replay_rows(
  # In:
  capacity: wp.int64,
  ptr_in: wp.array(dtype=wp.int64),
  rows_in: wp.array2d(dtype=float),
  skills_in: wp.array(dtype=wp.int32),
  # Out:
  rows_out: wp.array2d(dtype=float),
  skills_out: wp.array(dtype=wp.int64),
):
  """Row r of a written batch goes to replay row (ptr + r) mod capacity, all columns and the skill in
  one pass (the ring's write; advance_replay moves ptr afterwards)."""
  r, col = wp.tid()
  dst = (ptr_in[0] + wp.int64(r)) % capacity
  rows_out[dst, col] = rows_in[r, col]
  if col == 0:
    skills_out[dst] = wp.int64(skills_in[r])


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
  # which made this step ~3x slower on an H200: 55.1 vs 19.3 us (docs/benchmarks.md).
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
