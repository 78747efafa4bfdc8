"""n-step critic targets (--sac.n-step): the replay's chains of successors, the target against a
by-hand loop over its formula, the one-step path unchanged, the flag, and a short training run."""

import dataclasses
import math

import pytest
import torch

from diayn_warp.diayn import DiscriminatorConfig, SACConfig
from diayn_warp.diayn.replay import ReplayBuffer
from diayn_warp.diayn.skills import policy_input
from tests.run_configs import small_agent, small_agent_batch

GAMMA = 0.9  # far from 1: a wrong power of gamma shows


def _written(worlds: int, steps: int, done=lambda step, world: (0, 0, 1)) -> list[dict]:
  """The rows a run of `worlds` worlds writes in `steps` steps, in write order (one per world per
  step, as the runner writes them): obs[0] is the row's write index, done(step, world) gives its
  (terminated, truncated, valid), and a world's skill changes after each episode's end."""
  g = torch.Generator().manual_seed(0)
  skill, rows = [w % 3 for w in range(worlds)], []
  for step in range(steps):
    for w in range(worlds):
      terminated, truncated, valid = done(step, w)
      obs, next_obs = torch.randn(4, generator=g), torch.randn(4, generator=g)
      obs[0] = len(rows)
      rows.append(
        dict(
          obs=obs,
          next_obs=next_obs,
          feat=obs * 0.5,
          next_feat=next_obs * 0.5,
          action=torch.rand(2, generator=g) * 2 - 1,
          skill=torch.tensor(skill[w]),
          terminated=torch.tensor(float(terminated)),
          truncated=torch.tensor(float(truncated)),
          valid=torch.tensor(float(valid)),
          reward=torch.randn((), generator=g),
        )
      )
      if terminated or truncated:
        skill[w] = (skill[w] + 1) % 3
  return rows


def _buffer(capacity: int, worlds: int, rows: list[dict], n_step: int | None, store_reward: bool) -> ReplayBuffer:
  """The rows in a ring of `capacity`, written a step at a time (n_step None: the default buffer)."""
  chains = {} if n_step is None else dict(n_step=n_step, stride=worlds)
  replay = ReplayBuffer(capacity, 4, 4, 2, "cpu", store_reward=store_reward, **chains)
  for start in range(0, len(rows), worlds):
    step = rows[start : start + worlds]
    columns = {key: torch.stack([row[key] for row in step]) for key in step[0]}
    if not store_reward:
      del columns["reward"]
    replay.add(**columns)
  return replay


# Two worlds, 11 steps into a ring of 16 rows (it wraps). World 0 terminates at step 7 and is cut
# off at step 9; world 1 diverges at step 8 (an invalid row, its flags left clear to test the rule alone).
def _flags(step: int, world: int) -> tuple[int, int, int]:
  return (int((step, world) == (7, 0)), int((step, world) == (9, 0)), int((step, world) != (8, 1)))


@pytest.mark.parametrize("reward", ["stored", "next_state", "state"])
def test_the_n_step_target_is_the_formulas_by_a_python_loop(reward):
  """y = sum_{k<m} gamma^k r_k + gamma^m (1 - terminated_{m-1}) V(s'_{m-1}, z), the chain of m <= 3
  rows stopping after a terminated or truncated row and before an invalid one; r_k the stored
  reward or the discriminator's before its step. The discriminator's loss stays the sampled rows'."""
  from diayn_warp.diayn import losses

  worlds, n = 2, 3
  rows = _written(worlds, 11, _flags)
  replay = _buffer(16, worlds, rows, n, store_reward=reward == "stored")
  agent, ref = (small_agent(n_step=n, gamma=GAMMA) for _ in range(2))  # alike: seeded
  for a in (agent, ref):
    a.disc_cfg = DiscriminatorConfig(hidden=(16,), on="state" if reward == "state" else "next_state")
  torch.manual_seed(1)
  batch = replay.sample(256)
  g = torch.Generator().manual_seed(2)
  batch.update(noise_next=torch.randn(256, 2, generator=g), noise_pi=torch.randn(256, 2, generator=g))

  def reward_of(j: int, z: torch.Tensor) -> float:
    if reward == "stored":
      return rows[j]["reward"].item()
    features = rows[j]["next_feat" if reward == "next_state" else "feat"]
    return ref.reward(features[None], z[None]).item()

  expected, bootstrap_obs, discounts, kinds = [], [], [], set()
  for b, i in enumerate(batch["obs"][:, 0].long().tolist()):
    z, y, m = batch["skill"][b], 0.0, 0
    for k in range(n):
      j = i + k * worlds  # the row of the same world k steps later
      if k and not rows[j]["valid"]:
        kinds.add("invalid")
        break
      y += GAMMA**k * reward_of(j, z)
      last, m = j, k + 1
      if rows[j]["terminated"] or rows[j]["truncated"]:
        kinds.add("terminated" if rows[j]["terminated"] else "truncated")
        break
    else:
      kinds.add("full")
    expected.append(y)
    bootstrap_obs.append(rows[last]["next_obs"])
    discounts.append(GAMMA**m * (1.0 - rows[last]["terminated"].item()))
  assert kinds == {"terminated", "truncated", "invalid", "full"}  # every way a chain ends was drawn
  with torch.no_grad():
    x = policy_input(torch.stack(bootstrap_obs), batch["skill"], 3)
    action, logp = ref.actor.sample(x, batch["noise_next"])
    value = torch.min(*ref.critic_target(x, action)) - ref.alpha * logp
  expected = torch.tensor(expected) + torch.tensor(discounts) * value

  seen, critic_loss = {}, agent.stages["critic_loss"]

  def spy(q1, q2, bootstrap, reward, weights, later=None):
    seen["target"] = reward + later + bootstrap  # critic_loss's target
    return critic_loss(q1, q2, bootstrap, reward, weights, later)

  agent.stages = {**agent.stages, "critic_loss": spy}
  metrics = agent.update(batch)
  torch.testing.assert_close(seen["target"], expected, atol=1e-5, rtol=1e-5)
  weights = losses.mean_weights(batch["valid"])
  disc_loss = losses.discriminator_loss(ref.discriminator, ref.disc_input(batch), batch["skill"], weights)[0]
  assert abs(float(metrics["loss/discriminator"]) - disc_loss.item()) < 1e-6


@pytest.mark.parametrize("steps", [5, 23])  # a part-filled ring, and one wrapped past its end
def test_n_step_samples_only_rows_whose_successors_are_written(steps):
  worlds, n, capacity = 3, 4, 50
  rows = _written(worlds, steps)
  replay = _buffer(capacity, worlds, rows, n, store_reward=False)
  size, min_age = min(len(rows), capacity), (n - 1) * worlds
  torch.manual_seed(0)
  batch = replay.sample(6000)
  ids = batch["obs"][:, 0].long()
  ages = len(rows) - 1 - ids  # 0: the newest row
  assert set(ages.tolist()) == set(range(min_age, size))  # every row old enough, no other
  counts = torch.bincount(ages - min_age).float()
  assert counts.min() > 0.8 * counts.mean() and counts.max() < 1.2 * counts.mean()  # uniform
  for k in range(1, n):  # the same world's rows of the next steps, whole
    assert torch.equal(batch["later_obs"][k - 1][:, 0].long(), ids + k * worlds)
    assert torch.equal(batch["later_next_feat"][k - 1], torch.stack([rows[i + k * worlds]["next_feat"] for i in ids]))
  assert torch.equal(batch["skill"], torch.stack([rows[i]["skill"] for i in ids]))
  assert replay.can_sample(size - min_age) and not replay.can_sample(size - min_age + 1)


def test_an_n_step_replay_refuses_what_it_cannot_sample():
  with pytest.raises(ValueError, match=r"^replay n_step must be >= 1 \(got 0\)$"):
    ReplayBuffer(10, 4, 4, 2, "cpu", n_step=0)
  with pytest.raises(ValueError, match="needs the rows one step writes as its stride"):
    ReplayBuffer(10, 4, 4, 2, "cpu", n_step=2)
  with pytest.raises(ValueError, match="cannot hold a row and its 2 successors 5 rows apart"):
    ReplayBuffer(10, 4, 4, 2, "cpu", n_step=3, stride=5)
  with pytest.raises(ValueError, match=r"^--sac.n-step must be >= 1 \(got 0\)$"):
    SACConfig(n_step=0).validate()
  with pytest.raises(ValueError, match=r"^--sac.n-step must be an integer \(got float 2.0\)$"):
    SACConfig(n_step=2.0).validate()


def test_one_step_updates_are_todays_and_n_step_chains_cut_at_their_first_row_match_them():
  """n_step=1 samples and updates as the default; an n-step batch whose every chain ends at its
  first row (terminated, truncated, or an invalid successor) gives bit for bit the one-step update
  of its first rows, whatever its later rows hold."""
  rows = _written(2, 6)
  default, one = (_buffer(12, 2, rows, n, store_reward=False) for n in (None, 1))
  torch.manual_seed(0)
  drawn = default.sample(64)
  torch.manual_seed(0)
  same = one.sample(64)
  assert drawn.keys() == same.keys() and all(torch.equal(drawn[k], same[k]) for k in drawn)

  batch, g = small_agent_batch(5)
  cut = torch.arange(32) % 3
  batch.update(terminated=(cut == 0).float(), truncated=(cut == 1).float())
  later = {
    "later_obs": torch.randn(2, 32, 4, generator=g),
    "later_next_obs": torch.randn(2, 32, 4, generator=g) * 100,
    "later_action": torch.rand(2, 32, 2, generator=g),
    "later_terminated": torch.zeros(2, 32),
    "later_truncated": torch.zeros(2, 32),
    "later_valid": torch.stack([(cut != 2).float(), torch.ones(32)]),
  }
  later["later_feat"], later["later_next_feat"] = later["later_obs"] * 50, later["later_next_obs"]
  agents = {n: small_agent(lr=1e-2, autotune_alpha=True, n_step=n) for n in (1, 3)}
  assert all(torch.equal(a, b) for a, b in zip(agents[1].state_dict().values(), agents[3].state_dict().values()))
  metrics = {1: agents[1].update(batch), 3: agents[3].update({**batch, **later})}
  assert all(torch.equal(metrics[1][key], metrics[3][key]) for key in metrics[1])
  assert all(torch.equal(a, b) for a, b in zip(agents[1].state_dict().values(), agents[3].state_dict().values()))
  with pytest.raises(ValueError, match=r"^sac.n_step 3 needs batches of rows with their 2 successors .* has 0$"):
    agents[3].update(batch)
  with pytest.raises(ValueError, match=r"^sac.n_step 1 needs batches of rows with their 0 successors .* has 2$"):
    agents[1].update({**batch, **later})


def test_compiled_n_step_stages_update_like_the_eager_ones():
  """The chain, the later rows' logits and their return trace as whole graphs (fullgraph) and,
  through AOTAutograd without a code generator, reproduce the eager n-step update."""
  rows = _written(2, 12, lambda step, world: (int(step % 5 == 4), int(step % 7 == 6), int(step != 8)))
  replay = _buffer(24, 2, rows, 3, store_reward=False)
  eager, compiled = (small_agent(lr=1e-2, autotune_alpha=True, n_step=3, gamma=GAMMA) for _ in range(2))
  compiled.stages = compiled.compiled_stages(backend="aot_eager")
  for i in range(2):
    torch.manual_seed(10 + i)
    batch = replay.sample(64)
    torch.manual_seed(20 + i)
    m_eager = eager.update(batch)
    torch.manual_seed(20 + i)
    m_compiled = compiled.update(batch)
    assert all(abs(float(m_eager[key]) - float(m_compiled[key])) <= 1e-6 for key in m_eager)
  for a, b in zip(eager.state_dict().values(), compiled.state_dict().values()):
    torch.testing.assert_close(a, b, atol=1e-6, rtol=0)


def test_the_n_step_flag_is_read_checked_and_absent_from_older_configs_as_one(capsys, tmp_path, monkeypatch):
  from diayn_warp import cli
  from diayn_warp.train import TrainConfig
  from tests.cli_errors import one_line_error

  err = one_line_error(capsys, ["train", "--device", "cpu", "--sac.n-step", "0"], tmp_path, monkeypatch)
  assert err == "--sac.n-step must be >= 1 (got 0)"
  argv = ["train", "--device", "cpu", "--sac.n-step", "2", "--worlds", "16", "--batch-size", "8", "--buffer-size", "20"]
  assert one_line_error(capsys, argv, tmp_path, monkeypatch) == (
    "--buffer-size (20) must hold --batch-size (8) rows beside the newest 16, which wait for their next steps "
    "under --sac.n-step 2: no update could run"
  )
  seen = []
  monkeypatch.setattr(cli, "_dispatch", lambda config, given: seen.append(config))
  assert cli.main(["train", "--device", "cpu", "--sac.n-step", "3"]) == 0 and seen[-1].sac.n_step == 3
  saved = TrainConfig().to_json()  # as a run saved before the flag: no n_step
  del saved["sac"]["n_step"]
  loaded = TrainConfig.from_json(saved)
  assert loaded.sac.n_step == 1 and loaded.filled_in(saved) == ["sac.n_step = 1"]


def test_a_point_nav_run_with_three_step_targets_trains(tmp_path):
  from diayn_warp.train import train
  from tests.test_train import _four_worlds

  cfg = dataclasses.replace(_four_worlds(tmp_path), sac=SACConfig(hidden=(64, 64), n_step=3))
  record = train(cfg).last_record
  # Updates wait for batch 8 + the newest 2 x 4 rows: from the 4th of the 10 steps, 2 per step.
  assert record["updates"] == 14
  losses = {key: value for key, value in record.items() if key.startswith(("loss/", "train/"))}
  assert len(losses) == 8 and all(math.isfinite(value) for value in losses.values()), losses
