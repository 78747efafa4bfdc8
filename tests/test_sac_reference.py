"""DIAYNAgent.update against an independent plain-PyTorch SAC + discriminator on the same weights,
batches and noise: every parameter after 1 and 5 updates, and every update's reported losses.

The reference is textbook SAC (Haarnoja et al. 2018; CleanRL's sac_continuous_action), in float64
with torch.optim.Adam, and calls none of the agent's loss functions: twin Q with a min target;
a tanh-squashed Gaussian scaled to the action bounds, its log-density from torch.distributions
(Normal through TanhTransform and AffineTransform: the log(scale * (1 - tanh(u)^2)) correction);
alpha * log pi in the target and in the actor's loss; bootstrapping cut by `terminated` only
(truncations bootstrap); Polyak targets (tau); alpha's loss -log_alpha * (log pi + target entropy);
the critic's loss the sum of both critics' MSE. The discriminator's loss is the cross-entropy of
q(z | features); the DIAYN reward log q(z | s') - log p(z) (s with disc.on=state) comes from the
discriminator before its step. Every mean is over the valid rows only: invalid rows are dropped by
boolean indexing, not weighted by zero. update_order=simultaneous takes the actor's gradient from
the critic before its step (the paper's code); sequential from the critic just stepped (CleanRL).
"""

import dataclasses
import functools
import math

import pytest
import torch
import torch.nn.functional as F
from torch.distributions import AffineTransform, Normal, TanhTransform, TransformedDistribution

from diayn_warp.diayn import DIAYNAgent, DiscriminatorConfig, FeatureSpec, SACConfig

OBS, ACT, K, BATCH = 5, 3, 4, 64
LOW, HIGH = torch.tensor([-3.0, -1.0, 0.0]), torch.tensor([3.0, 1.0, 1.0])  # scales 3, 1, 0.5 (log-sum != 0), a bias
HIDDEN = (32, 32)


def agent_params(agent):
  """name -> the agent's tensor in nn.Linear's layout (weight [out, in], bias [out])."""
  actor, linear = agent.actor, torch.nn.Linear
  named = [(f"actor.{i}", m) for i, m in enumerate(m for m in actor.trunk if isinstance(m, linear))]
  named += [("actor.mean", actor.mean), ("actor.log_std", actor.log_std)]
  named += [(f"disc.{i}", m) for i, m in enumerate(m for m in agent.discriminator.net if isinstance(m, linear))]
  out = {f"{name}.{kind}": getattr(m, attr) for name, m in named for kind, attr in (("w", "weight"), ("b", "bias"))}
  for tag, twin in (("q", agent.critic), ("q_target", agent.critic_target)):  # [2, in, out] and [2, 1, out]
    for j in (0, 1):
      for i in range(twin.num_layers):
        out[f"{tag}{j}.{i}.w"] = getattr(twin, f"weight_{i}")[j].T
        out[f"{tag}{j}.{i}.b"] = getattr(twin, f"bias_{i}")[j, 0]
  out["log_alpha"] = agent.log_alpha
  return out


class Reference:
  """SAC + discriminator in plain float64 torch, from a copy of an agent's initial online weights."""

  def __init__(self, sac: SACConfig, disc: DiscriminatorConfig, agent: DIAYNAgent):
    self.sac, self.disc_on = sac, disc.on
    self.p = {
      k: torch.nn.Parameter(v.detach().double().clone())
      for k, v in agent_params(agent).items()
      if not k.startswith("q_target")
    }
    self.p["log_alpha"] = torch.nn.Parameter(torch.tensor(math.log(sac.alpha), dtype=torch.float64))
    self.targets = {k.replace("q", "q_target", 1): k for k in self.p if k.startswith("q")}  # target -> online
    self.p.update({target: self.p[online].detach().clone() for target, online in self.targets.items()})
    prefixes = {"actor": ("actor.",), "critic": ("q0.", "q1."), "disc": ("disc.",), "alpha": ("log_alpha",)}
    self.groups = {name: [v for k, v in self.p.items() if k.startswith(p)] for name, p in prefixes.items()}
    self.opt = {name: torch.optim.Adam(g, lr=disc.lr if name == "disc" else sac.lr) for name, g in self.groups.items()}
    self.target_entropy = agent.target_entropy
    self.layers = len(sac.hidden) + 1
    self.scale, self.bias = agent.actor.action_scale.double(), agent.actor.action_bias.double()
    self.num_skills, self.disc_layers = agent.num_skills, len(disc.hidden) + 1

  def mlp(self, x, prefix, layers):
    for i in range(layers):
      x = x @ self.p[f"{prefix}.{i}.w"].T + self.p[f"{prefix}.{i}.b"]
      x = torch.relu(x) if i < layers - 1 else x
    return x

  def pi(self, x, noise):
    """A reparameterised action a = scale * tanh(u) + bias and log pi(a)."""
    h = torch.relu(self.mlp(x, "actor", len(self.sac.hidden)))
    mean, raw = (h @ self.p[f"actor.{head}.w"].T + self.p[f"actor.{head}.b"] for head in ("mean", "log_std"))
    lo, hi = self.sac.log_std_min, self.sac.log_std_max
    std = (lo + 0.5 * (hi - lo) * (torch.tanh(raw) + 1)).exp()  # CleanRL's log-std squash
    squash = [TanhTransform(cache_size=1), AffineTransform(self.bias, self.scale, cache_size=1)]
    a = mean + std * noise
    for t in squash:
      a = t(a)  # cached: log_prob inverts through the cache, not atanh
    return a, TransformedDistribution(Normal(mean, std), squash).log_prob(a).sum(-1)

  def qs(self, x, a, tag="q"):
    xa = torch.cat([x, a], -1)
    return [self.mlp(xa, f"{tag}{j}", self.layers).squeeze(-1) for j in (0, 1)]

  def step(self, name, loss):
    self.opt[name].zero_grad()
    loss.backward(inputs=self.groups[name])
    self.opt[name].step()

  def update(self, batch):
    b = {k: v.double() if v.is_floating_point() else v for k, v in batch.items()}
    valid = b["valid"] > 0.5
    b = {k: v[valid] for k, v in b.items()}  # the valid rows only
    z = F.one_hot(b["skill"], self.num_skills).double()
    x, x_next = torch.cat([b["obs"], z], -1), torch.cat([b["next_obs"], z], -1)
    alpha = self.p["log_alpha"].detach().exp()
    logits = self.mlp(b["next_feat" if self.disc_on == "next_state" else "feat"], "disc", self.disc_layers)
    disc_loss = F.cross_entropy(logits, b["skill"])
    reward = F.log_softmax(logits, -1).detach().gather(1, b["skill"][:, None]).squeeze(1) - math.log(
      1 / self.num_skills
    )
    with torch.no_grad():
      a_next, logp_next = self.pi(x_next, b["noise_next"])
      soft_v = torch.min(*self.qs(x_next, a_next, "q_target")) - alpha * logp_next
      y = reward + self.sac.gamma * (1 - b["terminated"]) * soft_v
    q0, q1 = self.qs(x, b["action"])
    critic_loss = F.mse_loss(q0, y) + F.mse_loss(q1, y)

    def actor_loss():
      a, logp = self.pi(x, b["noise_pi"])
      return (alpha * logp - torch.min(*self.qs(x, a))).mean(), logp.detach()

    if self.sac.update_order == "simultaneous":
      loss_pi, logp = actor_loss()
      self.step("actor", loss_pi)  # its gradient read the critic before the critic's step
    self.step("critic", critic_loss)
    with torch.no_grad():
      for target, online in self.targets.items():
        self.p[target].mul_(1 - self.sac.tau).add_(self.sac.tau * self.p[online])
    if self.sac.update_order == "sequential":
      loss_pi, logp = actor_loss()
      self.step("actor", loss_pi)
    alpha_loss = torch.zeros((), dtype=torch.float64)
    if self.sac.autotune_alpha:
      alpha_loss = (-self.p["log_alpha"] * (logp + self.target_entropy)).mean()
      self.step("alpha", alpha_loss)
    self.step("disc", disc_loss)
    accuracy = (logits.argmax(-1) == b["skill"]).double().mean()
    metrics = {
      "loss/critic": critic_loss,
      "loss/actor": loss_pi,
      "loss/alpha": alpha_loss,
      "loss/discriminator": disc_loss,
      "train/reward": reward.mean(),
      "train/entropy": -logp.mean(),
      "train/disc_accuracy": accuracy,
      "train/q": q0.mean(),
    }
    return {key: value.detach() for key, value in metrics.items()}


def make_batch(seed):
  """Terminated rows, truncated rows (which still bootstrap) and invalid rows (finite values, far
  from the valid ones: any leak into a mean shows); features unlike the observations."""
  g = torch.Generator().manual_seed(1000 + seed)
  randn = functools.partial(torch.randn, generator=g)
  flags, action = torch.rand(3, BATCH, generator=g), torch.rand(BATCH, ACT, generator=g) * (HIGH - LOW) + LOW
  b = dict(
    obs=randn(BATCH, OBS),
    next_obs=randn(BATCH, OBS),
    feat=randn(BATCH, OBS),
    next_feat=randn(BATCH, OBS),
    action=action,
    skill=torch.randint(K, (BATCH,), generator=g),
    terminated=(flags[0] < 0.25).float(),
    truncated=(flags[1] < 0.25).float(),
    valid=(flags[2] > 0.2).float(),
    noise_next=randn(BATCH, ACT),
    noise_pi=randn(BATCH, ACT),
  )
  invalid = b["valid"] == 0
  for key in ("obs", "next_obs", "feat", "next_feat"):
    b[key][invalid] = b[key][invalid] * 10 + 20
  b["action"][invalid] = HIGH  # on the bound
  truncated_only = b["truncated"] * (1 - b["terminated"])
  assert invalid.any() and (truncated_only * b["valid"]).any() and (b["terminated"] * b["valid"]).any()
  return b


@pytest.fixture(autouse=True)
def one_thread():
  """Rows of 32 wide layers gain nothing from threads; on a busy 2-core CPU two made this 5x slower."""
  threads = torch.get_num_threads()
  torch.set_num_threads(1)
  yield
  torch.set_num_threads(threads)


CASES = [(order, autotune, "next_state") for order in ("simultaneous", "sequential") for autotune in (False, True)]


@pytest.mark.parametrize("order, autotune, on", [*CASES, ("simultaneous", True, "state")])
def test_update_matches_a_plain_pytorch_sac_reference(order, autotune, on):
  """Every parameter (actor, critics, target critics, discriminator, log-alpha) within atol 2e-6 +
  rtol 1e-5 of the reference's after 1 and 5 updates (float32 against float64: 8e-8 measured here,
  4.6e-7 in the review's cases), and every update's losses and metrics within rtol 1e-5."""
  sac = SACConfig(hidden=HIDDEN, lr=1e-3, gamma=0.97, tau=0.05, alpha=0.2, autotune_alpha=autotune, update_order=order)
  disc = DiscriminatorConfig(hidden=HIDDEN, lr=2e-3, on=on)
  torch.manual_seed(0)
  features = FeatureSpec.resolve(disc, [f"o{i}" for i in range(OBS)])
  agent = DIAYNAgent(OBS, ACT, K, features, LOW.tolist(), HIGH.tolist(), sac, disc, "cpu")
  ref = Reference(sac, disc, agent)
  for step in range(1, 6):
    batch = make_batch(step)
    ours, theirs = agent.update({k: v.clone() for k, v in batch.items()}), ref.update(batch)
    assert ours.keys() == theirs.keys()
    for key, value in theirs.items():
      assert float(ours[key]) == pytest.approx(float(value), rel=1e-5, abs=1e-6), f"{key} of update {step}"
    if step in (1, 5):
      agent_now = agent_params(agent)
      assert agent_now.keys() == ref.p.keys()
      for name, value in ref.p.items():
        torch.testing.assert_close(
          agent_now[name].detach().double(),
          value.detach(),
          atol=2e-6,
          rtol=1e-5,
          msg=lambda m, where=f"{name} after {step} update(s)": f"{where}: {m}",
        )


def reference_metrics(agent: DIAYNAgent, sac: SACConfig, disc: DiscriminatorConfig, batch) -> dict[str, float]:
  """The reference's losses and metrics for one update of `agent` as it stands (online and target
  weights, alpha) on `batch`."""
  ref = Reference(sac, disc, agent)
  now = agent_params(agent)
  with torch.no_grad():
    for name in ref.targets:
      ref.p[name].copy_(now[name].detach().double())
    ref.p["log_alpha"].copy_(agent.log_alpha.detach().double())
  return {key: float(value) for key, value in ref.update({k: v.detach().clone() for k, v in batch.items()}).items()}


def test_a_runs_logged_metrics_are_the_losses_recomputed_from_its_batches(tmp_path):
  """What a run logs (the device sums of every update since the last record, over their count) is
  the mean of the reference's losses and metrics, each recomputed from the batch that update drew
  and the weights it started from."""
  from diayn_warp.train import Runner
  from tests.run_configs import small_run_config, tiny_disc, tiny_sac

  sac, disc = dataclasses.replace(tiny_sac(), autotune_alpha=True), tiny_disc()
  runner = Runner(
    small_run_config(
      tmp_path,
      worlds=4,
      skills=3,
      learning_starts=0,
      batch_size=32,
      sac=sac,
      disc=disc,
      updates_per_iteration=2,
      export=False,
    )
  )
  sample, update, g = runner.replay.sample, runner.agent.update, torch.Generator().manual_seed(5)
  expected = []

  def sample_with_noise(n):
    batch = sample(n)
    act = batch["action"].shape[1]
    return {**batch, "noise_next": torch.randn(n, act, generator=g), "noise_pi": torch.randn(n, act, generator=g)}

  def checked_update(batch, update_discriminator=True, sums=None):
    expected.append(reference_metrics(runner.agent, runner.cfg.sac, runner.cfg.disc, batch))
    return update(batch, update_discriminator, sums)

  runner.replay.sample, runner.agent.update = sample_with_noise, checked_update
  while runner.replay.size < 32:
    runner.collect()
  for _ in range(3):
    runner.collect()
    runner.update()
  record = runner._log(0.0, 0.0)
  assert len(expected) == 6
  for key in DIAYNAgent.METRICS:
    mean = sum(e[key] for e in expected) / len(expected)
    assert record[key] == pytest.approx(mean, rel=1e-5, abs=1e-6), key
  assert max(abs(e["loss/critic"] - expected[0]["loss/critic"]) for e in expected) > 1e-3  # six different updates
