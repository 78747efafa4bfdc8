"""Uses of skills on point_nav (CPU): best skill, imitation, hierarchical control, fine-tuning."""

import copy
import json

import numpy as np
import pytest
import torch

from diayn_warp.train import TrainConfig, train
from diayn_warp.uses.best_skill import BestSkillConfig, best_skill
from diayn_warp.uses.finetune import FinetuneConfig, finetune
from diayn_warp.uses.frozen import FrozenSkills
from diayn_warp.uses.hrl import HRLConfig, HRLTrainer
from diayn_warp.uses.imitation import ImitateConfig, MakeExpertsConfig, imitate, make_experts
from diayn_warp.uses.rollout import make_env, rollout
from diayn_warp.uses.tasks import make_task
from skill_library import SkillLibrary, SkillOptionEnv


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
  """Six point_nav skills trained to normalized accuracy >= 0.9 (as the trainer test asserts)."""
  out = tmp_path_factory.mktemp("uses")
  result = train(TrainConfig(env="point_nav", device="cpu", out=str(out), run_name="pn", skills=6, steps=9_600,
                             log_interval=4_800, progress=False))  # fmt: skip
  from diayn_warp.export import export

  return export(result.run_dir, out / "pn.skills")


def test_best_skill_for_plus_x_is_the_one_that_ends_furthest_right(bundle, tmp_path):
  report = best_skill(BestSkillConfig(str(bundle), "point_nav_x", device="cpu", out=str(tmp_path / "rank.json")))
  per_skill = json.loads((bundle / "manifest.json").read_text())["metrics"]["per_skill"]
  furthest_right = max(per_skill, key=lambda row: row["end_xy"][0])["skill"]
  assert report["best_skill"] == furthest_right
  returns = [row["mean_return"] for row in report["ranking"]]
  assert returns == sorted(returns, reverse=True) and returns[0] > returns[-1] + 1.0
  assert json.loads((tmp_path / "rank.json").read_text())["best_skill"] == furthest_right
  # --steps past the bundle's episode length runs longer episodes (it used to stop at the bundle's).
  longer = best_skill(BestSkillConfig(str(bundle), "point_nav_x", steps=2 * report["steps"], device="cpu",
                                      out=str(tmp_path / "rank2.json")))  # fmt: skip
  assert longer["steps"] == 2 * report["steps"]
  assert longer["ranking"][0]["mean_return"] != pytest.approx(report["ranking"][0]["mean_return"], abs=1e-3)
  # A task of another env is refused before any env is built (it used to fail in a matrix product).
  with pytest.raises(ValueError, match=r"^task 'cheetah_hurdle' runs on env 'cheetah_hurdle', but the skills were trained "
                                       r"on 'point_nav'; choose one of: point_nav_goal, point_nav_v5, point_nav_x$"):
    best_skill(BestSkillConfig(str(bundle), "cheetah_hurdle", device="cpu"))


def test_imitation_recovers_the_generating_skill(bundle, tmp_path):
  paths = make_experts(MakeExpertsConfig(str(bundle), str(tmp_path / "experts"), episodes=3, noise=0.3, device="cpu"))
  assert len(paths) == 18
  (tmp_path / "experts" / ".expert_000_0.npz.q1w2e3r4.tmp.npz").write_bytes(b"")  # an interrupted writer's temp file
  report = imitate(ImitateConfig(str(bundle), str(tmp_path / "experts"), device="cpu"))  # the whole folder at once
  assert len(report["experts"]) == 18 and (tmp_path / "experts" / "imitation.json").is_file()
  hits = sum(e["inferred_skill"] == e["expert_label"] for e in report["experts"])
  assert hits / 18 >= 0.9 and report["accuracy"] == hits / 18, f"{hits}/18 inferred correctly"
  assert np.median([e["mean_xy_distance_m"] for e in report["experts"]]) < 0.5  # the imitation follows the expert's path
  single = imitate(ImitateConfig(str(bundle), str(paths[4]), device="cpu"))
  same = next(e for e in report["experts"] if e["expert"] == str(paths[4]))
  assert single["inferred_skill"] == same["inferred_skill"]
  assert single["log_q_sum"] == same["log_q_sum"] and single["mean_xy_distance_m"] < 0.5
  assert str(np.load(paths[4])["env"]) == "point_nav"  # an expert names its env, which imitate checks
  # A folder's report is FOLDER/imitation.json even when it holds one expert (it was written beside the file).
  (tmp_path / "one").mkdir()
  (tmp_path / "one" / paths[4].name).write_bytes(paths[4].read_bytes())
  imitate(ImitateConfig(str(bundle), str(tmp_path / "one"), device="cpu"))
  assert {p.name for p in (tmp_path / "one").iterdir()} == {"imitation.json", paths[4].name}
  # --steps past the bundle's episode length gives trajectories of that length (they used to stop at it).
  episode = FrozenSkills.load(bundle, "cpu").env_kwargs()["max_episode_steps"]
  long_paths = make_experts(MakeExpertsConfig(str(bundle), str(tmp_path / "long"), episodes=1, steps=episode + 30,
                                              device="cpu"))  # fmt: skip
  assert [np.load(p)["obs"].shape[0] for p in long_paths] == [episode + 30] * 6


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
  trainer = HRLTrainer(HRLConfig(str(bundle), "point_nav_goal", k=10, iterations=40, device="cpu", out=str(tmp_path / "hrl")))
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
  task.metrics = lambda: (steps.update(n=steps["n"] + 1), {"task_steps": torch.full((trainer.env.num_worlds,), float(steps["n"]))})[1]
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

  trainer = HRLTrainer(HRLConfig(str(bundle), "point_nav_goal", k=10, iterations=50, device="cpu", out=str(tmp_path / "hrl")))
  update, calls = trainer.update, []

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
  assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # the handler is put back

  def abort(batch):  # a second Ctrl-C: no save; the last run's results must not pass for this one's
    raise KeyboardInterrupt

  trainer.update = abort
  with pytest.raises(KeyboardInterrupt):
    trainer.train()
  assert sorted(p.name for p in (tmp_path / "hrl").iterdir()) == []


def test_ctrl_c_during_finetune_keeps_evaluated_weights(bundle, tmp_path, monkeypatch, capsys):
  import signal

  from diayn_warp.diayn.agent import DIAYNAgent

  update, calls = DIAYNAgent.update, []

  def update_then_ctrl_c(self, batch, **kw):
    calls.append(1)
    if len(calls) == 1:
      signal.raise_signal(signal.SIGINT)
    return update(self, batch, **kw)

  monkeypatch.setattr(DIAYNAgent, "update", update_then_ctrl_c)
  curve = finetune(FinetuneConfig(str(bundle), task="point_nav_goal", skill=1, steps=4_800, eval_interval=2_400,
                                  learning_starts=160, batch_size=64, device="cpu", out=str(tmp_path / "ft")))  # fmt: skip
  # Updates start at 160 env steps (10 steps of 16 worlds); the signal stops the run after that step.
  assert [r["env_steps"] for r in curve] == [0, 160] and len(calls) == 2  # the step's two updates finish
  assert (tmp_path / "ft" / "finetune.safetensors").stat().st_size > 0 and (tmp_path / "ft" / "finetune_policy.onnx").exists()
  assert "(stopped early)" in capsys.readouterr().out


def test_finetune_starts_from_the_skill_and_scratch_does_not(bundle, tmp_path):
  # The task's best skill: which skill heads for the goal depends on training, and an untrained
  # policy's return is close to a skill that wanders away from it.
  z = best_skill(BestSkillConfig(str(bundle), "point_nav_goal", device="cpu", out=str(tmp_path / "rank.json")))["best_skill"]
  kw = dict(task="point_nav_goal", skill=z, steps=480, eval_interval=480, learning_starts=160, batch_size=64, device="cpu")
  tuned = finetune(FinetuneConfig(str(bundle), out=str(tmp_path / "ft"), **kw))
  scratch = finetune(FinetuneConfig(str(bundle), out=str(tmp_path / "ft"), from_scratch=True, **kw))
  frozen = FrozenSkills.load(bundle, "cpu")
  env = make_env(frozen, 4, "cpu", seed=1)
  ref = rollout(env, frozen, torch.full((4,), z), make_task("point_nav_goal", env), env.max_episode_steps, seed=1)
  assert tuned[0]["eval_return"] == pytest.approx(float(ref.returns.mean()), abs=1e-4)
  assert tuned[0]["eval_return"] - scratch[0]["eval_return"] > 1.0
  assert (tmp_path / "ft" / "finetune.jsonl").exists() and (tmp_path / "ft" / "scratch.jsonl").exists()
  assert [r["env_steps"] for r in tuned] == [0, 480]
  # Both runs keep their SAC weights and their policy as ONNX; the ONNX policy acts as the tuned actor.
  import copy

  import onnxruntime as ort
  from safetensors import safe_open
  from safetensors.torch import load_file

  from diayn_warp.uses.frozen import load_prefixed

  for name, obs_dim in (("finetune", 4), ("scratch", 4 + 2)):  # from scratch SAC also sees the goal offset
    weights = load_file(str(tmp_path / "ft" / f"{name}.safetensors"))
    assert {k.split(".")[0] for k in weights} == {"actor", "critic", "critic_target"}
    with safe_open(str(tmp_path / "ft" / f"{name}.safetensors"), "pt") as f:
      meta = f.metadata()
    assert meta["task"] == "point_nav_goal" and meta["skill"] == str(z) and meta["env_steps"] == "480"
    actor = copy.deepcopy(frozen.actor)
    if name == "scratch":
      actor.trunk[0] = torch.nn.Linear(obs_dim + frozen.num_skills, actor.trunk[0].out_features)
    load_prefixed(actor, weights, "actor")
    obs, skill = torch.randn(8, obs_dim), torch.full((8,), z)
    session = ort.InferenceSession(str(tmp_path / "ft" / f"{name}_policy.onnx"), providers=["CPUExecutionProvider"])
    onnx_action = session.run(["action"], {"obs": obs.numpy(), "skill": skill.numpy()})[0]
    expected = actor.deterministic(torch.cat([obs, torch.nn.functional.one_hot(skill, frozen.num_skills).float()], 1))
    np.testing.assert_allclose(onnx_action, expected.detach().numpy(), atol=1e-5)
  tuned_actor = load_file(str(tmp_path / "ft" / "finetune.safetensors"))["actor.trunk.0.weight"]
  assert not torch.equal(tuned_actor, load_file(str(bundle / "weights.safetensors"))["actor.trunk.0.weight"])  # it trained


def test_finetune_takes_the_skills_actor_and_fresh_critics_unless_asked(bundle, tmp_path):
  """The paper's fine-tuning starts the critics fresh: critics fitted to the DIAYN reward value the
  skill's own behaviour (on point_nav they held a skill 2 m from the goal in place for 4k env steps)."""
  from safetensors.torch import load_file

  trained = load_file(str(bundle / "weights.safetensors"))
  kw = dict(task="point_nav_goal", skill=1, steps=32, eval_interval=32, learning_starts=10_000, device="cpu")  # no update
  for pretrained in (False, True):
    curve = finetune(FinetuneConfig(str(bundle), out=str(tmp_path / "ft"), pretrained_critics=pretrained, **kw))
    assert curve[0]["pretrained_critics"] is pretrained
    start = load_file(str(tmp_path / "ft" / "finetune.safetensors"))
    for key in start:
      same = torch.equal(start[key], trained[key])
      assert same if key.startswith("actor.") or pretrained else not same, key
  with pytest.raises(ValueError, match="--pretrained-critics loads a skill's critics, which --from-scratch does not use"):
    FinetuneConfig(str(bundle), "point_nav_goal", from_scratch=True, pretrained_critics=True).validate()


def test_finetune_starts_at_the_bundles_tuned_alpha(bundle, tmp_path, monkeypatch):
  import hashlib
  import math
  import shutil

  from safetensors.torch import load_file, save_file

  from diayn_warp.diayn.agent import DIAYNAgent

  tuned = tmp_path / "tuned.skills"
  shutil.copytree(bundle, tuned)
  weights = load_file(str(tuned / "weights.safetensors"))
  weights["log_alpha"] = torch.tensor([math.log(0.005)])
  save_file(weights, str(tuned / "weights.safetensors"), metadata={"format": "pt"})
  manifest = json.loads((tuned / "manifest.json").read_text())
  manifest["training"]["config"]["sac"]["autotune_alpha"] = True
  manifest["files"]["weights.safetensors"] = hashlib.sha256((tuned / "weights.safetensors").read_bytes()).hexdigest()
  (tuned / "manifest.json").write_text(json.dumps(manifest))
  seen, update = [], DIAYNAgent.update
  monkeypatch.setattr(DIAYNAgent, "update", lambda self, *a, **kw: (seen.append(float(self.alpha)), update(self, *a, **kw))[1])
  finetune(FinetuneConfig(str(tuned), "point_nav_x", skill=0, steps=64, eval_interval=64, learning_starts=32, batch_size=16,
                          device="cpu", out=str(tmp_path / "ft")))  # fmt: skip
  assert seen and seen[0] == pytest.approx(0.005, rel=1e-5)  # not the config's 0.1 it used to restart at


def test_finetune_reads_a_version_1_bundle(bundle, tmp_path):
  """Schema-1 bundles hold the twin critics as two MLPs (critic.q1.*, critic.q2.*, weights [out, in])."""
  import hashlib
  import shutil

  from safetensors.torch import load_file, save_file

  from diayn_warp.diayn.networks import TwinQ
  from diayn_warp.uses.frozen import load_prefixed

  old = tmp_path / "v1.skills"
  shutil.copytree(bundle, old)
  stacked = load_file(str(old / "weights.safetensors"))
  legacy = {}
  for key, value in stacked.items():
    net, _, rest = key.partition(".")
    if net in ("critic", "critic_target"):
      kind, i = rest.split("_")
      for j in (0, 1):
        legacy[f"{net}.q{j + 1}.{2 * int(i)}.{kind}"] = (value[j].T if kind == "weight" else value[j, 0]).contiguous()
    else:
      legacy[key] = value
  save_file(legacy, str(old / "weights.safetensors"))
  manifest = json.loads((old / "manifest.json").read_text())
  manifest["schema_version"] = 1
  manifest["files"]["weights.safetensors"] = hashlib.sha256((old / "weights.safetensors").read_bytes()).hexdigest()
  (old / "manifest.json").write_text(json.dumps(manifest))

  hidden = tuple(stacked["critic.weight_0"].shape[-1:]) * (len([k for k in stacked if k.startswith("critic.weight_")]) - 1)
  in_dim = stacked["critic.weight_0"].shape[1]
  from_v1, from_v2 = TwinQ(in_dim - 2, 2, hidden), TwinQ(in_dim - 2, 2, hidden)
  load_prefixed(from_v1, legacy, "critic")
  load_prefixed(from_v2, stacked, "critic")
  for a, b in zip(from_v1.parameters(), from_v2.parameters()):
    assert torch.equal(a, b)
  kw = dict(task="point_nav_goal", skill=1, steps=64, eval_interval=64, learning_starts=32, batch_size=32, device="cpu",
            pretrained_critics=True)  # fmt: skip
  v1 = finetune(FinetuneConfig(str(old), out=str(tmp_path / "ft1"), **kw))
  v2 = finetune(FinetuneConfig(str(bundle), out=str(tmp_path / "ft2"), **kw))
  assert [r["eval_return"] for r in v1] == [r["eval_return"] for r in v2]


class _PointEnv:
  """A plain-Python stand-in for a Gymnasium env: the point moves by its action x 0.1."""

  def __init__(self):
    self.pos = np.zeros(2, np.float32)

  def reset(self, **kwargs):
    self.pos[:] = 0
    return np.concatenate([self.pos, np.zeros(2, np.float32)]), {}

  def step(self, action):
    self.pos += 0.1 * np.asarray(action, np.float32)
    return np.concatenate([self.pos, np.asarray(action, np.float32)]), float(self.pos[0]), False, False, {}


def test_skill_option_env_runs_a_skill_for_k_steps(bundle):
  lib = SkillLibrary.load(bundle)
  env = SkillOptionEnv(_PointEnv(), lib, k=5)
  obs, _ = env.reset()
  obs, reward, terminated, truncated, info = env.step(2)
  assert info["steps"] == 5 and not terminated and obs.shape == (4,)
  assert np.linalg.norm(obs[:2]) > 0.05  # the skill moved the point


def test_waypoint_task_rewards_each_waypoint_once_in_order():
  from diayn_warp.sim import BatchedEnv
  from diayn_warp.uses.tasks import Waypoints

  env = BatchedEnv(name="point_nav", num_worlds=2, device="cpu")  # the same planar logic as on the ant
  task = Waypoints(env)
  rewards = []
  for target in [(4.0, 0.0), (4.0, 0.0), (2.0, 2.0), (3.8, 3.8), (0.0, 3.9), (0.0, 0.0), (3.9, 0.1)]:
    env.qpos[0] = torch.tensor(target)
    env.qpos[1] = torch.tensor([-3.0, -3.0])  # world 1 stays away from every waypoint
    env.qvel.zero_()
    env.step(torch.zeros(2, 2))
    rewards.append(task.reward().tolist())
  assert [r[0] for r in rewards] == [1.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0]
  assert all(r[1] == 0.0 for r in rewards)
  assert task.success.tolist() == [True, False] and task.metrics()["waypoints_reached"].tolist() == [5.0, 0.0]
  obs = task.observation()  # offset to the next waypoint + its one-hot index
  assert obs.shape == (2, task.obs_dim) == (2, 7)
  assert torch.allclose(obs[1, :2], torch.tensor([4.0, 0.0]) - env.com_xy[1]) and obs[1, 2:].tolist() == [1, 0, 0, 0, 0]

  # The same course in an episode of 7 steps, whose last step reaches the last waypoint: the
  # measures describe that episode (as env.final_obs does), while the task starts the next one.
  env = BatchedEnv(name="point_nav", num_worlds=2, device="cpu", max_episode_steps=7)
  task = Waypoints(env)
  for target in [(4.0, 0.0), (4.0, 0.0), (2.0, 2.0), (3.8, 3.8), (0.0, 3.9), (0.0, 0.0), (3.9, 0.1)]:
    env.qpos[0] = torch.tensor(target)
    env.qpos[1] = torch.tensor([-3.0, -3.0])
    env.qvel.zero_()
    env.step(torch.zeros(2, 2))
    task.reward()
  assert env.done.tolist() == [True, True]
  assert task.final_success.tolist() == [True, False] and task.metrics()["waypoints_reached"].tolist() == [5.0, 0.0]
  assert task.success.tolist() == [False, False] and task.observation()[0, 2:].tolist() == [1, 0, 0, 0, 0]


def test_a_diverged_world_visits_no_waypoint_and_makes_no_progress():
  from diayn_warp.sim import BatchedEnv
  from diayn_warp.uses.tasks import GoalReach, Waypoints

  # A diverged world's final x-y reads (0, 0), the 4th waypoint: world 0 is really there, world 1 diverges.
  env = BatchedEnv(name="point_nav", num_worlds=2, device="cpu")
  waypoints, goal = Waypoints(env), GoalReach(env)
  waypoints.next[:] = 3
  env.qpos[0] = torch.tensor([0.05, 0.0])
  env.qpos[1] = torch.tensor([2.0, -1.0])
  env.qvel.zero_()
  env.qvel[1, 0] = float("nan")
  env.step(torch.zeros(2, 2))
  assert env.unstable.tolist() == [False, True] and env.final_com_xy[1].tolist() == [0.0, 0.0]
  assert waypoints.reward().tolist() == [1.0, 0.0] and waypoints.metrics()["waypoints_reached"].tolist() == [4.0, 3.0]
  assert goal.reward()[1] == 0.0


def test_a_rollout_keeps_a_diverged_worlds_last_real_state_in_its_trace_and_measures(bundle):
  from diayn_warp.uses.tasks import Task

  class EndX(Task):
    def metrics(self):
      return {"end_x": self.env.final_com_xy[:, 0].clone()}

  frozen = FrozenSkills.load(bundle, "cpu")
  env = make_env(frozen, 2, "cpu", seed=3)
  step = env.step

  def diverge_world_1_at_step_3(action):
    if int(env.episode_step[0]) == 3:
      env.qvel[1, 0] = float("nan")
    step(action)

  env.step = diverge_world_1_at_step_3
  r = rollout(env, frozen, torch.tensor([0, 1]), EndX(env), 10, seed=3)
  assert int(r.lengths[1]) == 4 and r.com_xy[3, 1].tolist() == r.com_xy[2, 1].tolist() != [0.0, 0.0]
  assert float(r.metrics["end_x"][1]) == float(r.com_xy[2, 1, 0]) and torch.equal(r.obs[3, 1], r.obs[2, 1])


def test_cheetah_hurdle_track_and_task():
  from diayn_warp.sim import BatchedEnv

  env = BatchedEnv(name="cheetah_hurdle", num_worlds=4, device="cpu")
  hurdles = [i for i in range(env.mj_model.ngeom) if (env.mj_model.geom(i).name or "").startswith("hurdle")]
  xs = sorted(float(env.mj_model.geom_pos[i][0]) for i in hurdles)
  assert len(xs) == 30 and xs[:3] == pytest.approx([3.0, 6.0, 9.0]) and xs[-1] == pytest.approx(90.0)
  assert float(env.mj_model.geom_size[hurdles[0]][2]) * 2 == pytest.approx(0.25)
  task = make_task("cheetah_hurdle", env)
  # Before the first hurdle (reset noise), between hurdles, and past the last of the 30.
  env.qpos[:, 0] = torch.tensor([1.0, 7.0, -0.3, 95.0])
  env.step(torch.zeros(4, 6))
  x = env.com_xy[:, 0]
  assert x[2] < 0 and x[3] > 90
  assert task.metrics()["hurdles_cleared"].tolist() == [0.0, 2.0, 0.0, 30.0]
  ahead = torch.stack([3.0 - x[0], 9.0 - x[1], torch.tensor(3.0), torch.tensor(3.0)])  # the sensor reads 3 m past its range
  assert torch.allclose(task.observation()[:, 0], ahead)
  assert torch.allclose(task.reward(), env.reward)  # HalfCheetah-v5's forward reward on the new track
