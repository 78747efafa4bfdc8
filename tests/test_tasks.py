"""Task rewards the uses train and rank on: goal reach, waypoints in order, cheetah hurdles."""

import pytest
import torch

from diayn_warp.uses.tasks import make_task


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
  ahead = torch.stack(
    [3.0 - x[0], 9.0 - x[1], torch.tensor(3.0), torch.tensor(3.0)]
  )  # the sensor reads 3 m past its range
  assert torch.allclose(task.observation()[:, 0], ahead)
  assert torch.allclose(task.reward(), env.reward)  # HalfCheetah-v5's forward reward on the new track


def test_the_goal_task_pays_progress_and_its_bonus_once_per_episode():
  """+10 on the first arrival only (not on every step within the radius), and a finished episode's
  progress is measured from the new episode's start (not from where the last one ended)."""
  from diayn_warp.sim import BatchedEnv
  from diayn_warp.uses.tasks import GoalReach

  env = BatchedEnv(name="point_nav", num_worlds=1, device="cpu", max_episode_steps=4)
  task = GoalReach(env)  # goal (3, -2)
  rewards, starts = [], []
  for target in [(1.0, -2.0), (3.0, -2.0), (3.1, -2.0), (3.0, -2.0), (1.0, -2.0), (3.0, -2.0)]:  # episodes of 4 steps
    starts.append(float((env.com_xy[0] - task.goal).norm()))
    env.qpos[0] = torch.tensor(target)
    env.qvel.zero_()
    env.step(torch.zeros(1, 2))
    rewards.append(float(task.reward()[0]))
  first, second = starts[0], starts[4]  # the two episodes' start distances (reset noise near the origin)
  assert 3.4 < first < 3.8 and 3.4 < second < 3.8
  expected = [first - 2.0, 2.0 + 10.0, -0.1, 0.1, second - 2.0, 2.0 + 10.0]
  assert rewards == pytest.approx(expected, abs=1e-5)


def test_the_waypoint_task_pays_nothing_once_every_waypoint_is_reached():
  """After the 5th waypoint the course is done: staying on it is no further visit."""
  from diayn_warp.sim import BatchedEnv
  from diayn_warp.uses.tasks import Waypoints

  env = BatchedEnv(name="point_nav", num_worlds=1, device="cpu")
  task = Waypoints(env)
  rewards = []
  for target in [(4.0, 0.0), (4.0, 4.0), (0.0, 4.0), (0.0, 0.0), (4.0, 0.0), (4.0, 0.0), (4.0, 0.0)]:
    env.qpos[0] = torch.tensor(target)
    env.qvel.zero_()
    env.step(torch.zeros(1, 2))
    rewards.append(float(task.reward()[0]))
  assert rewards == [1.0, 1.0, 1.0, 1.0, 1.0, 0.0, 0.0] and task.metrics()["waypoints_reached"].tolist() == [5.0]
