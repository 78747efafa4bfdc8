"""The hierarchical meta-controller (PPO over frozen point_nav skills, CPU): its decisions, advantages and baselines."""

import copy
import json

import pytest
import torch

from diayn_warp.uses.frozen import FrozenSkills
from diayn_warp.uses.hrl import HRLConfig, HRLTrainer
from diayn_warp.uses.rollout import make_env


def _two_skill_goal(bundle, k: int) -> tuple[float, float]:
  """A point reached by running one skill and then another, and passed by no single skill.

  Rolls out every ordered pair of skills (the first for 3 decisions of k steps, then the second)
  and every skill alone, and returns the point of a two-skill path furthest from all single-skill
  paths. Which skills exist depends on training; the goal is reachable by construction.
  """
  frozen = FrozenSkills.load(bundle, "cpu")
  n = frozen.num_skills
  env = make_env(frozen, n * n, "cpu", seed=1)
  first, second = torch.arange(n).repeat_interleave(n), torch.arange(n).repeat(n)
  env.reset()
  path = []
  for t in range(env.max_episode_steps):
    env.step(frozen.act(env.obs, first if t < 3 * k else second))
    path.append(env.final_com_xy.clone())
  path = torch.stack(path, 1)  # [world, t, 2]
  single = path[first == second].reshape(-1, 2)
  pair_points = path[first != second].reshape(-1, 2)
  clearance = torch.cdist(pair_points, single).min(1).values
  best = int(clearance.argmax())
  assert clearance[best] > 1.0, f"every two-skill point lies within {clearance[best]:.2f} m of a single skill's path"
  return tuple(float(v) for v in pair_points[best])


def test_meta_controller_reaches_the_goal_better_than_random_skills(bundle, tmp_path):
  trainer = HRLTrainer(
    HRLConfig(str(bundle), "point_nav_goal", k=10, iterations=40, device="cpu", out=str(tmp_path), run_name="hrl")
  )
  trainer.task.goal = torch.tensor(_two_skill_goal(bundle, k=10))
  result = trainer.train()
  assert result["meta_success"] > 0.6, result
  assert result["meta_success"] >= result["random_success"] + 0.4
  assert result["meta_return"] > result["random_return"]
  assert result["sampled_success"] >= result["random_success"] + 0.2  # drawing its skills, it still beats chance
  import onnx

  onnx.checker.check_model(str(tmp_path / "hrl" / "meta_controller.onnx"))
  meta_in = onnx.load(str(tmp_path / "hrl" / "meta_controller.onnx")).graph.input[0].type.tensor_type.shape.dim
  assert meta_in[1].dim_value == 4 + 2  # point_nav's observation + the goal offset the task adds
  saved = json.loads((tmp_path / "hrl" / "hrl.json").read_text())
  assert saved["bundle"] == str(bundle.resolve()) and saved["result"]["algorithm"] == "PPO"
  # The task's own measures (hurdles cleared, waypoints reached) are taken at each world's episode
  # end: a measure counting the steps since the task's reset reads the full 100-step episode.
  task, steps = trainer.task, {"n": 0}
  reset = task.reset
  task.reset = lambda: (steps.update(n=0), reset())
  task.metrics = lambda: (
    steps.update(n=steps["n"] + 1),
    {"task_steps": torch.full((trainer.env.num_worlds,), float(steps["n"]))},
  )[1]
  measured = trainer.evaluate()
  assert measured["meta_task_steps"] == measured["sampled_task_steps"] == measured["random_task_steps"] == 100
  assert trainer.env.max_episode_steps == 100


def test_hrl_update_ignores_the_decisions_after_a_worlds_episode_ended(bundle, tmp_path):
  # point_nav never terminates, so end half the worlds' episodes by hand after decision 3: what
  # the batch holds for them after that (here noise, then other noise) must not change the update.
  trainer = HRLTrainer(HRLConfig(str(bundle), "point_nav_goal", k=10, iterations=1, device="cpu", out=str(tmp_path)))
  batch = trainer.episode(trainer._sample)
  ended = torch.arange(trainer.env.num_worlds) % 2 == 0
  batch["done"][3, ended] = True
  batch["done"][4:, ended] = True
  batch["valid"][4:, ended] = False
  assert batch["valid"][:4].all() and not batch["valid"].all()
  start = copy.deepcopy((trainer.meta.state_dict(), trainer.opt.state_dict()))
  generator = torch.Generator().manual_seed(0)
  after = []
  for scale in (1.0, 100.0):
    noisy = dict(batch, obs=batch["obs"].clone(), reward=batch["reward"].clone())
    dead = ~batch["valid"]
    noisy["obs"][dead] = scale * torch.randn(noisy["obs"][dead].shape, generator=generator)
    noisy["reward"][dead] = scale * torch.randn(int(dead.sum()), generator=generator)
    trainer.meta.load_state_dict(start[0])
    trainer.opt.load_state_dict(start[1])
    stats = trainer.update(noisy)
    after.append((torch.cat([p.detach().flatten() for p in trainer.meta.parameters()]), stats))
  assert torch.equal(after[0][0], after[1][0]) and after[0][1] == after[1][1]
  assert not torch.equal(after[0][0], torch.cat([v.flatten() for v in start[0].values()]))  # it did learn
  # One valid decision (one world whose episode ended in its first window): no spread to divide by.
  batch["done"][:] = True
  batch["valid"][:] = False
  batch["valid"][0, 0] = True
  trainer.update(batch)
  assert all(torch.isfinite(p).all() for p in trainer.meta.parameters())


def test_ctrl_c_during_hrl_keeps_the_meta_controller_trained_so_far(bundle, tmp_path):
  import signal

  trainer = HRLTrainer(
    HRLConfig(str(bundle), "point_nav_goal", k=10, iterations=50, device="cpu", out=str(tmp_path), run_name="hrl")
  )
  update, calls = trainer.update, []
  before = signal.getsignal(signal.SIGINT)  # SIG_IGN where a shell started the suite in the background

  def update_then_ctrl_c_at_the_third(batch):
    calls.append(1)
    if len(calls) == 3:
      signal.raise_signal(signal.SIGINT)  # arrives during iteration 3: it finishes, then the run stops
    return update(batch)

  trainer.update = update_then_ctrl_c_at_the_third
  result = trainer.train()
  assert result["interrupted"] and result["iterations"] == 3
  assert len((tmp_path / "hrl" / "curve.jsonl").read_text().splitlines()) == 3
  saved = json.loads((tmp_path / "hrl" / "hrl.json").read_text())["result"]
  assert saved["interrupted"] and saved["iterations"] == 3
  assert (tmp_path / "hrl" / "meta_controller.onnx").stat().st_size > 0
  assert signal.getsignal(signal.SIGINT) is before  # the handler is put back

  def abort(batch):  # a second Ctrl-C: no save; the last run's results must not pass for this one's
    raise KeyboardInterrupt

  trainer.update = abort
  with pytest.raises(KeyboardInterrupt):
    trainer.train()
  assert sorted(p.name for p in (tmp_path / "hrl").iterdir()) == []


def test_an_hrl_decision_holds_its_skill_for_k_steps_and_sums_their_rewards(bundle, tmp_path):
  """The meta-controller's reward for a decision is the task's reward summed over the k env steps the
  skill ran (a window that kept only its last step's reward still trained a controller that passed)."""
  cfg = HRLConfig(str(bundle), "point_nav_x", k=10, worlds=2, iterations=1, device="cpu", out=str(tmp_path))
  trainer = HRLTrainer(cfg)
  task_reward, act = trainer.task.reward, trainer.skills.act
  step_rewards, acted = [], []
  trainer.task.reward = lambda: (step_rewards.append(task_reward()), step_rewards[-1])[1]
  trainer.skills.act = lambda obs, z: (acted.append(z.clone()), act(obs, z))[1]
  chosen = []

  def choose(o):
    chosen.append(torch.tensor([len(chosen) % 6, (len(chosen) + 3) % 6]))
    return chosen[-1]

  batch = trainer.episode(choose)
  assert trainer.decisions == len(chosen) == 10 and len(acted) == len(step_rewards) == 100
  for d in range(10):
    assert all(torch.equal(z, chosen[d]) for z in acted[10 * d : 10 * d + 10])  # one choice, held for k = 10 steps
  assert torch.equal(batch["skill"], torch.stack(chosen))
  windows = torch.stack(step_rewards).reshape(10, 10, 2).sum(1)
  assert torch.allclose(batch["reward"], windows, atol=1e-5) and float(windows.abs().max()) > 0.1


def test_hrl_advantages_are_gae_with_the_configured_gamma_and_lambda(bundle, tmp_path):
  """With a constant value head (V = 1) and one epoch, the first value loss is the mean squared GAE
  advantage over the valid decisions, worked out by hand (lambda = 1 gives 5.75 instead of 4.05)."""
  trainer = HRLTrainer(
    HRLConfig(
      str(bundle),
      "point_nav_goal",
      k=10,
      worlds=2,
      iterations=1,
      epochs=1,
      gamma=0.5,
      gae_lambda=0.5,
      device="cpu",
      out=str(tmp_path),
    )
  )
  with torch.no_grad():
    trainer.meta.value[-1].weight.zero_()
    trainer.meta.value[-1].bias.fill_(1.0)
  # World 0 runs 3 decisions (r = 1, 2, 4, then its episode ends); world 1 ends in its first (r = 2).
  batch = {
    "obs": torch.zeros(3, 2, trainer.meta_obs_dim),
    "skill": torch.zeros(3, 2, dtype=torch.long),
    "reward": torch.tensor([[1.0, 2.0], [2.0, 0.0], [4.0, 0.0]]),
    "done": torch.tensor([[False, True], [False, True], [True, True]]),
    "valid": torch.tensor([[True, True], [True, False], [True, False]]),
  }
  # world 0: delta = (0.5, 1.5, 3), A = (0.5 + 0.25 * 2.25, 1.5 + 0.25 * 3, 3) = (1.0625, 2.25, 3); world 1: A = 1.
  stats = trainer.update(batch)
  assert stats["value_loss"] == pytest.approx((1.0625**2 + 2.25**2 + 3**2 + 1**2) / 4, rel=1e-5)
  assert stats["policy_loss"] == pytest.approx(0.0, abs=1e-6)  # ratio 1, normalized advantages: mean 0


def test_hrl_evaluates_the_greedy_the_sampling_and_a_uniform_random_chooser(bundle, tmp_path):
  """meta_* is the argmax skill, random_* a uniform draw over all K skills (one that never drew the
  last skill, or a 'greedy' one that sampled, passed the end-to-end test)."""
  trainer = HRLTrainer(HRLConfig(str(bundle), "point_nav_goal", k=10, iterations=1, device="cpu", out=str(tmp_path)))
  obs = torch.randn(3000, trainer.meta_obs_dim, generator=torch.Generator().manual_seed(0))
  picks = []

  def episode(choose):
    picks.append(choose(obs))
    return {"reward": torch.full((1, 1), float(len(picks))), "success": torch.zeros(1, dtype=torch.bool), "metrics": {}}

  trainer.episode = episode
  with torch.no_grad():  # a controller with no confident choice, where sampling and argmax differ
    trainer.meta.policy[-1].weight.mul_(0.01)
  result = trainer.evaluate()
  assert (result["meta_return"], result["sampled_return"], result["random_return"]) == (1.0, 2.0, 3.0)
  greedy, sampled, random = picks
  assert torch.equal(greedy, trainer.meta(obs).argmax(-1))
  assert (sampled != greedy).float().mean() > 0.5
  counts = torch.bincount(random, minlength=6)
  assert len(counts) == 6 and counts.min() > 400 and counts.max() < 600, counts  # 500 expected per skill
  trainer.evaluate()
  assert torch.equal(picks[5], random)  # seeded by --seed: the same draws every evaluation
