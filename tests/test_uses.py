"""Uses of skills on point_nav (CPU): best skill, imitation, fine-tuning, skill options, rollouts."""

import json

import numpy as np
import pytest
import torch

from diayn_warp.uses.best_skill import BestSkillConfig, best_skill
from diayn_warp.uses.finetune import FinetuneConfig, finetune
from diayn_warp.uses.frozen import FrozenSkills
from diayn_warp.uses.imitation import ImitateConfig, MakeExpertsConfig, imitate, make_experts
from diayn_warp.uses.rollout import make_env, rollout
from diayn_warp.uses.tasks import make_task
from skill_library import SkillLibrary, SkillOptionEnv


def test_best_skill_for_plus_x_is_the_one_that_ends_furthest_right(bundle, tmp_path):
  report = best_skill(BestSkillConfig(str(bundle), "point_nav_x", device="cpu", out=str(tmp_path), run_name="rank"))
  per_skill = json.loads((bundle / "manifest.json").read_text())["metrics"]["per_skill"]
  furthest_right = max(per_skill, key=lambda row: row["end_xy"][0])["skill"]
  assert report["best_skill"] == furthest_right
  returns = [row["mean_return"] for row in report["ranking"]]
  assert returns == sorted(returns, reverse=True) and returns[0] > returns[-1] + 1.0
  assert json.loads((tmp_path / "rank" / "best_skill.json").read_text())["best_skill"] == furthest_right
  # --steps past the bundle's episode length runs longer episodes (it used to stop at the bundle's).
  longer = best_skill(
    BestSkillConfig(
      str(bundle), "point_nav_x", steps=2 * report["steps"], device="cpu", out=str(tmp_path), run_name="rank2"
    )
  )
  assert longer["steps"] == 2 * report["steps"]
  # Returns change with the longer episodes, except a skill's that has stopped at the arena's wall.
  before = {row["skill"]: row["mean_return"] for row in report["ranking"]}
  changed = [
    row["skill"] for row in longer["ranking"] if row["mean_return"] != pytest.approx(before[row["skill"]], abs=1e-3)
  ]
  assert len(changed) >= 3, changed
  # A task of another env is refused before any env is built (it used to fail in a matrix product).
  with pytest.raises(
    ValueError,
    match=r"^task 'cheetah_hurdle' runs on env 'cheetah_hurdle', but the skills were trained "
    r"on 'point_nav'; choose one of: point_nav_goal, point_nav_x$",
  ):
    best_skill(BestSkillConfig(str(bundle), "cheetah_hurdle", device="cpu"))


def test_imitation_recovers_the_generating_skill(bundle, tmp_path):
  paths = make_experts(MakeExpertsConfig(str(bundle), str(tmp_path / "experts"), episodes=3, noise=0.3, device="cpu"))
  assert len(paths) == 18
  (tmp_path / "experts" / ".expert_000_0.npz.q1w2e3r4.tmp.npz").write_bytes(b"")  # an interrupted writer's temp file
  report = imitate(
    ImitateConfig(str(bundle), str(tmp_path / "experts"), device="cpu", out=str(tmp_path), run_name="im")
  )
  assert len(report["experts"]) == 18 and (tmp_path / "im" / "imitation.json").is_file()  # the whole folder at once
  hits = sum(e["inferred_skill"] == e["expert_label"] for e in report["experts"])
  assert hits / 18 >= 0.9 and report["accuracy"] == hits / 18, f"{hits}/18 inferred correctly"
  assert (
    np.median([e["mean_xy_distance_m"] for e in report["experts"]]) < 0.5
  )  # the imitation follows the expert's path
  single = imitate(ImitateConfig(str(bundle), str(paths[4]), device="cpu", out=str(tmp_path / "single")))
  same = next(e for e in report["experts"] if e["expert"] == str(paths[4]))
  assert single["inferred_skill"] == same["inferred_skill"]
  assert single["log_q_sum"] == same["log_q_sum"] and single["mean_xy_distance_m"] < 0.5
  assert str(np.load(paths[4])["env"]) == "point_nav"  # an expert names its env, which imitate checks
  # Reports go to a fresh folder under --out, never into the experts' folder (they were written beside them).
  assert not any(p.name.endswith(".json") for p in (tmp_path / "experts").iterdir())
  assert [p.name for p in (tmp_path / "single").iterdir()][0].startswith("imitate-pn-")
  assert [p.name for p in next((tmp_path / "single").iterdir()).iterdir()] == ["imitation.json"]
  # make-experts does not write over earlier experts unless asked.
  with pytest.raises(
    ValueError, match=r"experts already holds 18 expert files; pass another --out, or --overwrite to replace them$"
  ):
    make_experts(MakeExpertsConfig(str(bundle), str(tmp_path / "experts"), episodes=1, device="cpu"))
  again = make_experts(
    MakeExpertsConfig(str(bundle), str(tmp_path / "experts"), episodes=1, device="cpu", overwrite=True)
  )
  assert sorted((tmp_path / "experts").glob("expert_*.npz")) == sorted(again) and len(again) == 6
  # --steps past the bundle's episode length gives trajectories of that length (they used to stop at it).
  episode = FrozenSkills.load(bundle, "cpu").env_kwargs()["max_episode_steps"]
  long_paths = make_experts(
    MakeExpertsConfig(str(bundle), str(tmp_path / "long"), episodes=1, steps=episode + 30, device="cpu")
  )
  assert [np.load(p)["obs"].shape[0] for p in long_paths] == [episode + 30] * 6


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
  curve = finetune(
    FinetuneConfig(
      str(bundle),
      task="point_nav_goal",
      skill=1,
      steps=4_800,
      eval_interval=2_400,
      learning_starts=160,
      batch_size=64,
      device="cpu",
      out=str(tmp_path),
      run_name="ft",
      overwrite=True,
    )
  )
  # Updates start at 160 env steps (10 steps of 16 worlds); the signal stops the run after that step.
  assert [r["env_steps"] for r in curve] == [0, 160] and len(calls) == 2  # the step's two updates finish
  assert (tmp_path / "ft" / "finetune.safetensors").stat().st_size > 0 and (
    tmp_path / "ft" / "finetune_policy.onnx"
  ).exists()
  assert "(stopped early)" in capsys.readouterr().out


def test_finetune_starts_from_the_skill_and_scratch_does_not(bundle, tmp_path):
  # The task's best skill: which skill heads for the goal depends on training, and an untrained
  # policy's return is close to a skill that wanders away from it.
  z = best_skill(BestSkillConfig(str(bundle), "point_nav_goal", device="cpu", out=str(tmp_path), run_name="rank"))[
    "best_skill"
  ]
  kw = dict(
    task="point_nav_goal", skill=z, steps=480, eval_interval=480, learning_starts=160, batch_size=64, device="cpu"
  )
  tuned = finetune(FinetuneConfig(str(bundle), out=str(tmp_path), run_name="ft", overwrite=True, **kw))
  scratch = finetune(
    FinetuneConfig(str(bundle), out=str(tmp_path), run_name="ft", overwrite=True, from_scratch=True, **kw)
  )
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
  assert not torch.equal(
    tuned_actor, load_file(str(bundle / "weights.safetensors"))["actor.trunk.0.weight"]
  )  # it trained


def test_finetune_takes_the_skills_actor_and_critics_or_fresh_critics(bundle, tmp_path):
  """By default every SAC network starts from the bundle; --fresh-critics (the paper's fine-tuning
  script) keeps only the actor. Each wins on some task (docs/results.md), so both must do what they say."""
  from safetensors.torch import load_file

  trained = load_file(str(bundle / "weights.safetensors"))
  kw = dict(
    task="point_nav_goal", skill=1, steps=32, eval_interval=32, learning_starts=10_000, device="cpu"
  )  # no update
  for fresh in (False, True):
    curve = finetune(
      FinetuneConfig(str(bundle), out=str(tmp_path), run_name="ft", overwrite=True, fresh_critics=fresh, **kw)
    )
    assert curve[0]["critics"] == ("fresh" if fresh else "bundle")
    start = load_file(str(tmp_path / "ft" / "finetune.safetensors"))
    assert {key.split(".")[0] for key in start} == {"actor", "critic", "critic_target"}
    for key in start:
      same = torch.equal(start[key], trained[key])
      assert same if key.startswith("actor.") or not fresh else not same, key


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
  monkeypatch.setattr(
    DIAYNAgent, "update", lambda self, *a, **kw: (seen.append(float(self.alpha)), update(self, *a, **kw))[1]
  )
  finetune(
    FinetuneConfig(
      str(tuned),
      "point_nav_x",
      skill=0,
      steps=64,
      eval_interval=64,
      learning_starts=32,
      batch_size=16,
      device="cpu",
      out=str(tmp_path),
      run_name="ft",
      overwrite=True,
    )
  )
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

  hidden = tuple(stacked["critic.weight_0"].shape[-1:]) * (
    len([k for k in stacked if k.startswith("critic.weight_")]) - 1
  )
  in_dim = stacked["critic.weight_0"].shape[1]
  from_v1, from_v2 = TwinQ(in_dim - 2, 2, hidden), TwinQ(in_dim - 2, 2, hidden)
  load_prefixed(from_v1, legacy, "critic")
  load_prefixed(from_v2, stacked, "critic")
  for a, b in zip(from_v1.parameters(), from_v2.parameters()):
    assert torch.equal(a, b)
  kw = dict(task="point_nav_goal", skill=1, steps=64, eval_interval=64, learning_starts=32, batch_size=32, device="cpu")
  v1 = finetune(FinetuneConfig(str(old), out=str(tmp_path), run_name="ft1", overwrite=True, **kw))
  v2 = finetune(FinetuneConfig(str(bundle), out=str(tmp_path), run_name="ft2", overwrite=True, **kw))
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


def test_a_rollout_keeps_a_diverged_worlds_last_real_state_in_its_trace_and_measures(bundle):
  """World 1 diverges at step 3 while world 0 runs on: its trace, measures and return stop there
  (a world whose episode ended keeps stepping, and its later rewards are not its return)."""
  from diayn_warp.uses.tasks import Task

  class EndX(Task):
    def reward(self):
      return torch.ones(self.env.num_worlds)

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
  assert r.lengths.tolist() == [10, 4] and r.returns.tolist() == [10.0, 4.0]


def test_best_skill_reports_each_skills_mean_std_and_success_over_its_episodes(bundle, tmp_path, monkeypatch, capsys):
  """The ranking's numbers are each skill's own episodes: world w runs skill w % K in episode w // K.
  A fabricated rollout gives skill z's episode e the return 10 z + e and success to skills 2 and 5 (once)."""
  import diayn_warp.uses.best_skill as module
  from diayn_warp.uses.rollout import Rollout

  def fake_rollout(env, skills, world_skill, task, steps, seed, progress=None):
    episode = torch.arange(len(world_skill)) // 6
    success = (world_skill == 2) | ((world_skill == 5) & (episode == 0))
    cleared = (world_skill == 3) * (1.0 + 2.0 * episode)  # skill 3 clears 1 hurdle, then 3
    return Rollout(world_skill, 10.0 * world_skill + episode, success, None, None, None, {"hurdles_cleared": cleared})

  monkeypatch.setattr(module, "rollout", fake_rollout)
  cfg = BestSkillConfig(str(bundle), "point_nav_goal", episodes=2, device="cpu", out=str(tmp_path), run_name="r")
  report = best_skill(cfg)
  assert report["best_skill"] == 5 and [row["skill"] for row in report["ranking"]] == [5, 4, 3, 2, 1, 0]
  for row in report["ranking"]:
    assert row["mean_return"] == pytest.approx(10 * row["skill"] + 0.5) and row["std_return"] == pytest.approx(2**-0.5)
  success = {row["skill"]: row["success_rate"] for row in report["ranking"]}
  assert success == {5: 0.5, 4: 0.0, 3: 0.0, 2: 1.0, 1: 0.0, 0: 0.0}
  # The task's measures are each skill's mean over its episodes, beside the return.
  cleared = {row["skill"]: row["measures"]["hurdles_cleared"] for row in report["ranking"]}
  assert cleared == {5: 0.0, 4: 0.0, 3: 2.0, 2: 0.0, 1: 0.0, 0: 0.0}
  assert json.loads((tmp_path / "r" / "best_skill.json").read_text())["ranking"][2]["measures"] == {
    "hurdles_cleared": 2.0
  }
  # A task without a goal (+x velocity, a v5 reward) has no success column: it read 0.00 throughout.
  plain = best_skill(
    BestSkillConfig(str(bundle), "point_nav_x", episodes=2, device="cpu", out=str(tmp_path), run_name="x")
  )
  assert all(row["success_rate"] is None for row in plain["ranking"])
  printed = capsys.readouterr().out.splitlines()
  headers = [line for line in printed if line.startswith("rank")]
  assert headers == [
    "rank  skill  mean return    std  success  hurdles_cleared",
    "rank  skill  mean return    std  hurdles_cleared",
  ]
  assert "   3      3       30.500   0.71     0.00             2.00" in printed


def test_an_imitation_reports_the_distances_to_its_experts_path_and_end(bundle, tmp_path):
  """final_xy_distance_m is the distance at the expert's last state and the top-5 posterior is sorted
  best first, starting at the inferred skill; both checked against a rollout of that skill made here."""
  from diayn_warp.uses.tasks import Task

  path = make_experts(MakeExpertsConfig(str(bundle), str(tmp_path / "experts"), episodes=1, device="cpu"))[4]
  report = imitate(ImitateConfig(str(bundle), str(path), device="cpu", out=str(tmp_path)))
  expert = np.load(path)["com_xy"]
  frozen = FrozenSkills.load(bundle, "cpu")
  env = make_env(frozen, 1, "cpu", seed=0, max_episode_steps=len(expert))
  own = rollout(env, frozen, torch.tensor([report["inferred_skill"]]), Task(env), len(expert), 0).com_xy[:, 0].numpy()
  gaps = np.linalg.norm(expert - own, axis=-1)
  assert report["final_xy_distance_m"] == pytest.approx(float(gaps[-1]), rel=1e-5, abs=1e-6)
  assert report["mean_xy_distance_m"] == pytest.approx(float(gaps.mean()), rel=1e-5)
  assert abs(gaps[-1] - gaps[0]) > 1e-3  # the end and the start are told apart
  top = report["posterior_top5"]
  assert len(top) == 5 and top[0][0] == report["inferred_skill"]
  assert [p for _, p in top] == sorted((p for _, p in top), reverse=True) and top[0][1] > top[-1][1]


def test_finetune_collects_and_replays_only_the_chosen_skill(bundle, tmp_path, monkeypatch):
  """The skill input is fixed: every action comes from skill 3's input and every stored row is labelled 3
  (rows labelled 0 trained skill 0's input row while the evaluated policy used skill 3's)."""
  from diayn_warp.diayn.agent import DIAYNAgent
  from diayn_warp.diayn.replay import ReplayBuffer

  stored, acted = [], []
  add, act = ReplayBuffer.add, DIAYNAgent.act

  def add_recording(self, **rows):
    stored.append(rows["skill"].clone())
    add(self, **rows)

  def act_recording(self, policy_obs, **kw):
    acted.append(policy_obs[:, -self.num_skills :].argmax(1))  # the one-hot skill input
    return act(self, policy_obs, **kw)

  monkeypatch.setattr(ReplayBuffer, "add", add_recording)
  monkeypatch.setattr(DIAYNAgent, "act", act_recording)
  finetune(
    FinetuneConfig(
      str(bundle),
      "point_nav_goal",
      skill=3,
      steps=64,
      eval_interval=64,
      learning_starts=32,
      batch_size=16,
      device="cpu",
      out=str(tmp_path),
      run_name="ft",
      overwrite=True,
    )
  )
  assert len(stored) == len(acted) == 4  # 64 env steps of 16 worlds
  assert all(s.tolist() == [3] * 16 for s in stored) and all(a.tolist() == [3] * 16 for a in acted)


class _CountingEnv:
  """A duck-typed env whose t-th step pays t and terminates at step `end`."""

  def __init__(self, end: int):
    self.end, self.t = end, 0

  def reset(self, **kwargs):
    self.t = 0
    return np.zeros(4, np.float32), {}

  def step(self, action):
    self.t += 1
    return np.zeros(4, np.float32), float(self.t), self.t == self.end, False, {}


def test_a_skill_option_sums_its_rewards_and_stops_when_the_episode_ends(bundle):
  """run_skill's reward is the macro-step's sum (1 + 2 + 3 here), and it takes no step past a termination."""
  from skill_library.options import run_skill

  lib = SkillLibrary.load(bundle)
  env = _CountingEnv(end=3)
  _, reward, terminated, truncated, info = run_skill(env, lib, 1, 5, np.zeros(4, np.float32))
  assert (reward, terminated, truncated, info["steps"], env.t) == (6.0, True, False, 3, 3)
  option = SkillOptionEnv(_CountingEnv(end=100), lib, k=4)
  option.reset()
  assert option.step(2)[1] == 1.0 + 2.0 + 3.0 + 4.0 and option.step(2)[1] == 5.0 + 6.0 + 7.0 + 8.0
