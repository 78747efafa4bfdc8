"""DIAYN: a skill-conditioned SAC agent trained on r = log q(z|x) - log p(z), and its discriminator."""

from __future__ import annotations

import copy
import math

import torch
from torch import nn

from diayn_warp.diayn import update as schedule
from diayn_warp.diayn.config import DiscriminatorConfig, SACConfig
from diayn_warp.diayn.features import FeatureSpec
from diayn_warp.diayn.losses import diayn_reward
from diayn_warp.diayn.networks import Actor, Discriminator, TwinQ, upgrade_twin_q_adam_state
from diayn_warp.diayn.optim import FlatAdam, FlatParameters


class DIAYNAgent(nn.Module):
  """Actor, twin critics (+ targets), discriminator, log-alpha and their optimizers.

  bf16 runs the networks' forward passes under bfloat16 autocast (CUDA only); weights, optimizer
  state, losses and log-densities stay float32.
  """

  def __init__(
    self,
    obs_dim: int,
    act_dim: int,
    num_skills: int,
    features: FeatureSpec,
    action_low,
    action_high,
    sac: SACConfig,
    disc: DiscriminatorConfig,
    device,
    bf16: bool = False,
  ):
    super().__init__()
    sac.validate()
    self.obs_dim, self.act_dim, self.num_skills = obs_dim, act_dim, num_skills
    self.features, self.sac_cfg, self.disc_cfg = features, sac, disc
    self.log_p_z = -math.log(num_skills)
    in_dim = obs_dim + num_skills
    self.actor = Actor(
      in_dim,
      act_dim,
      sac.hidden,
      action_low,
      action_high,
      (sac.log_std_min, sac.log_std_max),
      normalize_obs=obs_dim if sac.normalize_obs else 0,
    )
    self.critic = TwinQ(in_dim, act_dim, sac.hidden, sac.critic_layer_norm)
    self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
    self.discriminator = Discriminator(features.dim, num_skills, disc.hidden, disc.normalize)
    self.log_alpha = nn.Parameter(torch.tensor(math.log(sac.alpha)), requires_grad=sac.autotune_alpha)
    self.target_entropy = sac.target_entropy if sac.target_entropy is not None else -float(act_dim)
    self.to(device)
    self.device_type = torch.device(device).type
    self.bf16 = bf16 and self.device_type == "cuda"
    # Each network's weights in one flat buffer, stepped by one Warp kernel (optim.py says why);
    # the step count lives on the device, so an update can be graph-captured. The target critic
    # shares the critic's layout: the soft update rides in the critic's step kernel.
    self.actor_opt = FlatAdam(self.actor.parameters(), lr=sac.lr)
    self.critic_opt = FlatAdam(self.critic.parameters(), lr=sac.lr)
    self.disc_opt = FlatAdam(self.discriminator.parameters(), lr=disc.lr)
    self.alpha_opt = FlatAdam([self.log_alpha], lr=sac.lr) if sac.autotune_alpha else None
    self.critic_opt.track(
      FlatParameters(self.critic_target.parameters()), sac.tau
    )  # the soft update, in the critic's step
    # Made once, not filled in every update: the gradient each backward pass starts from, and the
    # alpha loss reported when alpha is fixed. Read only, which autograd does not enforce: a 0-dim
    # parameter whose loss is such a root would take the buffer as its .grad and accumulate into it.
    self.register_buffer("unit_grad", torch.ones((), device=device), persistent=False)
    self.register_buffer("fixed_alpha_loss", torch.zeros((), device=device), persistent=False)
    # disc.noise's current std on the device, where a captured update reads it (a Python float
    # would freeze into the graph); set_disc_noise moves it along disc.noise_decay's schedule.
    self.register_buffer("disc_noise", torch.tensor(float(disc.noise), device=device), persistent=False)
    self._disc_noise_now = float(disc.noise)
    self.stages = schedule.eager_stages(self)  # or compiled_stages()
    self.schedule = schedule.UpdateSchedule()

  @property
  def alpha(self) -> torch.Tensor:
    return self.log_alpha.detach().exp()

  @torch.no_grad()
  def act(self, policy_obs: torch.Tensor, deterministic: bool = False) -> torch.Tensor:
    if deterministic:
      return self.actor.deterministic(policy_obs)
    return self.actor.sample_action(policy_obs)

  def disc_input(self, batch: dict[str, torch.Tensor], prefix: str = "") -> torch.Tensor:
    """The discriminator's input column of a batch (prefix "later_": of the rows' successors)."""
    return batch[prefix + ("next_feat" if self.disc_cfg.on == "next_state" else "feat")]

  def perturb(self, features: torch.Tensor) -> torch.Tensor:
    """The features as the discriminator trains on them: with disc.noise, plus Gaussian noise of that std."""
    if self.disc_cfg.noise == 0:
      return features
    return features + self.disc_noise * torch.randn_like(features)

  def set_disc_noise(self, env_steps: int) -> None:
    """disc.noise's std as its schedule has it after `env_steps` env steps (written only on a change)."""
    std = self.disc_cfg.noise_at(env_steps)
    if std != self._disc_noise_now:
      self.disc_noise.fill_(std)
      self._disc_noise_now = std

  @torch.no_grad()
  def reward(self, features: torch.Tensor, skill: torch.Tensor) -> torch.Tensor:
    """The DIAYN reward of collected features (disc.reward_at_collection), as training sees them."""
    return diayn_reward(self.discriminator(self.perturb(features)), skill, self.log_p_z)

  METRICS = schedule.METRICS
  SIDE_STREAMS = schedule.SIDE_STREAMS

  def update(
    self, batch: dict[str, torch.Tensor], update_discriminator: bool = True, sums: torch.Tensor | None = None
  ) -> dict[str, torch.Tensor]:
    """One gradient step of critics, actor, alpha and discriminator (the losses of losses.py, run by
    self.schedule); returns detached metrics (keyed as METRICS) and, given `sums` (float32
    [len(METRICS)]), adds them into it on the device.

    With a "reward" column in the batch (stored at collection: fine-tuning on a task reward, or
    disc.reward_at_collection) that reward is used instead of the discriminator's. Optional
    "noise_next" / "noise_pi" columns (standard normal, [batch, act_dim]) replace the policy's
    fresh noise. With sac.n_step > 1 the batch holds the rows' successors too ("later_*" columns
    of a ReplayBuffer with that n_step) and the critic learns the n-step target (losses.py).
    No host syncs: the whole step can be captured as one CUDA graph.
    """
    return self.schedule.run(self, batch, update_discriminator, sums)

  def use_stream_priorities(self, priorities: dict[str, int]) -> None:
    """CUDA priorities of the update's side streams, by name in SIDE_STREAMS (UpdateSchedule)."""
    self.schedule = schedule.UpdateSchedule(self.schedule.streams, priorities)

  def compiled_stages(self, backend: str = "inductor", autotune: bool = False, inductor: dict | None = None) -> dict:
    """The update's stages under torch.compile (update.compiled_stages); use `agent.stages = ...`."""
    return schedule.compiled_stages(self, backend, autotune, inductor)

  def autocast(self):
    # No weight-cast cache: cached casts are freed when the context exits, and a captured update
    # would replay writes into memory the graph has handed out again (torch's CUDA graph notes).
    return torch.autocast(self.device_type, dtype=torch.bfloat16, enabled=self.bf16, cache_enabled=False)

  def prefixed_tensors(self, names: tuple[str, ...]) -> dict[str, torch.Tensor]:
    """`name.key` -> CPU tensor for the named sub-networks: the layout of a bundle's
    weights.safetensors (uses.frozen.load_prefixed reads it back)."""
    # copies: the weights are views into flat buffers, which safetensors would refuse as shared memory
    return {
      f"{name}.{key}": value.detach().to("cpu", copy=True)
      for name in names
      for key, value in getattr(self, name).state_dict().items()
    }

  def optimizer_state(self) -> dict:
    state = {
      "actor": self.actor_opt.state_dict(),
      "critic": self.critic_opt.state_dict(),
      "disc": self.disc_opt.state_dict(),
    }
    if self.alpha_opt is not None:
      state["alpha"] = self.alpha_opt.state_dict()
    return state

  def load_optimizer_state(self, state: dict) -> None:
    opts = {"actor": self.actor_opt, "critic": self.critic_opt, "disc": self.disc_opt, "alpha": self.alpha_opt}
    state = dict(state)
    if len(state["critic"]["param_groups"][0]["params"]) == 2 * len(list(self.critic.parameters())):
      state["critic"] = upgrade_twin_q_adam_state(state["critic"])  # saved before the critics were stacked
    for name, opt in opts.items():
      if opt is not None:  # FlatAdam copies the saved moments and step onto its own device
        opt.load_state_dict(state[name])
