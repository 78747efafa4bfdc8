"""Networks: MLP trunks, the tanh-Gaussian skill-conditioned actor, twin Q critics, discriminator."""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import nn

# Rows of 16 bytes in bf16: cuBLAS's fast kernels need aligned leading dimensions, and a 67-wide
# input (17 obs + 50 skills) or 73-wide critic input sent each first layer to its slow unaligned ones.
_ALIGN = 8


def _align_pad(width: int, x: torch.Tensor, align: bool | None) -> int:
  """Zero features to append to a `width`-wide input: on CUDA (or when `align` says so), up to a
  multiple of 8; none on the CPU, in ONNX export and for aligned widths."""
  pad = -width % _ALIGN
  return pad if pad and (x.is_cuda if align is None else align) else 0


def _align_outputs(x: torch.Tensor, align: bool | None) -> bool:
  """Whether a narrow output layer (a policy's heads, the discriminator's logits) is widened to a
  multiple of 8 as well: inside torch.compile on CUDA, where the weight's padding fuses into its
  bf16 cast; eagerly the padding and the slice would each cost a kernel more than they save."""
  return (x.is_cuda and torch.compiler.is_compiling()) if align is None else align


def merging_aligns(width: int, element_size: int) -> bool:
  """Whether two `width`-wide outputs side by side have 16-byte rows where one alone has not."""
  per_16_bytes = 16 // element_size
  return width % per_16_bytes != 0 and 2 * width % per_16_bytes == 0


def _merge_heads(h: torch.Tensor, width: int) -> bool:
  """Whether the actor's two heads run as one product: when acting on CUDA (no autograd) and that
  aligns their rows. 6-wide float32 heads took cuBLAS's unaligned kernels, 12 us each at 16384
  rows; one 12-wide product is aligned, for two small concatenations of the weights."""
  return h.is_cuda and not torch.is_grad_enabled() and merging_aligns(width, h.element_size())


def _fuses_relu(x: torch.Tensor) -> bool:
  """Whether a Linear + ReLU runs as one product with a bias-ReLU epilogue: when acting on CUDA (no
  autograd, no autocast, not compiled). 16384 x 256 float32 activations took a 7.7 us ReLU kernel
  per layer of a collection step on an H100, a pass over memory that the product's epilogue does
  while its outputs are in registers."""
  return (
    x.is_cuda
    and x.dim() == 2
    and not torch.is_grad_enabled()
    and not torch.is_autocast_enabled(x.device.type)
    and not torch.compiler.is_compiling()
  )


def _linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, relu: bool) -> torch.Tensor:
  if relu and bias is not None and _fuses_relu(x):
    return torch._addmm_activation(bias, x, weight.t())  # cuBLASLt's RELU_BIAS epilogue
  y = nn.functional.linear(x, weight, bias)
  return torch.relu(y) if relu else y


def aligned_linear(
  x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, align: bool | None = None, relu: bool = False
) -> torch.Tensor:
  """x @ weight.T + bias (then a ReLU, with `relu`) through cuBLAS's aligned kernels: the input's
  features (on CUDA) and the outputs (when compiled) zero-padded to multiples of 8, with zero
  weights alike; the same product."""
  out_features, in_features = weight.shape
  pad_in = _align_pad(in_features, x, align)
  pad_out = _align_pad(out_features, x, True) if _align_outputs(x, align) else 0
  if not (pad_in or pad_out):
    return _linear(x, weight, bias, relu)
  x = nn.functional.pad(x, (0, pad_in)) if pad_in else x
  bias = nn.functional.pad(bias, (0, pad_out)) if bias is not None else None
  y = _linear(x, nn.functional.pad(weight, (0, pad_in, 0, pad_out)), bias, relu)
  return y[..., :out_features] if pad_out else y


class AlignedLinear(nn.Linear):
  """nn.Linear computed by `aligned_linear`: the same product and the same parameters (state
  dicts, bundles unchanged) through aligned matrix kernels."""

  align: bool | None = None  # None: pad on CUDA only; True / False force it (tests)

  def forward(self, x: torch.Tensor) -> torch.Tensor:
    return aligned_linear(x, self.weight, self.bias, self.align)


class Trunk(nn.Sequential):
  """Linear + ReLU layers (nn.Sequential's modules and state dict); when acting on CUDA, each pair
  is one product whose epilogue applies the bias and the ReLU (`_fuses_relu`)."""

  def forward(self, x: torch.Tensor) -> torch.Tensor:
    if not _fuses_relu(x):
      return super().forward(x)
    layers, i = list(self), 0
    while i < len(layers):
      layer = layers[i]
      if isinstance(layer, nn.Linear) and i + 1 < len(layers) and isinstance(layers[i + 1], nn.ReLU):
        x = aligned_linear(x, layer.weight, layer.bias, getattr(layer, "align", False), relu=True)
        i += 2
      else:  # a slice of a trunk may start with its ReLU
        x = layer(x)
        i += 1
    return x


def trunk(in_dim: int, hidden: tuple[int, ...]) -> Trunk:
  """Linear + ReLU layers of the given widths (the first one's input aligned on CUDA; the hidden
  widths are left as they are)."""
  layers: list[nn.Module] = []
  for i, width in enumerate(hidden):
    layers += [(AlignedLinear if i == 0 else nn.Linear)(in_dim, width), nn.ReLU()]
    in_dim = width
  return Trunk(*layers)


def mlp(in_dim: int, hidden: tuple[int, ...], out_dim: int) -> nn.Sequential:
  """A trunk and a linear output layer, aligned like the first (50 logits are 100 bytes a row)."""
  return nn.Sequential(*trunk(in_dim, hidden), AlignedLinear(hidden[-1] if hidden else in_dim, out_dim))


class Actor(nn.Module):
  """pi(a | s, z): tanh-squashed Gaussian, scaled to the action bounds. With `normalize_obs` (the
  width of s in the input [s, one_hot(z)]), s is standardized by running statistics that the
  collection moves (`observe`): buffers, so checkpoints, the ONNX graph and the bundle carry them."""

  STATS_RATE = 0.001  # per collection step of every world: slow, so the input drifts under the update gently
  VAR_EPS = 1e-8  # as the discriminator's (skill_library/weights.py mirrors it)

  def __init__(
    self, in_dim: int, act_dim: int, hidden, action_low, action_high, log_std_range=(-5.0, 2.0), normalize_obs: int = 0
  ):
    super().__init__()
    self.normalize_obs = normalize_obs
    if normalize_obs:
      self.register_buffer("obs_mean", torch.zeros(normalize_obs))
      self.register_buffer("obs_var", torch.ones(normalize_obs))
      self.register_buffer("obs_seen", torch.zeros((), dtype=torch.bool))
    self.trunk = trunk(in_dim, hidden)
    self.mean = nn.Linear(hidden[-1], act_dim)
    self.log_std = nn.Linear(hidden[-1], act_dim)
    low, high = torch.as_tensor(action_low, dtype=torch.float32), torch.as_tensor(action_high, dtype=torch.float32)
    self.register_buffer("action_scale", (high - low) / 2)
    self.register_buffer("action_bias", (high + low) / 2)
    self.log_std_min, self.log_std_max = log_std_range

  def squash_log_std(self, raw: torch.Tensor) -> torch.Tensor:
    """Smoothly squash the log-std head into its range (keeps gradients alive at the bounds)."""
    # min + (max - min) * (tanh + 1) / 2, written as one affine map (fewer nodes in the ONNX graph)
    half_range = 0.5 * (self.log_std_max - self.log_std_min)
    return torch.tanh(raw) * half_range + (self.log_std_min + half_range)

  align: bool | None = None  # as AlignedLinear (True / False force the merged heads; tests)

  def raw_heads(self, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The mean and the log-std head before `squash_log_std`."""
    if not _align_outputs(h, self.align) and not _merge_heads(h, self.mean.out_features):
      return self.mean(h), self.log_std(h)
    # Both heads as one product: compiled on CUDA, 2 x act_dim outputs padded to a multiple of 8;
    # acting on CUDA, merged where that alone aligns the rows (6-wide heads sent each of their
    # products to cuBLAS's slow unaligned kernels).
    weight = torch.cat([self.mean.weight, self.log_std.weight])
    bias = torch.cat([self.mean.bias, self.log_std.bias])
    return aligned_linear(h, weight, bias, self.align).split(self.mean.out_features, dim=-1)

  def heads(self, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    mean, raw_log_std = self.raw_heads(h)
    return mean, self.squash_log_std(raw_log_std)

  def standardize(self, x: torch.Tensor) -> torch.Tensor:
    """The policy input with its observation part standardized (unchanged unless normalize_obs)."""
    if not self.normalize_obs:
      return x
    n = self.normalize_obs
    obs = (x[:, :n] - self.obs_mean.to(x.dtype)) * torch.rsqrt(self.obs_var + self.VAR_EPS).to(x.dtype)
    return torch.cat([obs, x[:, n:]], dim=-1)

  def features(self, x: torch.Tensor) -> torch.Tensor:
    """The trunk's output for the policy input x = [s, one_hot(z)]."""
    return self.trunk(self.standardize(x))

  @torch.no_grad()
  def observe(self, obs: torch.Tensor) -> None:
    """Moves the running mean and variance of s towards those of a collection step's rows (the first
    step's are taken whole); in place on the device, so it can be captured. No-op unless normalize_obs."""
    if not self.normalize_obs:
      return
    obs = obs.float()
    mean, var = obs.mean(0), obs.var(0, unbiased=False)
    rate = torch.where(self.obs_seen, self.STATS_RATE, 1.0)
    self.obs_mean.lerp_(mean, rate)
    self.obs_var.lerp_(var, rate)
    self.obs_seen.fill_(True)

  def distribution_params(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    return self.heads(self.features(x))

  def sample(self, x: torch.Tensor, noise: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Reparameterised action and its log-probability (from the pre-tanh sample).

    `noise` (standard normal, [batch, act_dim]) replaces the fresh draw, for reproducible checks.
    The density is computed in float32 even when the trunk ran in bfloat16.
    """
    mean, log_std = (t.float() for t in self.distribution_params(x))
    std = log_std.exp()
    u = mean + std * (torch.randn_like(mean) if noise is None else noise)
    # log N(u; mean, std) minus the log-det of a = scale * tanh(u) + bias
    log_prob = (-0.5 * ((u - mean) / std) ** 2 - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
    log_prob = log_prob - (2 * (math.log(2) - u - nn.functional.softplus(-2 * u))).sum(-1)
    log_prob = log_prob - torch.log(self.action_scale).sum()
    return torch.tanh(u) * self.action_scale + self.action_bias, log_prob

  def sample_action(self, x: torch.Tensor) -> torch.Tensor:
    """A draw of `sample` without its log-probability (acting needs none), with the same random draw
    from torch's generator. (The trainer's collection draws in a Warp kernel instead: ActionSampler.)"""
    mean, log_std = (t.float() for t in self.distribution_params(x))
    u = mean + log_std.exp() * torch.randn_like(mean)
    return torch.tanh(u) * self.action_scale + self.action_bias

  def deterministic(self, x: torch.Tensor) -> torch.Tensor:
    mean, _ = self.distribution_params(x)
    return torch.tanh(mean.float()) * self.action_scale + self.action_bias

  def forward(self, x: torch.Tensor) -> torch.Tensor:
    return self.deterministic(x)


class TwinQ(nn.Module):
  """Two independent Q(s, z, a) networks evaluated as one batched matmul per layer.

  Layer i holds both critics' weights stacked, `weight_i` [2, in, out] and `bias_i` [2, 1, out]:
  one kernel per layer instead of two halves the critic launches of an update (the update's pace
  is set by its kernel count on the GPU). Each slice is initialised like nn.Linear. With
  `layer_norm`, each hidden layer's pre-activations are standardized over its width before the ReLU
  (no learnt gain or shift, so the parameters are the same either way).
  """

  def __init__(self, in_dim: int, act_dim: int, hidden, layer_norm: bool = False):
    super().__init__()
    widths = [in_dim + act_dim, *hidden, 1]
    self.num_layers = len(widths) - 1
    self.layer_norm = layer_norm
    for i, (fan_in, fan_out) in enumerate(zip(widths[:-1], widths[1:])):
      bound = 1 / math.sqrt(fan_in)
      self.register_parameter(f"weight_{i}", nn.Parameter(torch.empty(2, fan_in, fan_out).uniform_(-bound, bound)))
      self.register_parameter(f"bias_{i}", nn.Parameter(torch.empty(2, 1, fan_out).uniform_(-bound, bound)))

  def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
    upgrade_twin_q_state(state_dict, prefix)
    super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

  align: bool | None = None  # as AlignedLinear: the input padded to a multiple of 8 on CUDA

  def forward(self, x: torch.Tensor, a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    weights = [getattr(self, f"weight_{i}") for i in range(self.num_layers)]
    biases = [getattr(self, f"bias_{i}") for i in range(self.num_layers)]
    parts = [x, a.to(x.dtype)]
    pad = _align_pad(weights[0].shape[1], x, self.align)
    if pad:  # zero features and zero weight rows: the same product through aligned kernels
      parts.append(x.new_zeros(x.shape[0], pad))
      weights[0] = nn.functional.pad(weights[0], (0, 0, 0, pad))
    h = torch.cat(parts, dim=-1).expand(2, -1, -1)
    for weight, bias in zip(weights[:-1], biases[:-1]):
      # bmm then the bias, not baddbmm: baddbmm first copies the broadcast bias into its output
      # (a full [2, batch, width] pass per layer on CUDA); an add fuses into the ReLU when compiled.
      # The bias in the product's dtype (bf16 under autocast), as nn.Linear adds it: in the input's
      # (float32) it would promote every activation to float32, for the next product to cast back.
      h = torch.bmm(h, weight)
      h = h + bias.to(h.dtype)  # the product's dtype: h is the product here
      if self.layer_norm:
        h = nn.functional.layer_norm(h, h.shape[-1:])
      h = torch.relu(h)
    weight, bias = weights[-1], biases[-1]
    if torch.compiler.is_compiling():
      # The 1-wide output as a float32 dot product per row: compiled (on any device), it fuses into
      # the last ReLU's kernel and its gradients into the ReLU's backward; as a product it took
      # unaligned matrix kernels (one of them 1-deep) of ~13 us each at batch 8192 on an H100.
      # Under bf16 the Q values are thus float32, not rounded to bf16 as the eager product's.
      q = (h.float() * weight.float().transpose(1, 2)).sum(-1) + bias.float()[:, :, 0]
    else:
      q = torch.bmm(h, weight)
      q = (q + bias.to(q.dtype)).squeeze(-1).float()
    return q[0], q[1]


def upgrade_twin_q_state(state: dict, prefix: str = "") -> None:
  """Rewrite, in place, a TwinQ state saved before the critics were stacked (bundle schema 1,
  and checkpoints of that time: `q1.{0,2,4}.weight` [out, in] and `.bias`, same for q2)."""
  i = 0
  while f"{prefix}q1.{2 * i}.weight" in state:
    w = [state.pop(f"{prefix}q{j}.{2 * i}.weight") for j in (1, 2)]
    b = [state.pop(f"{prefix}q{j}.{2 * i}.bias") for j in (1, 2)]
    state[f"{prefix}weight_{i}"] = torch.stack([m.T for m in w])
    state[f"{prefix}bias_{i}"] = torch.stack(b)[:, None, :]
    i += 1


def upgrade_twin_q_adam_state(state: dict) -> dict:
  """The same rewrite for a critic Adam state_dict: per-parameter moments of the two critics'
  Linear layers (q1 weight, bias, ..., then q2) become those of the stacked parameters."""
  params = state["param_groups"][0]["params"]
  if len(state["param_groups"]) != 1 or len(params) % 4:
    raise ValueError("critic optimizer state: neither the stacked nor the per-critic layout")
  layers = len(params) // 4
  old = [state["state"].get(p, {}) for p in params]  # q1 (w, b) x layers, then q2 (w, b) x layers
  new_state = {}
  for i in range(layers):
    for kind in (0, 1):  # weight, bias
      s1, s2 = old[2 * i + kind], old[2 * layers + 2 * i + kind]
      if not s1:
        continue
      step = s1["step"]
      entry = {"step": step.clone() if torch.is_tensor(step) else step}
      for key in ("exp_avg", "exp_avg_sq"):
        entry[key] = torch.stack([s1[key].T, s2[key].T]) if kind == 0 else torch.stack([s1[key], s2[key]])[:, None, :]
      new_state[2 * i + kind] = entry
  group = dict(state["param_groups"][0], params=list(range(2 * layers)))
  return {"state": new_state, "param_groups": [group]}


class Discriminator(nn.Module):
  """q(z | features): logits over the K skills; with `normalize`, of the features standardized by
  running statistics (buffers, so the exported graph and the bundle's weights carry them)."""

  STATS_RATE = 0.01  # per update: the statistics follow features that spread as skills learn to move
  VAR_EPS = 1e-8  # small: features of 1 cm spread stay unit-scale (skill_library/weights.py mirrors it)

  def __init__(self, feat_dim: int, num_skills: int, hidden, normalize: bool = False):
    super().__init__()
    self.net = mlp(feat_dim, hidden, num_skills)
    self.normalize = normalize
    # Called with the batch's first two moments [2, feat_dim] to change in place: distributed
    # training averages them over the processes, whose statistics then stay alike.
    self.stats_hook: Callable[[torch.Tensor], None] | None = None
    if normalize:
      self.register_buffer("feature_mean", torch.zeros(feat_dim))
      self.register_buffer("feature_var", torch.ones(feat_dim))

  def forward(self, features: torch.Tensor) -> torch.Tensor:
    if self.normalize:
      features = (features - self.feature_mean) * torch.rsqrt(self.feature_var + self.VAR_EPS)
    return self.net(features)

  @torch.no_grad()
  def observe(self, features: torch.Tensor, weights: torch.Tensor) -> None:
    """Moves the running mean and variance towards a batch's (weights: the update's masked-mean
    weights, summing to 1); in place on the device, so it can be captured. No-op unless normalize."""
    if not self.normalize:
      return
    w = weights[:, None].to(self.feature_mean.dtype)
    mean = (features.float() * w).sum(0)
    var = ((features.float() - mean) ** 2 * w).sum(0)
    if self.stats_hook is not None:  # the mean and variance of every process's batch together
      # Moments about the running mean (alike on every process): small once it follows the
      # features, so the variance is no difference of two large numbers.
      shift = mean - self.feature_mean
      moments = torch.stack([shift, var + shift * shift])
      self.stats_hook(moments)
      mean, var = self.feature_mean + moments[0], (moments[1] - moments[0] * moments[0]).clamp_min(0.0)
    self.feature_mean.lerp_(mean, self.STATS_RATE)
    self.feature_var.lerp_(var, self.STATS_RATE)
