"""Skill evaluation: which states it scores, diverged steps, first episodes."""

import pytest
import torch

from diayn_warp.sim import BatchedEnv
from tests.run_configs import tiny_sac


def _point_nav_agent(disc):
  """A one-world point_nav env and an untrained 3-skill agent with discriminator config `disc`."""
  from diayn_warp.diayn import DIAYNAgent, FeatureSpec

  env = BatchedEnv(name="point_nav", num_worlds=1, device="cpu")
  spec = FeatureSpec.resolve(disc, env.obs_names)
  return env, DIAYNAgent(env.obs_dim, env.act_dim, 3, spec, env.action_low, env.action_high, tiny_sac(), disc, "cpu")


@pytest.mark.parametrize("on", ["state", "next_state"])
def test_evaluation_scores_the_states_training_scores(on):
  """A discriminator on s was evaluated on s' (one step late: s_1..s_T, not s_0..s_T-1)."""
  from diayn_warp.diayn import DiscriminatorConfig
  from diayn_warp.train.evaluate import Evaluator

  disc = DiscriminatorConfig(hidden=(16, 16), on=on)
  env, agent = _point_nav_agent(disc)
  evaluator = Evaluator(
    "point_nav", agent, 1, 5, "cpu", 7, dict(max_episode_steps=env.max_episode_steps), use_graph=False
  )
  before, after, scored = [], [], []
  step = evaluator.env.step

  def recorded_step(action):
    before.append(evaluator.env.obs.clone())
    step(action)
    after.append(evaluator.env.final_obs.clone())

  evaluator.env.step = recorded_step
  hook = agent.discriminator.register_forward_hook(lambda module, args, out: scored.append(args[0].clone()))
  evaluator.run()
  hook.remove()
  expected = before if on == "state" else after
  assert len(scored) == 5 and all(torch.equal(x, y) for x, y in zip(scored, expected))
  assert not torch.equal(before[1], after[1])  # the two differ: the test can tell them apart


def test_evaluation_leaves_out_a_diverged_worlds_step():
  """A diverged world's step has zero features and the placeholder x-y (0, 0): its end position,
  velocity, coverage and scores come from its other steps (its end was averaged with (0, 0))."""
  from diayn_warp.diayn import DiscriminatorConfig
  from diayn_warp.train.evaluate import Evaluator

  disc = DiscriminatorConfig(hidden=(16, 16), input="xy")
  env, agent = _point_nav_agent(disc)
  evaluator = Evaluator(
    "point_nav", agent, 1, 6, "cpu", 7, dict(max_episode_steps=env.max_episode_steps), use_graph=False
  )
  step, xy, velocity, diverge = evaluator.env.step, [], [], [False]

  def recorded_step(action):
    if diverge[0] and len(xy) == 5:
      evaluator.env.qvel[2] = 1e12  # world 2 (skill 2) diverges in the last step
    step(action)
    xy.append(evaluator.env.final_com_xy.clone())
    velocity.append(evaluator.env.xy_velocity[:, 0].clone())

  evaluator.env.step = recorded_step
  healthy = evaluator.run()
  reference = torch.stack(xy), torch.stack(velocity)
  xy.clear(), velocity.clear()
  diverge[0] = True
  diverged = evaluator.run()
  assert bool(evaluator.env.unstable[2]) and torch.stack(xy)[-1, 2].tolist() == [0.0, 0.0]
  assert diverged["eval/per_skill_end_xy"][:2] == healthy["eval/per_skill_end_xy"][:2]
  assert diverged["eval/per_skill_end_xy"][2] == pytest.approx(reference[0][4, 2].tolist())  # its step before
  assert diverged["eval/per_skill_x_velocity"][2] == pytest.approx(float(reference[1][:5, 2].mean()))
  visited = torch.cat([reference[0][:, :2].reshape(-1, 2), reference[0][:5, 2]])  # all but its diverged step
  cells = {tuple(c) for c in torch.floor(visited).tolist()}
  assert diverged["eval/coverage_cells"] == len(cells)


def test_evaluation_scores_each_worlds_first_episode_only():
  """Rollouts longer than an episode went on after a world's reset: its new start's states were
  scored with its skill and its end position was the second episode's."""
  from diayn_warp.diayn import DiscriminatorConfig
  from diayn_warp.train.evaluate import Evaluator

  disc = DiscriminatorConfig(hidden=(16, 16), input="xy")
  env, agent = _point_nav_agent(disc)
  evaluator = Evaluator(
    "point_nav", agent, 1, 8, "cpu", 7, dict(max_episode_steps=3), use_graph=False
  )  # episodes of 3 steps
  step, xy, velocity, start = evaluator.env.step, [], [], []

  def recorded_step(action):
    if not xy:
      start.append(evaluator.env.com_xy.clone())  # where the evaluation's reset put them
    step(action)
    xy.append(evaluator.env.final_com_xy.clone())
    velocity.append(evaluator.env.xy_velocity[:, 0].clone())

  evaluator.env.step = recorded_step
  result = evaluator.run()
  assert len(xy) == 3  # every world's episode ended at step 3: the rollout stops there
  assert result["eval/per_skill_episode_steps"] == [3.0, 3.0, 3.0]
  assert torch.allclose(torch.tensor(result["eval/per_skill_end_xy"]), xy[2], atol=1e-6)
  assert result["eval/per_skill_x_velocity"] == pytest.approx(torch.stack(velocity).mean(0).tolist())
  assert result["eval/per_skill_end_distance"] == pytest.approx((xy[2] - start[0]).norm(dim=1).tolist(), abs=1e-6)
  assert result["eval/coverage_cells"] == len({tuple(c) for c in torch.floor(torch.cat(xy)).tolist()})
  # A world whose episode ends before the others' (a hopper that falls) is scored up to its end only.
  xy.clear()
  velocity.clear()

  def first_world_ends_at_once(action):
    recorded_step(action)
    if len(xy) == 1:
      evaluator.env.done[0] = True

  evaluator.env.step = first_world_ends_at_once
  result = evaluator.run()
  assert len(xy) == 3
  assert result["eval/per_skill_end_xy"][0] == pytest.approx(xy[0][0].tolist(), abs=1e-6)
  assert result["eval/per_skill_end_distance"][0] == pytest.approx(float((xy[0][0] - start[-1][0]).norm()), abs=1e-6)
  assert result["eval/per_skill_x_velocity"][0] == pytest.approx(float(velocity[0][0]))
  assert result["eval/per_skill_x_velocity"][1:] == pytest.approx(torch.stack(velocity).mean(0)[1:].tolist())
  assert result["eval/per_skill_episode_steps"] == [1.0, 3.0, 3.0]


def test_an_evaluation_that_checks_for_finished_worlds_less_often_gives_the_same_figures(monkeypatch):
  """On CUDA the rollout reads "every world finished" every 64th step, not each step (a host sync):
  the steps it then runs past the episodes' end change no figure. Episodes of 3 steps, 8 steps long."""
  from diayn_warp.diayn import DiscriminatorConfig
  from diayn_warp.train import evaluate

  disc = DiscriminatorConfig(hidden=(16, 16), input="xy")
  env, agent = _point_nav_agent(disc)
  results, steps = [], []
  for interval in (1, 64):
    monkeypatch.setattr(evaluate, "done_check_interval", lambda env, interval=interval: interval)
    evaluator = evaluate.Evaluator("point_nav", agent, 2, 8, "cpu", 7, dict(max_episode_steps=3), use_graph=False)
    step, count = evaluator.env.step, [0]

    def counted(action, step=step, count=count):
      count[0] += 1
      step(action)

    evaluator.env.step = counted
    results.append(evaluator.run())
    steps.append(count[0])
  assert steps == [3, 8]
  assert results[0] == results[1]


def test_evaluation_metrics_of_a_discriminator_that_always_guesses_skill_0():
  """q(z|s) = (0.5, 0.25, 0.25) for every state, 3 skills, one world each: accuracy 1/3 (normalized 0),
  per-skill accuracy (1, 0, 0), I(S;Z) bound mean_z log q(z|s) + log 3 = log 3 - (4/3) log 2 (0.1744 nats),
  and one effective skill (every guess is skill 0)."""
  import math

  from diayn_warp.diayn import DiscriminatorConfig
  from diayn_warp.train.evaluate import Evaluator

  class Fixed(torch.nn.Module):
    def forward(self, x):
      return torch.log(torch.tensor([0.5, 0.25, 0.25])).expand(x.shape[0], 3)

  disc = DiscriminatorConfig(hidden=(16, 16), input="xy")
  env, agent = _point_nav_agent(disc)
  agent.discriminator = Fixed()
  result = Evaluator(
    "point_nav", agent, 1, 4, "cpu", 7, dict(max_episode_steps=env.max_episode_steps), use_graph=False
  ).run()
  assert result["eval/accuracy"] == pytest.approx(1 / 3)
  assert result["eval/accuracy_normalized"] == pytest.approx(0.0, abs=1e-6)
  assert result["eval/per_skill_accuracy"] == pytest.approx([1.0, 0.0, 0.0])
  mi = (math.log(0.5) + 2 * math.log(0.25)) / 3 + math.log(3)
  assert result["eval/mi_bound_nats"] == pytest.approx(mi, rel=1e-5)
  assert result["eval/mi_bound_fraction"] == pytest.approx(mi / math.log(3), rel=1e-5)
  assert result["eval/effective_skills"] == pytest.approx(1.0)


def test_evaluation_launches_its_kernels_on_its_envs_device(unscoped_warp_launches):
  """The policy input of each evaluation step was written by a Warp launch outside the env's
  device scope and stream: on a machine with a GPU it ran on cuda:0 (an error for a `--device cpu`
  or cuda:1 run at its first evaluation), and not on the stream order the env keeps with torch's."""
  from diayn_warp.diayn import DiscriminatorConfig
  from diayn_warp.train.evaluate import Evaluator

  disc = DiscriminatorConfig(hidden=(16, 16))
  env, agent = _point_nav_agent(disc)
  evaluator = Evaluator("point_nav", agent, 1, 5, "cpu", 7, dict(max_episode_steps=env.max_episode_steps))
  assert evaluator.run()["eval/coverage_cells"] >= 1
  assert unscoped_warp_launches == []


def test_octants_are_centred_on_the_compass_points():
  """E covers (-22.5, 22.5) degrees: a runner along +x that sways to either side stays in E. Due
  west is W whichever sign its zero y has (atan2 gives +pi or -pi)."""
  import math

  from diayn_warp.train.evaluate import OCTANTS, octant

  degrees = [0, 45, 90, 135, 180, -135, -90, -45, 22.4, 22.6, -22.4, -22.6, 157.6, -157.6, 157.4, 67.6]
  directions = torch.tensor([[math.cos(math.radians(a)), math.sin(math.radians(a))] for a in degrees])
  names = [OCTANTS[i] for i in octant(directions).tolist()]
  assert names == ["E", "NE", "N", "NW", "W", "SW", "S", "SE", "E", "NE", "E", "SE", "W", "W", "NW", "N"]
  assert octant(torch.tensor([[-1.0, 0.0], [-1.0, -0.0], [6.0, -0.25]])).tolist() == [4, 4, 0]


def test_movement_metrics_of_synthetic_ends():
  """Ten skills starting at (1, -1), one rollout each but skill 9's two, which end 3 m either side
  of the start: a skill's end distance is that of its mean end (0 m here), as eval/per_skill_end_xy.
  Six end >= 5 m away, in 5 octants (skills 0 and 5 both east); by end distance >= 2 m eight move
  (skill 7 at exactly 2 m does), by |mean x-velocity| >= 1 m/s four (0.99 m/s does not)."""
  from diayn_warp.sim.types import MovingMeasure, MovingRule
  from diayn_warp.train.evaluate import movement_metrics

  displacement = torch.tensor(
    [
      [6.0, -0.25],
      [3.0, 4.0],
      [0.0, -5.0],
      [-5.0, 0.0],
      [4.0, -3.0],
      [5.0, 0.5],
      [1.5, 1.5],
      [2.0, 0.0],
      [1.0, 1.0],
      [3.0, 0.0],
      [-3.0, 0.0],
    ]
  )
  world_skill = torch.tensor([0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9])
  velocity = torch.tensor([-3.5, 6.25, 0.5, -1.0, 1.0, 0.99, 0.0, 0.0, 0.0, 2.0, -1.0])
  start = torch.tensor([1.0, -1.0]).expand(11, 2)
  roams, runs = MovingRule(MovingMeasure.END_DISTANCE, 2.0), MovingRule(MovingMeasure.X_VELOCITY, 1.0)
  by_distance = movement_metrics(start, start + displacement, velocity, world_skill, 10, roams)
  distances = [6.0 * (1 + (0.25 / 6) ** 2) ** 0.5, 5.0, 5.0, 5.0, 5.0, 25.25**0.5, 4.5**0.5, 2.0, 2**0.5, 0.0]
  assert by_distance["eval/per_skill_end_distance"] == pytest.approx(distances, rel=1e-6)
  assert by_distance["eval/per_skill_x_velocity"] == pytest.approx([-3.5, 6.25, 0.5, -1.0, 1.0, 0.99, 0, 0, 0, 0.5])
  assert by_distance["eval/moving_skills"] == 8
  assert (by_distance["eval/x_velocity_min"], by_distance["eval/x_velocity_max"]) == (-3.5, 6.25)
  assert (by_distance["eval/far_skills"], by_distance["eval/far_skill_octants"]) == (6, 5)
  by_velocity = movement_metrics(start, start + displacement, velocity, world_skill, 10, runs)
  assert by_velocity["eval/moving_skills"] == 4
  assert {k: v for k, v in by_velocity.items() if k != "eval/moving_skills"} == {
    k: v for k, v in by_distance.items() if k != "eval/moving_skills"
  }
  # Nothing far: no octant either.
  near = movement_metrics(start, start + displacement / 10, velocity, world_skill, 10, roams)
  assert (near["eval/far_skills"], near["eval/far_skill_octants"], near["eval/moving_skills"]) == (0, 0, 0)


def test_each_env_declares_when_its_skills_move():
  """issue 41's counts: runners on a track by |mean x-velocity| >= 1 m/s, robots on a plane by end
  distance >= 2 m; the Evaluator reads its env's rule."""
  from diayn_warp.diayn import DiscriminatorConfig
  from diayn_warp.sim import get_spec
  from diayn_warp.sim.types import MovingMeasure, MovingRule
  from diayn_warp.train.evaluate import Evaluator

  runs, roams = MovingRule(MovingMeasure.X_VELOCITY, 1.0), MovingRule(MovingMeasure.END_DISTANCE, 2.0)
  for name in ("half_cheetah", "cheetah_hurdle", "hopper", "walker2d"):
    assert get_spec(name).moving == runs, name
  assert get_spec("ant").moving == get_spec("humanoid").moving == get_spec("point_nav").moving == roams
  assert runs.describe() == "|mean x-velocity| >= 1 m/s" and roams.describe() == "end distance >= 2 m"
  disc = DiscriminatorConfig(hidden=(16, 16))
  env, agent = _point_nav_agent(disc)
  assert (
    Evaluator("point_nav", agent, 1, 5, "cpu", 7, dict(max_episode_steps=env.max_episode_steps), use_graph=False).moving
    == roams
  )


def test_terminate_when_unhealthy_reaches_the_training_and_the_evaluation_env(tmp_path):
  """With --terminate-when-unhealthy False, hoppers falling under random actions run on: 120 steps of
  4 worlds store no terminal transition though most steps are unhealthy (no healthy reward), and the
  evaluation env follows the training env's setting."""
  from diayn_warp.train import Runner
  from tests.run_configs import small_run_config, tiny_disc

  kw = dict(env="hopper", worlds=4, skills=2, steps=480, learning_starts=480, sac=tiny_sac(), disc=tiny_disc())
  assert Runner(small_run_config(tmp_path, run_name="on", **kw)).evaluator.env.terminate_when_unhealthy
  runner = Runner(small_run_config(tmp_path, run_name="off", terminate_when_unhealthy=False, **kw))
  assert not runner.env.terminate_when_unhealthy and not runner.evaluator.env.terminate_when_unhealthy
  unhealthy = 0
  for _ in range(120):
    runner.collect()
    unhealthy += int((runner.env.reward_terms["healthy"] == 0).sum())
  assert runner.replay.size == 480 and float(runner.replay.storage["terminated"][:480].sum()) == 0.0
  assert unhealthy > 240
