"""Skill evaluation: which states it scores, diverged steps, first episodes."""

import pytest
import torch

from diayn_warp.sim import BatchedEnv
from tests.run_configs import tiny_sac


@pytest.mark.parametrize("on", ["state", "next_state"])
def test_evaluation_scores_the_states_training_scores(on):
  """A discriminator on s was evaluated on s' (one step late: s_1..s_T, not s_0..s_T-1)."""
  from diayn_warp.diayn import DIAYNAgent, DiscriminatorConfig, FeatureSpec
  from diayn_warp.train.evaluate import Evaluator

  disc = DiscriminatorConfig(hidden=(16, 16), on=on)
  env = BatchedEnv(name="point_nav", num_worlds=1, device="cpu")
  agent = DIAYNAgent(env.obs_dim, env.act_dim, 3, FeatureSpec.resolve(disc, env.obs_names), env.action_low,
                     env.action_high, tiny_sac(), disc, "cpu")  # fmt: skip
  evaluator = Evaluator("point_nav", agent, 1, 5, "cpu", 7, env.max_episode_steps, None, use_graph=False)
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
  from diayn_warp.diayn import DIAYNAgent, DiscriminatorConfig, FeatureSpec
  from diayn_warp.train.evaluate import Evaluator

  disc = DiscriminatorConfig(hidden=(16, 16), input="xy")
  env = BatchedEnv(name="point_nav", num_worlds=1, device="cpu")
  agent = DIAYNAgent(env.obs_dim, env.act_dim, 3, FeatureSpec.resolve(disc, env.obs_names), env.action_low,
                     env.action_high, tiny_sac(), disc, "cpu")  # fmt: skip
  evaluator = Evaluator("point_nav", agent, 1, 6, "cpu", 7, env.max_episode_steps, None, use_graph=False)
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
  from diayn_warp.diayn import DIAYNAgent, DiscriminatorConfig, FeatureSpec
  from diayn_warp.train.evaluate import Evaluator

  disc = DiscriminatorConfig(hidden=(16, 16), input="xy")
  env = BatchedEnv(name="point_nav", num_worlds=1, device="cpu")
  agent = DIAYNAgent(env.obs_dim, env.act_dim, 3, FeatureSpec.resolve(disc, env.obs_names), env.action_low,
                     env.action_high, tiny_sac(), disc, "cpu")  # fmt: skip
  evaluator = Evaluator("point_nav", agent, 1, 8, "cpu", 7, 3, None, use_graph=False)  # episodes of 3 steps
  step, xy, velocity = evaluator.env.step, [], []

  def recorded_step(action):
    step(action)
    xy.append(evaluator.env.final_com_xy.clone())
    velocity.append(evaluator.env.xy_velocity[:, 0].clone())

  evaluator.env.step = recorded_step
  result = evaluator.run()
  assert len(xy) == 3  # every world's episode ended at step 3: the rollout stops there
  assert torch.allclose(torch.tensor(result["eval/per_skill_end_xy"]), xy[2], atol=1e-6)
  assert result["eval/per_skill_x_velocity"] == pytest.approx(torch.stack(velocity).mean(0).tolist())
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
  assert result["eval/per_skill_x_velocity"][0] == pytest.approx(float(velocity[0][0]))
  assert result["eval/per_skill_x_velocity"][1:] == pytest.approx(torch.stack(velocity).mean(0)[1:].tolist())


def test_evaluation_metrics_of_a_discriminator_that_always_guesses_skill_0():
  """q(z|s) = (0.5, 0.25, 0.25) for every state, 3 skills, one world each: accuracy 1/3 (normalized 0),
  per-skill accuracy (1, 0, 0), I(S;Z) bound mean_z log q(z|s) + log 3 = log 3 - (4/3) log 2 (0.1744 nats),
  and one effective skill (every guess is skill 0)."""
  import math

  from diayn_warp.diayn import DIAYNAgent, DiscriminatorConfig, FeatureSpec
  from diayn_warp.train.evaluate import Evaluator

  class Fixed(torch.nn.Module):
    def forward(self, x):
      return torch.log(torch.tensor([0.5, 0.25, 0.25])).expand(x.shape[0], 3)

  disc = DiscriminatorConfig(hidden=(16, 16), input="xy")
  env = BatchedEnv(name="point_nav", num_worlds=1, device="cpu")
  agent = DIAYNAgent(env.obs_dim, env.act_dim, 3, FeatureSpec.resolve(disc, env.obs_names), env.action_low,
                     env.action_high, tiny_sac(), disc, "cpu")  # fmt: skip
  agent.discriminator = Fixed()
  result = Evaluator("point_nav", agent, 1, 4, "cpu", 7, env.max_episode_steps, None, use_graph=False).run()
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
  from diayn_warp.diayn import DIAYNAgent, DiscriminatorConfig, FeatureSpec
  from diayn_warp.train.evaluate import Evaluator

  disc = DiscriminatorConfig(hidden=(16, 16))
  env = BatchedEnv(name="point_nav", num_worlds=1, device="cpu")
  agent = DIAYNAgent(env.obs_dim, env.act_dim, 3, FeatureSpec.resolve(disc, env.obs_names), env.action_low,
                     env.action_high, tiny_sac(), disc, "cpu")  # fmt: skip
  evaluator = Evaluator("point_nav", agent, 1, 5, "cpu", 7, env.max_episode_steps, None)
  assert evaluator.run()["eval/coverage_cells"] >= 1
  assert unscoped_warp_launches == []
