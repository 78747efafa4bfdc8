"""How one update runs: the losses of losses.py as stages (eager or compiled), their backward
passes and FlatAdam steps, on CUDA streams ordered by events, capturable as one CUDA graph.

In program order (the order of a single stream: the CPU, or `UpdateSchedule(streams="single")`):

  0. nstep_chain     (n-step batches) the rows each target follows, where it bootstraps, gamma^m
  1. inputs          x, x' (policy inputs), the masked-mean weights, alpha
  2. disc            (its input statistics, with disc.normalize; noise, with disc.noise) the discriminator's loss and logits ->
                     the DIAYN reward (Warp kernel); (n-step) the later rows' rewards from the same
                     weights (later_logits) and their discounted sum (later_return); its step
  3. critic_targets  the bootstrap from the actor at s' (n-step: the chain's last) and the target critic
  4. critic_q        Q1, Q2 at (s, z, a); critic_loss against reward + bootstrap; the critic's step
                     (its kernel also moves the target critic)
  5. actor           the actor's and alpha's losses; their steps. update_order=simultaneous reads
                     the critic before its step (the paper's code), sequential after it (CleanRL)
  6. the metric sums, on the main stream once every branch has joined

With streams="side" (the default) on CUDA, 2, 3 and (simultaneous) 5 run on their own streams
beside 4. Events order every cross-stream read: the critic's loss waits for the reward and the
bootstrap; the actor's step for the bootstrap (which reads the actor); the critic's step for the
actor's backward pass (which reads the critic); every step for its bias corrections, computed
first on the discriminator's stream. docs/benchmarks.md gives what the side streams buy.
"""

from __future__ import annotations

import contextlib
import functools
from typing import Literal

import torch

from diayn_warp.diayn import losses
from diayn_warp.diayn.skills import policy_input

Streams = Literal["side", "single"]
SIDE_STREAMS = ("actor", "disc", "target")
METRICS = (
  "loss/critic",
  "loss/actor",
  "loss/alpha",
  "loss/discriminator",
  "train/reward",
  "train/entropy",
  "train/disc_accuracy",
  "train/q",
)


def eager_stages(agent) -> dict:
  """The update's stages on `agent`'s networks: losses.py's functions under the agent's autocast.
  Free of optimizer steps and host syncs, so that torch.compile can fuse each one's forward and backward."""
  sac, autocast = agent.sac_cfg, agent.autocast

  def inputs(obs, next_obs, skill, valid, log_alpha):
    k = agent.num_skills
    return policy_input(obs, skill, k), policy_input(next_obs, skill, k), losses.mean_weights(valid), log_alpha.exp()

  def critic_targets(x_next, terminated, alpha, noise_next, discount=None):
    gamma = sac.gamma if discount is None else discount  # discount: n-step targets' gamma^m
    with autocast():
      return losses.soft_bootstrap(agent.actor, agent.critic_target, x_next, terminated, alpha, gamma, noise_next)

  def nstep_chain(*columns):
    return losses.nstep_chain(*columns, sac.gamma)

  def later_logits(later_disc_x):
    with autocast(), torch.no_grad():
      return agent.discriminator(later_disc_x.flatten(0, 1)).float()

  def later_return(later_reward, in_chain):
    return losses.later_return(later_reward, in_chain, sac.gamma)

  def critic_q(x, action):
    with autocast():
      return agent.critic(x, action)

  def actor(x, weights, log_alpha, noise_pi):
    with autocast():
      return losses.actor_loss(agent.actor, agent.critic, x, weights, log_alpha, agent.target_entropy, noise_pi)

  def disc(disc_x, skill, weights):
    with autocast():
      return losses.discriminator_loss(agent.discriminator, disc_x, skill, weights)

  return {
    "inputs": inputs,
    "nstep_chain": nstep_chain,
    "critic_targets": critic_targets,
    "critic_q": critic_q,
    "critic_loss": losses.critic_loss,
    "actor": actor,
    "disc": disc,
    "later_logits": later_logits,
    "later_return": later_return,
  }


def compiled_stages(agent, backend: str = "inductor", autotune: bool = False, inductor: dict | None = None) -> dict:
  """eager_stages under torch.compile (each compiled at its first call, so a captured update
  replays compiled kernels). Same math, but for the critics' 1-wide output layer, a float32 dot
  product when compiled (under bf16 its Q values are not rounded to bf16 as the eager product's).
  Inductor runs independent small kernels as one (combo kernels), and with `autotune` (CUDA only)
  benchmarks Triton matrix-product templates with fused epilogues against cuBLAS at compile time.
  `inductor`: further inductor settings, over these."""
  cuda = agent.device_type == "cuda"
  if backend == "inductor" and cuda and not _has_triton():
    raise ValueError("--compile-update on CUDA needs Triton (pip install triton, or run without --compile-update)")
  if autotune and not cuda:
    raise ValueError("--compile-autotune tunes CUDA matrix products: use it with --device cuda")
  options = None
  if backend == "inductor":  # torch.compile's options override the global inductor config
    import torch._inductor.config as inductor_config

    # a setting that an older torch (pyproject allows >= 2.4) lacks is left out, not an error
    ours = {"combo_kernels": True, "max_autotune_gemm": autotune}
    options = {**{key: value for key, value in ours.items() if hasattr(inductor_config, key)}, **(inductor or {})}
  return {
    name: torch.compile(fn, backend=backend, dynamic=False, fullgraph=True, options=options)
    for name, fn in eager_stages(agent).items()
  }


def _has_triton() -> bool:
  try:
    from torch.utils._triton import has_triton
  except ImportError:
    return False
  return has_triton()


def _chain(agent, batch: dict[str, torch.Tensor]) -> tuple | None:
  """The nstep_chain stage's outputs for an n-step batch (one with "later_*" columns), None for a
  one-step one; an agent whose sac.n_step the batch does not match is refused (host shapes only)."""
  n_step = agent.sac_cfg.n_step
  rows = 1 + batch["later_valid"].shape[0] if "later_valid" in batch else 1
  if rows != n_step:
    raise ValueError(
      f"sac.n_step {n_step} needs batches of rows with their {n_step - 1} successors (a ReplayBuffer with "
      f"n_step={n_step} samples them); this one has {rows - 1}"
    )
  if n_step == 1:
    return None
  keys = ("next_obs", "terminated", "truncated")
  return agent.stages["nstep_chain"](
    *(batch[key] for key in keys), *(batch[f"later_{key}"] for key in (*keys, "valid"))
  )


def _noise(batch: dict[str, torch.Tensor], key: str) -> torch.Tensor:
  """The batch's standard-normal column `key` when it has one, else fresh noise of the action's shape."""
  return batch[key] if key in batch else torch.randn_like(batch["action"])


# Stream helpers: with no stream (the CPU, or one stream) each is a no-op and the work runs in order.
def _on(stream):
  return torch.cuda.stream(stream) if stream is not None else contextlib.nullcontext()


def _record(stream):
  return stream.record_event() if stream is not None else None


def _wait(stream, event) -> None:
  if stream is not None and event is not None:
    stream.wait_event(event)


class UpdateSchedule:
  """Runs one update of a DIAYNAgent's stages: on one stream, or (CUDA, streams="side") its
  independent branches on side streams."""

  def __init__(self, streams: Streams = "side", priorities: dict[str, int] | None = None):
    """priorities: CUDA priorities of the side streams by name in SIDE_STREAMS (lower goes first
    where kernels contend; 0 is the default and the lowest)."""
    if streams not in ("side", "single"):
      raise ValueError(f"update streams must be 'side' or 'single' (got {streams!r})")
    unknown = set(priorities or {}) - set(SIDE_STREAMS)
    if unknown:
      raise ValueError(
        f"stream priorities: unknown streams {sorted(unknown)}; the side streams are {', '.join(SIDE_STREAMS)}"
      )
    self.streams, self.priorities = streams, dict(priorities or {})
    self._side: tuple[torch.cuda.Stream, ...] | None = None

  def side_streams(self, device: torch.device) -> tuple:
    """(actor, discriminator, critic targets) CUDA streams of this device, made once; Nones on the
    CPU and with streams="single"."""
    if device.type != "cuda" or self.streams == "single":
      return None, None, None
    if self._side is None or self._side[0].device != device:
      self._side = tuple(torch.cuda.Stream(device, priority=self.priorities.get(name, 0)) for name in SIDE_STREAMS)
    return self._side

  def run(
    self, agent, batch: dict[str, torch.Tensor], update_discriminator: bool = True, sums: torch.Tensor | None = None
  ) -> dict[str, torch.Tensor]:
    """One update (DIAYNAgent.update says what it takes and returns)."""
    stages, skill = agent.stages, batch["skill"]
    log_alpha = agent.log_alpha.detach()  # a view: its readers run before alpha's step on their stream
    stored_reward = "reward" in batch
    chain = _chain(agent, batch)
    # n-step: the bootstrap from the chain's last next state, discounted by gamma^m (None: gamma),
    # and `later`, its later rows' discounted rewards (stored ones are at hand, others the disc's)
    in_chain, next_obs, terminated, discount = chain or (None, batch["next_obs"], batch["terminated"], None)
    x, x_next, weights, alpha = stages["inputs"](batch["obs"], next_obs, skill, batch["valid"], log_alpha)
    later = stages["later_return"](batch["later_reward"], in_chain) if chain and stored_reward else None
    # The discriminator's branch writes the reward into this main-stream block, which the critic reads.
    reward = batch["reward"] if stored_reward else torch.empty_like(weights)
    main = torch.cuda.current_stream(x.device) if x.device.type == "cuda" else None
    actor_stream, disc_stream, target_stream = self.side_streams(x.device)
    sequential = agent.sac_cfg.update_order == "sequential"
    if sequential:
      actor_stream = None
    side = [s for s in (actor_stream, disc_stream, target_stream) if s is not None]
    stepped = [
      opt
      for opt in (agent.critic_opt, agent.actor_opt, agent.alpha_opt, agent.disc_opt if update_discriminator else None)
      if opt is not None
    ]
    for stream in side:
      stream.wait_stream(main)
    try:
      with _on(disc_stream):
        # The steps' bias corrections first, off the steps' streams: each step is then one kernel.
        for opt in stepped:
          opt.begin_step()
        coefficients = _record(disc_stream)
        # The reward from the logits of the discriminator's loss: its weights before the step.
        disc_x = agent.disc_input(batch)
        agent.discriminator.observe(disc_x, weights)  # its input statistics, with --disc.normalize
        disc_x = agent.perturb(disc_x)  # with disc.noise: the loss and the reward see noisy features
        disc_loss, disc_acc, logits = stages["disc"](disc_x, skill, weights)
        reward_ready = None
        if not stored_reward:
          losses.diayn_reward(logits, skill, agent.log_p_z, out=reward)
          if chain:
            later = stages["later_return"](self._later_rewards(agent, batch), in_chain)
          reward_ready = _record(disc_stream)
        if update_discriminator:
          agent.disc_opt.zero_grad(set_to_none=True)
          disc_loss.backward(agent.unit_grad)
          agent.disc_opt.step()
      with _on(target_stream):
        # Noise is drawn on the stream that reads it (not before the fork, where every branch would
        # wait for it); noise_next before noise_pi in both orders: the draws of an up-front order.
        bootstrap = stages["critic_targets"](x_next, terminated, alpha, _noise(batch, "noise_next"), discount)
        targets_ready = _record(target_stream)

      def critic_loss():
        q1, q2 = stages["critic_q"](x, batch["action"])
        _wait(main, reward_ready)
        _wait(main, targets_ready)
        return stages["critic_loss"](q1, q2, bootstrap, reward, weights, later)

      def critic_step(loss, actor_read=None):
        agent.critic_opt.zero_grad(set_to_none=True)
        loss.backward(agent.unit_grad)
        _wait(main, actor_read)
        _wait(main, coefficients)
        agent.critic_opt.step()

      actor_backward = functools.partial(self._actor_backward, agent, x, weights, log_alpha, batch)
      if sequential:
        q_loss, q_mean, reward_mean = critic_loss()
        critic_step(q_loss)
        pi_loss, entropy, alpha_loss, alpha_grad = actor_backward()
        agent.actor_opt.step()
        alpha_loss = self._alpha_step(agent, alpha_loss, alpha_grad)
      else:
        with _on(actor_stream):
          pi_loss, entropy, alpha_loss, alpha_grad = actor_backward()
          critic_read = _record(actor_stream)
        q_loss, q_mean, reward_mean = critic_loss()
        with _on(actor_stream):
          _wait(actor_stream, targets_ready)  # the bootstrap read the actor
          _wait(actor_stream, coefficients)
          agent.actor_opt.step()
          alpha_loss = self._alpha_step(agent, alpha_loss, alpha_grad)
        critic_step(q_loss, critic_read)
    except BaseException:
      # A failed capture ran none of it, so its eager retry begins the steps again. An eager update
      # counted them already: the begun ones are kept for the retry, not counted twice.
      if main is not None and torch.cuda.is_current_stream_capturing():
        for opt in stepped:
          opt.forget_begun_step()
      raise
    finally:  # joined even on an error: later work on main must not overtake a branch
      for stream in side:
        main.wait_stream(stream)
    values = (q_loss, pi_loss, alpha_loss, disc_loss, reward_mean, entropy, disc_acc, q_mean)
    metrics = {key: value.detach() for key, value in zip(METRICS, values)}
    if sums is not None:  # after the join: every branch's metrics are written
      sums.add_(torch.stack([value.float() for value in metrics.values()]))
    return metrics

  @staticmethod
  def _later_rewards(agent, batch) -> torch.Tensor:
    """The DIAYN rewards of the chains' later rows [n - 1, batch], from the discriminator's current
    weights (before its step) and each chain's skill."""
    later_x = agent.perturb(agent.disc_input(batch, "later_"))
    skill = batch["skill"].repeat(later_x.shape[0])  # later_x flattened: row k * batch + r
    return losses.diayn_reward(agent.stages["later_logits"](later_x), skill, agent.log_p_z).view(later_x.shape[:2])

  @staticmethod
  def _actor_backward(agent, x, weights, log_alpha, batch):
    """The actor's loss and its gradient (the critic's weights get none), the entropy, alpha's loss
    and gradient; on the current stream, which draws the policy's noise."""
    noise_pi = _noise(batch, "noise_pi")
    agent.critic.requires_grad_(False)  # the actor loss needs gradients through Q's input only
    try:  # a failed capture must not leave the critic frozen for the eager fallback
      loss, entropy, alpha_loss, alpha_grad = agent.stages["actor"](x, weights, log_alpha, noise_pi)
      agent.actor_opt.zero_grad(set_to_none=True)
      loss.backward(agent.unit_grad)
    finally:
      agent.critic.requires_grad_(True)
    return loss, entropy, alpha_loss, alpha_grad

  @staticmethod
  def _alpha_step(agent, alpha_loss, alpha_grad) -> torch.Tensor:
    """Adam on log alpha from the actor stage's gradient; alpha's loss, or zero when alpha is fixed."""
    if agent.alpha_opt is None:
      return agent.fixed_alpha_loss
    agent.log_alpha.grad = alpha_grad
    agent.alpha_opt.step()
    return alpha_loss
