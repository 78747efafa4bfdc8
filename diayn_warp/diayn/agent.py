"""DIAYN: a skill-conditioned SAC agent trained on r = log q(z|x) - log p(z), and its discriminator."""

from __future__ import annotations

import contextlib
import copy
import functools
import math

import torch
import warp as wp
from torch import nn

from diayn_warp.diayn import kernels
from diayn_warp.diayn.config import DiscriminatorConfig, SACConfig
from diayn_warp.diayn.features import FeatureSpec
from diayn_warp.diayn.networks import Actor, Discriminator, TwinQ, upgrade_twin_q_adam_state
from diayn_warp.diayn.optim import FlatAdam, FlatParameters
from diayn_warp.diayn.skills import policy_input
from diayn_warp.sim.streams import launch_stream, warp_device


def diayn_reward(logits: torch.Tensor, skill: torch.Tensor, log_p_z: float, out: torch.Tensor | None = None) -> torch.Tensor:
  """log_softmax(logits)[z] - log p(z), computed by our Warp kernel on the tensors' device (into
  `out`, float32 [batch], when given)."""
  logits = logits.detach().float().contiguous()
  skill = skill.detach().long().contiguous()
  if out is None:
    out = torch.empty(logits.shape[0], dtype=torch.float32, device=logits.device)
  wp_device = warp_device(logits.device)
  stream = launch_stream(logits.device)
  wp.launch(
    kernels.diayn_reward,
    logits.shape[0],
    inputs=[logits.shape[1], float(log_p_z), wp.from_torch(logits), wp.from_torch(skill, dtype=wp.int64)],
    outputs=[wp.from_torch(out)],
    device=wp_device,
    stream=stream,
  )
  return out


def _noise(batch: dict[str, torch.Tensor], key: str) -> torch.Tensor:
  """The batch's standard-normal column `key` when it has one, else fresh noise of the action's shape."""
  return batch[key] if key in batch else torch.randn_like(batch["action"])


def _has_triton() -> bool:
  try:
    from torch.utils._triton import has_triton
  except ImportError:
    return False
  return has_triton()


def _mean_weights(valid: torch.Tensor) -> torch.Tensor:
  """valid / number of valid rows: each masked mean of an update is then one product and one sum
  (kernel launches, not arithmetic, set an update's pace on the GPU)."""
  valid = valid.float()
  return valid / _batch_sum(valid).clamp_min(1.0)


_SUM_ROWS = 128  # rows per partial sum of a compiled batch sum


def _batch_sum(x: torch.Tensor) -> torch.Tensor:
  # Inductor runs a sum of <= 8192 elements into one output in a single Triton program (it splits
  # only larger ones), and a loss fuses its whole elementwise tail into that program: at batch 8192
  # the critic and actor losses took 132 and 64 us on an H100, one SM at work (the weights of the
  # compiled inputs stage 11.8 us). Partial sums of 128 rows first spread it over the GPU
  # (docs/benchmarks.md: 996 vs 834 updates/s).
  if torch.compiler.is_compiling() and x.numel() > _SUM_ROWS and x.numel() % _SUM_ROWS == 0:
    return x.reshape(-1, _SUM_ROWS).sum(1).sum()
  return x.sum()


def _weighted_sum(x: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
  return _batch_sum(x * weights)


# Stream helpers of the update: on the CPU (stream None) each is a no-op and the work runs in order.
def _current_stream(device: torch.device):
  return torch.cuda.current_stream(device) if device.type == "cuda" else None


def _capturing(main) -> bool:
  """Whether main, the current stream, is recording a CUDA graph (an invalidated capture too: it has not ended)."""
  return main is not None and torch.cuda.is_current_stream_capturing()


def _on(stream):
  return torch.cuda.stream(stream) if stream is not None else contextlib.nullcontext()


def _fork(main, *side) -> None:
  for stream in side:
    if stream is not None:
      stream.wait_stream(main)


def _join(main, *side) -> None:
  for stream in side:
    if stream is not None:
      main.wait_stream(stream)


def _record(stream):
  return stream.record_event() if stream is not None else None


def _wait(stream, event) -> None:
  if stream is not None and event is not None:
    stream.wait_event(event)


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
    self.actor = Actor(in_dim, act_dim, sac.hidden, action_low, action_high, (sac.log_std_min, sac.log_std_max))
    self.critic = TwinQ(in_dim, act_dim, sac.hidden)
    self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
    self.discriminator = Discriminator(features.dim, num_skills, disc.hidden)
    self.log_alpha = nn.Parameter(torch.tensor(math.log(sac.alpha)), requires_grad=sac.autotune_alpha)
    self.target_entropy = sac.target_entropy if sac.target_entropy is not None else -float(act_dim)
    self.to(device)
    self._device_type = torch.device(device).type
    self.bf16 = bf16 and self._device_type == "cuda"
    # Each network's weights in one flat buffer, stepped by one Warp kernel (optim.py says why);
    # the step count lives on the device, so an update can be graph-captured. The target critic
    # shares the critic's layout: the soft update rides in the critic's step kernel.
    self.actor_opt = FlatAdam(self.actor.parameters(), lr=sac.lr)
    self.critic_opt = FlatAdam(self.critic.parameters(), lr=sac.lr)
    self.disc_opt = FlatAdam(self.discriminator.parameters(), lr=disc.lr)
    self.alpha_opt = FlatAdam([self.log_alpha], lr=sac.lr) if sac.autotune_alpha else None
    self.critic_opt.track(FlatParameters(self.critic_target.parameters()), sac.tau)  # the soft update, in the critic's step
    # Made once, not filled in every update: the gradient each backward pass starts from, and the
    # alpha loss reported when alpha is fixed. Read only, which autograd does not enforce: a 0-dim
    # parameter whose loss is such a root would take the buffer as its .grad and accumulate into it.
    self.register_buffer("_unit_grad", torch.ones((), device=device), persistent=False)
    self.register_buffer("_fixed_alpha_loss", torch.zeros((), device=device), persistent=False)
    self.stages = self._eager_stages()  # or compiled_stages()
    self._streams: tuple[torch.cuda.Stream, ...] | None = None
    self._stream_priorities: dict[str, int] = {}

  @property
  def alpha(self) -> torch.Tensor:
    return self.log_alpha.detach().exp()

  @torch.no_grad()
  def act(self, policy_obs: torch.Tensor, deterministic: bool = False) -> torch.Tensor:
    if deterministic:
      return self.actor.deterministic(policy_obs)
    return self.actor.sample_action(policy_obs)

  def disc_input(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
    return batch["next_feat"] if self.disc_cfg.on == "next_state" else batch["feat"]

  @torch.no_grad()
  def reward(self, features: torch.Tensor, skill: torch.Tensor) -> torch.Tensor:
    return diayn_reward(self.discriminator(features), skill, self.log_p_z)

  METRICS = ("loss/critic", "loss/actor", "loss/alpha", "loss/discriminator", "train/reward", "train/entropy",
             "train/disc_accuracy", "train/q")  # fmt: skip

  def update(self, batch: dict[str, torch.Tensor], update_discriminator: bool = True,
             sums: torch.Tensor | None = None) -> dict[str, torch.Tensor]:  # fmt: skip
    """One gradient step of critics, actor, alpha and discriminator; returns detached metrics
    (keyed as METRICS) and, given `sums` (float32 [len(METRICS)]), adds them into it on the device.

    With a "reward" column in the batch (stored at collection: fine-tuning on a task reward, or
    disc.reward_at_collection) that reward is used instead of the discriminator's. Optional
    "noise_next" / "noise_pi" columns (standard normal, [batch, act_dim]) replace the policy's
    fresh noise. No host syncs: the whole step can be captured as one CUDA graph.
    """
    skill = batch["skill"]
    log_alpha = self.log_alpha.detach()  # a view, not a copy: its readers run before alpha's step on their stream
    x, x_next, weights, alpha = self.stages["inputs"](batch["obs"], batch["next_obs"], skill, batch["valid"], log_alpha)
    disc_x = self.disc_input(batch)
    # Noise is drawn outside the loss functions, so a compiled loss holds no RNG of its own, and on
    # the stream that reads it, not before the fork, where every branch would wait for its kernels.
    # noise_next is drawn before noise_pi in both update orders: the same numbers as drawn up front.
    stored_reward = "reward" in batch
    # The discriminator's branch writes the reward into this main-stream block, which the critic reads.
    reward = batch["reward"] if stored_reward else torch.empty_like(weights)

    # Branches that share no weights run on their own CUDA streams: the discriminator and the
    # critic's bootstrapped targets always, the actor too when its loss reads the same critic as
    # the critic's (update_order=simultaneous). Events order the reads: the critic's loss waits for
    # the reward and the targets, each step for its weights' readers.
    main = _current_stream(x.device)
    actor_stream, disc_stream, target_stream = self._side_streams(x.device)
    sequential = self.sac_cfg.update_order == "sequential"
    if sequential:
      actor_stream = None
    stepped = [opt for opt in (self.critic_opt, self.actor_opt, self.alpha_opt, self.disc_opt if update_discriminator else None)
               if opt is not None]  # fmt: skip
    _fork(main, actor_stream, disc_stream, target_stream)
    try:
      with _on(disc_stream):
        # The optimizers' step counts and bias corrections first, off the steps' streams: each
        # step is then one kernel (the discriminator's branch is done long before the SAC steps).
        for opt in stepped:
          opt.begin_step()
        coefficients = _record(disc_stream)
        # The reward comes from the logits of the discriminator's loss: its weights before the step
        # (as a separate pass of the discriminator had them), without a second forward pass.
        disc_loss, disc_acc, logits = self.stages["disc"](disc_x, skill, weights)
        disc_metrics = _record(disc_stream)
        reward_ready = None
        if not stored_reward:
          diayn_reward(logits, skill, self.log_p_z, out=reward)  # our Warp kernel, on this stream
          reward_ready = _record(disc_stream)
        if update_discriminator:
          self.disc_opt.zero_grad(set_to_none=True)
          disc_loss.backward(self._unit_grad)
          self.disc_opt.step()
      with _on(target_stream):
        # The targets read the actor and the target critic: the actor's step waits for this event,
        # and the critic's step (which moves the target critic too) comes after the critic's loss.
        bootstrap = self.stages["critic_targets"](x_next, batch["terminated"], alpha, _noise(batch, "noise_next"))
        targets_ready = _record(target_stream)
      q_args = (x, batch["action"])
      critic_loss = functools.partial(self._critic_loss_once_ready, main, q_args, bootstrap, reward, weights,
                                      (reward_ready, targets_ready))  # fmt: skip
      actor_args = (x, weights, log_alpha, functools.partial(_noise, batch, "noise_pi"))
      if sequential:
        sac = self._sac_steps_in_order(main, critic_loss, actor_args, coefficients)
      else:
        sac = self._sac_steps_side_by_side(main, actor_stream, critic_loss, actor_args, coefficients, targets_ready)
      critic_loss, q_mean, reward_mean, actor_loss, entropy, alpha_loss = sac
      values = (critic_loss, actor_loss, alpha_loss, disc_loss, reward_mean, entropy, disc_acc, q_mean)
      metrics = {key: value.detach() for key, value in zip(self.METRICS, values)}
      if sums is not None:
        # On the actor's stream, whose steps end before the critic's: off the update's serial tail.
        # It has waited for the critic's loss (before its step); the discriminator's metrics next.
        sums_stream = actor_stream if actor_stream is not None else main
        with _on(sums_stream):
          _wait(sums_stream, disc_metrics)
          sums.add_(torch.stack([value.float() for value in metrics.values()]))
    except BaseException:
      # A failed capture ran none of it, so its eager retry begins the steps again. An eager update
      # counted them already: the begun ones are kept for the retry, not counted twice.
      if _capturing(main):
        for opt in stepped:
          opt.forget_begun_step()
      raise
    finally:  # joined even on an error: later work on main must not overtake a branch
      _join(main, actor_stream, disc_stream, target_stream)
    return metrics

  def _critic_loss_once_ready(self, main, q_args, bootstrap, reward, weights, ready_events):
    """The critic's loss: its Q values first, then, once the discriminator's branch has written the
    reward and the targets' branch the bootstrap (both run alongside them), the loss and its metrics."""
    q1, q2 = self.stages["critic_q"](*q_args)
    for event in ready_events:
      _wait(main, event)
    return self.stages["critic_loss"](q1, q2, bootstrap, reward, weights)

  def _sac_steps_in_order(self, main, critic_loss_fn, actor_args, coefficients):
    """Critic step, then the actor's loss from the stepped critic, its step and alpha's."""
    critic_loss, q_mean, reward_mean = critic_loss_fn()
    self.critic_opt.zero_grad(set_to_none=True)
    critic_loss.backward(self._unit_grad)
    _wait(main, coefficients)
    self.critic_opt.step()
    actor_loss, entropy, alpha_loss, alpha_grad = self._actor_backward(*actor_args)
    self.actor_opt.step()
    alpha_loss = self._alpha_step(alpha_loss, alpha_grad)
    return critic_loss, q_mean, reward_mean, actor_loss, entropy, alpha_loss

  def _sac_steps_side_by_side(self, main, actor_stream, critic_loss_fn, actor_args, coefficients, targets_ready):
    """The critic's and the actor's losses from the same weights, the actor's on its own stream.
    The actor's step waits until the critic's targets have read the actor; the critic's step until
    the actor's backward pass has read the critic. Both wait for their bias corrections."""
    with _on(actor_stream):
      actor_loss, entropy, alpha_loss, alpha_grad = self._actor_backward(*actor_args)
      critic_read = _record(actor_stream)
    critic_loss, q_mean, reward_mean = critic_loss_fn()
    with _on(actor_stream):
      _wait(actor_stream, targets_ready)
      _wait(actor_stream, coefficients)
      self.actor_opt.step()
      alpha_loss = self._alpha_step(alpha_loss, alpha_grad)
    self.critic_opt.zero_grad(set_to_none=True)
    critic_loss.backward(self._unit_grad)
    _wait(main, critic_read)
    _wait(main, coefficients)
    self.critic_opt.step()
    return critic_loss, q_mean, reward_mean, actor_loss, entropy, alpha_loss

  def _actor_backward(self, x, weights, log_alpha, draw_noise_pi):
    """The actor loss and its gradient (the critic's weights get none), the entropy, and alpha's
    loss and gradient; the steps come later. `draw_noise_pi()` gives the policy's noise, drawn on
    the stream this runs on."""
    noise_pi = draw_noise_pi()
    self.critic.requires_grad_(False)  # the actor loss needs gradients through Q's input only
    try:  # a failed capture must not leave the critic frozen for the eager fallback
      actor_loss, entropy, alpha_loss, alpha_grad = self.stages["actor"](x, weights, log_alpha, noise_pi)
      self.actor_opt.zero_grad(set_to_none=True)
      actor_loss.backward(self._unit_grad)
    finally:
      self.critic.requires_grad_(True)
    return actor_loss, entropy, alpha_loss, alpha_grad

  def _alpha_step(self, alpha_loss, alpha_grad) -> torch.Tensor:
    """Adam on log-alpha from the gradient the actor's stage computed; alpha's loss, or zero when
    alpha is fixed."""
    if self.alpha_opt is None:
      return self._fixed_alpha_loss
    self.log_alpha.grad = alpha_grad
    self.alpha_opt.step()
    return alpha_loss

  SIDE_STREAMS = ("actor", "disc", "target")

  def use_stream_priorities(self, priorities: dict[str, int]) -> None:
    """CUDA priorities (lower goes first where kernels contend; 0 is the default and the lowest) for
    the update's side streams, by name in SIDE_STREAMS; the streams are made again at the next update."""
    unknown = set(priorities) - set(self.SIDE_STREAMS)
    if unknown:
      raise ValueError(f"stream priorities: unknown streams {sorted(unknown)}; the side streams are "
                       f"{', '.join(self.SIDE_STREAMS)}")  # fmt: skip
    self._stream_priorities, self._streams = dict(priorities), None

  def _side_streams(self, device: torch.device):
    """(actor, discriminator, critic targets) CUDA streams of this device, made once; Nones on the CPU."""
    if device.type != "cuda":
      return None, None, None
    if self._streams is None or self._streams[0].device != device:
      priority = self._stream_priorities
      self._streams = tuple(torch.cuda.Stream(device, priority=priority.get(name, 0)) for name in self.SIDE_STREAMS)
    return self._streams

  # The update's stages: its inputs and its losses (the critic's in two), kept free of optimizer
  # steps and host syncs so that torch.compile can fuse each one's forward and backward.
  def _inputs(self, obs, next_obs, skill, valid, log_alpha):
    """The policy inputs concat(obs, one_hot(z)) of both states, the masked mean's weights, alpha."""
    x, x_next = policy_input(obs, skill, self.num_skills), policy_input(next_obs, skill, self.num_skills)
    return x, x_next, _mean_weights(valid), log_alpha.exp()

  def _critic_targets(self, x_next, terminated, alpha, noise_next):
    """The bootstrap gamma * (1 - terminated) * soft V(s', z) from the target critic: no gradient,
    so its own stage, on its own stream alongside the critic's Q values."""
    with torch.no_grad(), self._autocast():
      next_action, next_logp = self.actor.sample(x_next, noise_next)
      q1_t, q2_t = self.critic_target(x_next, next_action)
      soft_v = torch.min(q1_t, q2_t) - alpha * next_logp
      # Terminations stop bootstrapping; truncations (time limits) do not.
      return self.sac_cfg.gamma * (1.0 - terminated) * soft_v

  def _critic_q(self, x, action):
    """Q1, Q2 at (s, z, a): the part of the critic's loss that its gradient flows through."""
    with self._autocast():
      return self.critic(x, action)

  def _critic_loss(self, q1, q2, bootstrap, reward, weights):
    target = reward + bootstrap
    loss = _weighted_sum((q1 - target) ** 2 + (q2 - target) ** 2, weights)
    # the metrics' means too: inside a compiled loss they fuse into its kernels
    return loss, _weighted_sum(q1.detach(), weights), _weighted_sum(reward.detach(), weights)

  def _actor_loss(self, x, weights, log_alpha, noise_pi):
    """The actor's loss, the entropy, and alpha's loss -log_alpha * (log pi + target entropy) with
    its gradient in log_alpha: alpha's step needs no backward pass of its own (in the compiled
    stage, no kernels of its own either)."""
    with self._autocast():
      new_action, logp = self.actor.sample(x, noise_pi)
      q1_pi, q2_pi = self.critic(x, new_action)
    loss = _weighted_sum(log_alpha.exp() * logp - torch.min(q1_pi, q2_pi), weights)
    logp = logp.detach()
    alpha_grad = -_weighted_sum(logp + self.target_entropy, weights)
    return loss, -_weighted_sum(logp, weights), log_alpha * alpha_grad, alpha_grad

  def _disc_loss(self, disc_x, skill, weights):
    with self._autocast():
      logits = self.discriminator(disc_x).float()
    loss = _weighted_sum(nn.functional.cross_entropy(logits, skill, reduction="none"), weights)
    with torch.no_grad():
      accuracy = _weighted_sum((logits.argmax(-1) == skill).float(), weights)
    return loss, accuracy, logits.detach()

  def compiled_stages(self, backend: str = "inductor", autotune: bool = False, inductor: dict | None = None) -> dict:
    """The update's stages under torch.compile: each loss's forward and backward, and the inputs,
    fused into fewer kernels (the optimizer steps stay FlatAdam kernels). Compiled at their first
    call, so a captured update replays compiled kernels. Same math as the eager stages (but for
    the critics' 1-wide output layer, a float32 dot product when compiled: under bf16 its Q values
    are not rounded to bf16 as the eager product's are); use `agent.stages = ...`.

    Inductor also runs independent small kernels side by side as one (combo kernels), and with
    `autotune` (CUDA only) benchmarks Triton matrix-product templates, whose epilogues take in the
    bias, ReLU and casts around them, against cuBLAS at compile time (minutes more compile;
    docs/benchmarks.md). `inductor`: further inductor settings, over these.
    """
    if backend == "inductor" and self._device_type == "cuda" and not _has_triton():
      raise ValueError("--compile-update on CUDA needs Triton (pip install triton, or run without --compile-update)")
    if autotune and self._device_type != "cuda":
      raise ValueError("--compile-autotune tunes CUDA matrix products: use it with --device cuda")
    options = None
    if backend == "inductor":  # torch.compile's options override the global inductor config
      import torch._inductor.config as inductor_config

      # a setting that an older torch (pyproject allows >= 2.4) lacks is left out, not an error
      ours = {"combo_kernels": True, "max_autotune_gemm": autotune}
      ours = {key: value for key, value in ours.items() if hasattr(inductor_config, key)}
      options = {**ours, **(inductor or {})}
    return {
      name: torch.compile(fn, backend=backend, dynamic=False, fullgraph=True, options=options)
      for name, fn in self._eager_stages().items()
    }

  def _eager_stages(self) -> dict:
    return {"inputs": self._inputs, "critic_targets": self._critic_targets, "critic_q": self._critic_q,
            "critic_loss": self._critic_loss, "actor": self._actor_loss, "disc": self._disc_loss}  # fmt: skip

  def _autocast(self):
    # No weight-cast cache: cached casts are freed when the context exits, and a captured update
    # would replay writes into memory the graph has handed out again (torch's CUDA graph notes).
    return torch.autocast(self._device_type, dtype=torch.bfloat16, enabled=self.bf16, cache_enabled=False)

  def prefixed_tensors(self, names: tuple[str, ...]) -> dict[str, torch.Tensor]:
    """`name.key` -> CPU tensor for the named sub-networks: the layout of a bundle's
    weights.safetensors (uses.frozen.load_prefixed reads it back)."""
    # copies: the weights are views into flat buffers, which safetensors would refuse as shared memory
    return {f"{name}.{key}": value.detach().to("cpu", copy=True)
            for name in names for key, value in getattr(self, name).state_dict().items()}  # fmt: skip

  def optimizer_state(self) -> dict:
    state = {"actor": self.actor_opt.state_dict(), "critic": self.critic_opt.state_dict(), "disc": self.disc_opt.state_dict()}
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
