"""Configuration of the DIAYN algorithm: SAC and the discriminator."""

from __future__ import annotations

import dataclasses
import math
from typing import Annotated, Literal, get_args

from diayn_warp.checks import Limit, check_integers, check_limits, flag

FINITE_POSITIVE = Limit(low=0, low_open=True, finite=True)
UpdateOrder = Literal["simultaneous", "sequential"]
UPDATE_ORDERS: tuple[str, ...] = get_args(UpdateOrder)
DiscriminatorInput = Literal["obs", "xy", "indices"]
DiscriminatorOn = Literal["next_state", "state"]


@dataclasses.dataclass
class SACConfig:
  """Soft actor-critic, skill-conditioned (paper defaults unless noted)."""

  hidden: tuple[int, ...] = (300, 300)
  """Hidden layer widths of actor and critics (paper: 2 x 300)."""
  lr: Annotated[float, FINITE_POSITIVE] = 3e-4
  """Adam learning rate of actor, critics and alpha."""
  gamma: Annotated[float, Limit(low=0, high=1, high_open=True)] = 0.99
  """Discount factor."""
  n_step: Annotated[int, Limit(low=1)] = 1
  """Transitions in the critic's target (n-step returns, as in FastTD3): the discounted rewards of a world's next n steps, cut short at its episode's end, then the target critic's soft value; 1: one-step SAC (the paper's). Updates begin once the buffer holds --batch-size rows whose n - 1 next steps are in."""
  tau: Annotated[float, Limit(low=0, high=1, low_open=True)] = 0.01
  """Polyak rate of the target critics."""
  alpha: Annotated[float, FINITE_POSITIVE] = 0.1
  """Entropy scale (paper: 0.1; ablations 0.01, 1, 10); the initial value when auto-tuned."""
  autotune_alpha: bool = False
  """Tune alpha towards a target entropy instead of keeping it fixed."""
  target_entropy: float | None = None
  """Target entropy when auto-tuning; default: -act_dim."""
  log_std_min: float = -5.0
  """Lower end of the policy's log-std range (the network's output is squashed into it by tanh, as in CleanRL)."""
  log_std_max: float = 2.0
  """Upper end of the policy's log-std range (tanh-squashed, see --sac.log-std-min)."""
  normalize_obs: bool = False
  """Standardize the observation part of the policy's input by running statistics of the collected observations (the critics see it raw): entries that grow without bound, such as the x-y position --include-xy keeps, come in at unit scale. Not with torchrun yet."""
  critic_layer_norm: bool = False
  """Standardize each hidden layer of the critics over its width before the ReLU (LayerNorm without gain or shift), as large-batch parallel off-policy recipes do to keep high update-to-data ratios stable."""
  update_order: UpdateOrder = "simultaneous"
  """simultaneous: all losses of an update read the same weights, as in the paper's code (on CUDA: parallel streams); sequential: the actor's loss sees the critic just stepped (CleanRL)."""

  def validate(self) -> None:
    _widths("sac.hidden", self.hidden)
    check_integers(self, "sac.", ValueError)  # with the other sac. checks' errors
    check_limits(self, "sac.")
    for name in ("log_std_min", "log_std_max", "target_entropy"):
      value = getattr(self, name)
      if value is not None and not math.isfinite(value):
        raise ValueError(f"{flag('sac.' + name)} must be a finite number (got {value})")
    if not self.log_std_min < self.log_std_max:
      raise ValueError(
        f"{flag('sac.log_std_min')} ({self.log_std_min}) must be below {flag('sac.log_std_max')} ({self.log_std_max})"
      )
    if self.update_order not in UPDATE_ORDERS:
      raise ValueError(
        f"{flag('sac.update_order')} must be one of {', '.join(UPDATE_ORDERS)} (got {self.update_order!r})"
      )


@dataclasses.dataclass
class DiscriminatorConfig:
  """The skill discriminator q(z | x)."""

  input: DiscriminatorInput = "obs"
  """Features it sees: the full observation, the x-y centre of mass ("DIAYN+prior"), or obs indices."""
  indices: tuple[int, ...] = ()
  """Observation indices, with input=indices."""
  on: DiscriminatorOn = "next_state"
  """Score the next state s' (default) or the state s the action was taken in."""
  hidden: tuple[int, ...] = (300, 300)
  """Hidden layer widths."""
  lr: Annotated[float, FINITE_POSITIVE] = 3e-4
  """Adam learning rate."""
  noise: Annotated[float, Limit(low=0, finite=True)] = 0.0
  """Std of Gaussian noise added to the features in training, in their own units (m/s for a velocity): the discriminator and its reward see f(s') + noise, so skills closer than about this far apart are told apart poorly and the reward pushes them to spread (a noisy channel); train/ metrics are of the noisy features, eval/ ones and bundles of clean ones. 0: none."""
  noise_decay: tuple[int, int] | None = None
  """Env steps START END over which --disc.noise falls linearly to --disc.noise-final (held before START, at that value after END): the skills spread under the noise, then sharpen into ones the clean features tell apart; None: the noise stays."""
  noise_final: Annotated[float, Limit(low=0, finite=True)] = 0.0
  """The std --disc.noise-decay ends at and holds, at most --disc.noise: above 0 the channel never closes, so skills that differ by less (ones that stay at the start) are not told apart and the reward keeps pushing them to move. 0: it closes."""
  normalize: bool = False
  """Standardize the features with running statistics of the batches it trains on: a feature of small spread (a centre of mass that has barely left the start) comes in at unit scale."""
  reward_at_collection: bool = False
  """Store the reward computed when the transition was collected instead of recomputing it."""

  def validate(self, obs_dim: int | None = None) -> None:
    # tyro keeps the command line to these choices; a config built in Python is checked here.
    for name, choices in (("input", get_args(DiscriminatorInput)), ("on", get_args(DiscriminatorOn))):
      if getattr(self, name) not in choices:
        raise ValueError(f"{flag('disc.' + name)} must be one of {', '.join(choices)} (got {getattr(self, name)!r})")
    if self.indices and self.input != "indices":
      raise ValueError(
        f"--disc.indices is read with --disc.input indices only (got --disc.input {self.input}); pass both, or drop it"
      )
    if self.input == "indices":
      if not self.indices:
        raise ValueError("--disc.input indices needs --disc.indices I [I ...]")
      if obs_dim is not None and (min(self.indices) < 0 or max(self.indices) >= obs_dim):
        raise ValueError(f"--disc.indices must lie in [0, {obs_dim}) for this env (got {self.indices})")
    _widths("disc.hidden", self.hidden)
    if self.noise_decay is not None:
      if len(self.noise_decay) != 2 or not 0 <= self.noise_decay[0] <= self.noise_decay[1]:
        raise ValueError(
          f"{flag('disc.noise_decay')} takes two env-step counts START END with 0 <= START <= END (got {self.noise_decay})"
        )
      if self.noise == 0:
        raise ValueError(
          f"{flag('disc.noise_decay')} decays --disc.noise: pass --disc.noise STD > 0 too, or --disc.noise-decay None"
        )
    if self.noise_final > 0 and self.noise_decay is None:
      raise ValueError(
        f"{flag('disc.noise_final')} is where {flag('disc.noise_decay')} ends: pass both, or drop {flag('disc.noise_final')}"
      )
    if self.noise_final > self.noise:
      raise ValueError(
        f"{flag('disc.noise_final')} ({self.noise_final:g}) must not exceed --disc.noise ({self.noise:g}): the decay "
        "only lowers the std"
      )
    check_limits(self, "disc.")

  def noise_at(self, env_steps: int) -> float:
    """The noise's std after `env_steps` env steps of the run (noise_decay's schedule)."""
    if self.noise_decay is None or env_steps <= self.noise_decay[0]:
      return self.noise
    start, end = self.noise_decay
    left = max(0.0, 1.0 - (env_steps - start) / max(end - start, 1))
    return self.noise_final + (self.noise - self.noise_final) * left


def _widths(name: str, hidden: tuple[int, ...]) -> None:
  if not hidden or min(hidden) < 1:
    raise ValueError(f"{flag(name)} needs one or more positive widths (got {hidden})")
