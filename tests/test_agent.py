"""The agent's update on the CPU: the order of its steps, its reward, alpha's step, its compiled sums."""

import math

import pytest
import torch

from tests.run_configs import small_agent, small_agent_batch


@pytest.mark.parametrize("rows, partial", [(8192, True), (100, False)])
def test_compiled_batch_sum_is_partial_sums_of_128_rows(rows, partial):
  """Under torch.compile a loss's masked mean sums 128-row partials first (inductor would run a
  batch sum of <= 8192 rows in one GPU program); the value stays the eager sum's."""
  from diayn_warp.diayn.losses import weighted_mean

  graphs = []

  def keep_graph(gm, example_inputs):
    graphs.append(gm.code)
    return gm.forward

  g = torch.Generator().manual_seed(3)
  x, w = torch.randn(rows, generator=g), torch.rand(rows, generator=g)
  compiled = torch.compile(weighted_mean, backend=keep_graph, fullgraph=True, dynamic=False)(x, w)
  exact = (x.double() * w.double()).sum().item()
  assert abs(compiled.item() - exact) <= 1e-4 * max(1.0, abs(exact))
  assert abs(weighted_mean(x, w).item() - exact) <= 1e-4 * max(1.0, abs(exact))
  assert ("reshape" in graphs[0]) == partial


@pytest.mark.parametrize("order", ["simultaneous", "sequential"])
def test_update_order_decides_which_critic_the_actor_loss_reads(order):
  """simultaneous: the actor's gradient comes from the critic before this update's step (the paper's
  code); sequential: from the critic just stepped. The critic's step is the same either way."""
  from diayn_warp.diayn.skills import policy_input

  def agent(update_order):
    return small_agent(lr=1e-2, update_order=update_order)

  batch, _ = small_agent_batch(0)
  trained = agent(order)
  trained.update(batch)

  def reference(critic_first: bool):
    """The actor's step by hand, from the critic before or after the critic's step."""
    ref = agent(order)
    x, x_next = (policy_input(batch[key], batch["skill"], 3) for key in ("obs", "next_obs"))
    weights = torch.full((32,), 1 / 32)
    if critic_first:
      reward = ref.reward(batch["next_feat"], batch["skill"])
      q1, q2 = ref.stages["critic_q"](x, batch["action"])
      bootstrap = ref.stages["critic_targets"](x_next, batch["terminated"], ref.alpha, batch["noise_next"])
      loss = ref.stages["critic_loss"](q1, q2, bootstrap, reward, weights)[0]
      loss.backward()
      ref.critic_opt.step()
    ref.critic.requires_grad_(False)
    loss = ref.stages["actor"](x, weights, ref.log_alpha.detach(), batch["noise_pi"])[0]
    loss.backward()
    ref.actor_opt.step()
    return ref

  before, after = reference(critic_first=False), reference(critic_first=True)
  expected, other = (before, after) if order == "simultaneous" else (after, before)
  gap = max((a - b).abs().max().item() for a, b in zip(before.actor.parameters(), after.actor.parameters()))
  assert gap > 1e-4  # the two orders are told apart by the actor's weights
  assert max((a - b).abs().max().item() for a, b in zip(trained.actor.parameters(), expected.actor.parameters())) < 1e-6
  assert max((a - b).abs().max().item() for a, b in zip(trained.actor.parameters(), other.actor.parameters())) > gap / 2
  assert max((a - b).abs().max().item() for a, b in zip(trained.critic.parameters(), after.critic.parameters())) < 1e-6


@pytest.mark.parametrize("order", ["simultaneous", "sequential"])
def test_fresh_noise_is_drawn_next_state_first_as_from_the_global_generator(order):
  """Without noise columns the update draws noise_next, then noise_pi, from torch's generator (each
  on the stream that reads it on CUDA): the same update as one given those two draws as columns."""

  def agent():
    return small_agent(lr=1e-2, update_order=order)

  batch, _ = small_agent_batch(1, noise=False)
  fresh, given, swapped = agent(), agent(), agent()
  torch.manual_seed(7)
  fresh.update(batch)
  torch.manual_seed(7)
  first, second = torch.randn(32, 2), torch.randn(32, 2)
  given.update({**batch, "noise_next": first, "noise_pi": second})
  swapped.update({**batch, "noise_next": second, "noise_pi": first})

  def gap(a, b, net):
    return max((p - q).abs().max().item() for p, q in zip(getattr(a, net).parameters(), getattr(b, net).parameters()))

  for net in ("actor", "critic"):
    assert gap(fresh, given, net) < 1e-7
    assert gap(fresh, swapped, net) > 1e-4  # the order of the two draws shows in the weights


def test_a_stored_reward_replaces_the_discriminators():
  """With a "reward" column (a task reward for fine-tuning, or one stored at collection) the critic
  learns from it: the same critic step as a by-hand one from that reward, not the discriminator's."""
  from diayn_warp.diayn.skills import policy_input

  def agent():
    return small_agent(lr=1e-2, autotune_alpha=True)

  batch, g = small_agent_batch(3)
  batch["reward"] = torch.rand(32, generator=g) * 5 + 10
  trained, ref = agent(), agent()
  metrics = trained.update(batch)
  assert abs(float(metrics["train/reward"]) - batch["reward"].mean().item()) < 1e-5  # not a log-probability (<= log 3)
  x, x_next = (policy_input(batch[key], batch["skill"], 3) for key in ("obs", "next_obs"))
  q1, q2 = ref.stages["critic_q"](x, batch["action"])
  bootstrap = ref.stages["critic_targets"](x_next, batch["terminated"], ref.alpha, batch["noise_next"])
  ref.stages["critic_loss"](q1, q2, bootstrap, batch["reward"], torch.full((32,), 1 / 32))[0].backward()
  ref.critic_opt.step()
  assert max((a - b).abs().max().item() for a, b in zip(trained.critic.parameters(), ref.critic.parameters())) < 1e-6


def test_alpha_steps_on_the_gradient_of_its_loss():
  """Auto-tuned alpha: the actor's stage returns alpha's loss, -log_alpha * (log pi + target
  entropy) averaged over the valid rows, and its gradient; the step is torch Adam's on that loss.
  A fixed alpha is not stepped and its loss reads 0."""
  from diayn_warp.diayn.skills import policy_input

  agent = small_agent(lr=0.05, alpha=0.2, autotune_alpha=True)
  batch, _ = small_agent_batch(0)
  batch["valid"] = (torch.arange(32) % 5 != 0).float()
  with torch.no_grad():
    _, logp = agent.actor.sample(policy_input(batch["obs"], batch["skill"], 3), batch["noise_pi"])
  log_alpha = agent.log_alpha.detach().clone().requires_grad_(True)
  valid = batch["valid"].bool()
  loss = -(log_alpha * (logp[valid] + agent.target_entropy)).mean()
  reference = torch.optim.Adam([log_alpha], lr=0.05)
  loss.backward()
  reference.step()
  metrics = agent.update(batch)
  expected = float(loss.detach())
  assert abs(float(metrics["loss/alpha"]) - expected) <= 1e-5 * max(1.0, abs(expected))
  assert abs(float(metrics["train/entropy"]) + float(logp[valid].mean())) <= 1e-5
  assert torch.allclose(agent.log_alpha.grad, log_alpha.grad, atol=1e-6)  # Adam's first step alone is ~lr * sign
  stepped = float(agent.log_alpha.detach())
  assert abs(stepped - float(log_alpha.detach())) <= 1e-6
  assert abs(stepped - math.log(0.2)) > 0.04  # one step of lr 0.05 moved it
  # a fixed alpha stays put and reports no loss
  fixed = small_agent(alpha=0.2)
  for _ in range(2):
    assert float(fixed.update(batch)["loss/alpha"]) == 0.0
  assert float(fixed.log_alpha.detach()) == float(torch.tensor(math.log(0.2))) and fixed.log_alpha.grad is None
  # each backward pass starts from the agents' made-once unit gradient: nothing wrote into it
  assert float(agent.unit_grad) == 1.0 and float(fixed.unit_grad) == 1.0


def test_stream_priorities_name_the_side_streams_only():
  """The capturing stream's priority is CapturedStep's; the agent takes its side streams' by name."""

  agent = small_agent()
  agent.use_stream_priorities({"actor": -1, "target": -1})
  assert agent.schedule.side_streams(torch.device("cpu")) == (None, None, None)  # the CPU runs the branches in order
  with pytest.raises(ValueError, match=r"unknown streams \['main'\]; the side streams are actor, disc, target"):
    agent.use_stream_priorities({"main": -1})


def test_an_eager_update_cut_short_after_its_steps_began_counts_them_once_on_retry():
  """An eager update interrupted after the optimizers' bias corrections (a second Ctrl-C) has
  counted its steps on the device; the retry takes them, as one update would (a failed CUDA
  graph capture ran none of them and begins them again: the capture path, CUDA only)."""

  batch, _ = small_agent_batch(1)
  # warp_kernel: the GPU's step, whose counts and bias corrections a kernel begins early
  once, cut = (small_agent(warp_kernel=True, lr=1e-2, autotune_alpha=True) for _ in range(2))
  once.update(batch)
  disc_stage = cut.stages["disc"]

  def interrupted(*args):
    cut.stages["disc"] = disc_stage
    raise KeyboardInterrupt

  cut.stages["disc"] = interrupted
  with pytest.raises(KeyboardInterrupt):
    cut.update(batch)
  cut.update(batch)
  for name in ("actor", "critic", "disc", "alpha"):
    opt = getattr(cut, f"{name}_opt")
    assert float(opt._step) == 1.0, name
    assert (opt.flat.buffer - getattr(once, f"{name}_opt").flat.buffer).abs().max().item() < 1e-6, name


@pytest.mark.parametrize("spacing, noise, told_apart", [(0.1, 0.0, True), (0.1, 1.0, False), (10.0, 1.0, True)])
def test_disc_noise_blurs_skills_closer_than_its_std(spacing, noise, told_apart):
  """--disc.noise: the discriminator trains on, and rewards, features plus Gaussian noise of that
  std. Three skills whose features lie `spacing` apart are told apart (reward near log 3) unless
  the noise is wider than the spacing (reward near 0, accuracy near chance); evaluation's clean
  features are then still classified, by the blurred classifier, to the nearest skill."""
  agent = small_agent(lr=1e-3, disc={"noise": noise, "lr": 3e-2})
  batch, _ = small_agent_batch(4)
  feat = torch.zeros(32, 4)
  feat[:, 0] = spacing * batch["skill"].float()
  batch["feat"] = batch["next_feat"] = feat
  accuracy, reward = [], []
  for _ in range(400):
    metrics = agent.update(batch)
    accuracy.append(metrics["train/disc_accuracy"].item())
    reward.append(metrics["train/reward"].item())
  accuracy, reward = sum(accuracy[-50:]) / 50, sum(reward[-50:]) / 50
  if told_apart:
    assert accuracy >= 0.9 and reward >= math.log(3) - 0.25
  else:
    assert accuracy <= 0.6 and abs(reward) <= 0.2
  clean = (agent.discriminator(feat).argmax(-1) == batch["skill"]).float().mean().item()
  assert clean >= 0.9 if told_apart else clean < 1.0


def test_disc_noise_must_be_a_finite_non_negative_std():
  from diayn_warp.diayn.config import DiscriminatorConfig

  for bad in (-0.5, float("inf")):
    with pytest.raises(ValueError, match="--disc.noise"):
      DiscriminatorConfig(noise=bad).validate()


def test_disc_noise_decay_holds_then_falls_linearly_to_zero_on_the_device():
  """--disc.noise-decay START END: the std is --disc.noise up to START, falls linearly, is 0 from
  END on; the agent's device copy (what a captured update reads) follows it."""
  agent = small_agent(disc={"noise": 0.4, "noise_decay": (1000, 3000)})
  seen = []
  for steps in (0, 1000, 1500, 2000, 3000, 9000):
    agent.set_disc_noise(steps)
    seen.append(round(agent.disc_noise.item(), 6))
  assert seen == [0.4, 0.4, 0.3, 0.2, 0.0, 0.0]
  batch, _ = small_agent_batch(5)
  assert torch.equal(agent.perturb(batch["next_feat"]), batch["next_feat"])  # std 0: clean features


def test_disc_noise_final_is_where_the_decay_ends_and_stays():
  """--disc.noise-final F: the decay falls linearly from --disc.noise to F and holds F, so the
  features stay noisy (the channel never closes) where with F = 0 they would be clean."""
  agent = small_agent(disc={"noise": 0.4, "noise_decay": (1000, 3000), "noise_final": 0.1})
  seen = []
  for steps in (0, 1000, 2000, 3000, 9000):
    agent.set_disc_noise(steps)
    seen.append(round(agent.disc_noise.item(), 6))
  assert seen == [0.4, 0.4, 0.25, 0.1, 0.1]
  batch, _ = small_agent_batch(5)
  torch.manual_seed(0)
  spread = (agent.perturb(batch["next_feat"]) - batch["next_feat"]).std().item()
  assert 0.08 < spread < 0.12  # std 0.1 estimated from the batch's 32 x 4 entries


@pytest.mark.parametrize(
  "fields, message",
  [
    ({"noise": 0.3, "noise_decay": (5, 2)}, "START END with 0 <= START <= END"),
    ({"noise": 0.0, "noise_decay": (0, 10)}, "pass --disc.noise STD > 0"),
    ({"noise": 0.3, "noise_final": 0.1}, "--disc.noise-final is where --disc.noise-decay ends"),
    ({"noise": 0.3, "noise_decay": (0, 10), "noise_final": 0.5}, r"must not exceed --disc.noise \(0.3\)"),
  ],
)
def test_disc_noise_decay_refuses_a_schedule_it_cannot_follow(fields, message):
  from diayn_warp.diayn.config import DiscriminatorConfig

  with pytest.raises(ValueError, match=message):
    DiscriminatorConfig(**fields).validate()
