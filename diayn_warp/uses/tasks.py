"""Task rewards for using skills, computed per world on the device from the env's tensors.

A task is bound to a BatchedEnv; after every `env.step` its `reward()` returns [num_worlds]
rewards for the transition just taken and updates its own per-world state (reset with the
episodes the env restarted).
"""

from __future__ import annotations

import torch

from diayn_warp.sim import BatchedEnv, UnknownEnvError
from diayn_warp.sim.assets import HURDLE_COUNT, HURDLE_SPACING


class Task:
  """The env's own Gymnasium v5 reward (forward running etc.).

  `success` flags worlds that met the task's goal in their current episode (cleared when the
  episode ends); `final_success` is the flag of the episode each world's last step belonged to
  (like env.final_obs: before that reset), which callers accumulate step by step.
  """

  env_name: str = ""
  description = "the env's Gymnasium v5 reward"
  has_success = False
  """Whether the task has a goal that `success` flags (a v5 reward or +x velocity has none)."""

  def __init__(self, env: BatchedEnv):
    self.env = env
    self.success = torch.zeros(env.num_worlds, dtype=torch.bool, device=env.torch_device)
    self.final_success = self.success.clone()

  def reset(self) -> None:
    self.success.zero_()
    self.final_success.zero_()

  def reward(self) -> torch.Tensor:
    return self.env.reward.clone()

  def metrics(self) -> dict[str, torch.Tensor]:
    return {}

  def keep_metrics(self, kept: dict[str, torch.Tensor], counting: torch.Tensor) -> None:
    """Update `kept` with this step's metrics in the worlds whose episode still counts, so it
    ends up holding each world's measures at the end of its counted episode. A diverged world's
    final state is a placeholder (zeros): it keeps the measures of the step before."""
    counting = counting & ~self.env.unstable
    for key, value in self.metrics().items():
      kept[key] = torch.where(counting, value, kept.get(key, value))

  obs_dim = 0
  """Width of `observation()`."""

  def observation(self) -> torch.Tensor:
    """Task state a task-level policy needs beyond the env's observation ([num_worlds, obs_dim]).

    The v5 observations exclude x-y positions, so navigation tasks add where the agent is
    relative to its target; controllers trained on the task (HRL, flat SAC) read it.
    """
    return torch.zeros(self.env.num_worlds, 0, device=self.env.torch_device)

  def augment(self, env_obs: torch.Tensor) -> torch.Tensor:
    """env_obs with `observation()` appended: the input of policies trained on this task."""
    return torch.cat([env_obs, self.observation()], dim=-1)


class ForwardX(Task):
  """+x velocity (m/s): rewards moving right."""

  description = "velocity along +x"

  def reward(self) -> torch.Tensor:
    return self.env.xy_velocity[:, 0].clone()


class GoalReach(Task):
  """Reach a goal in the plane: progress towards it each step, +10 the first time within the radius."""

  description = "reach the goal (3, -2) within 0.5 m"
  has_success = True

  def __init__(self, env: BatchedEnv, goal=(3.0, -2.0), radius: float = 0.5):
    super().__init__(env)
    self.goal = torch.tensor(goal, device=env.torch_device)
    self.radius = radius
    self.prev_dist = (env.com_xy - self.goal).norm(dim=-1)

  obs_dim = 2

  def reset(self) -> None:
    super().reset()
    self.prev_dist = (self.env.com_xy - self.goal).norm(dim=-1)

  def observation(self) -> torch.Tensor:
    return self.goal - self.env.com_xy

  def reward(self) -> torch.Tensor:
    env = self.env
    dist = (env.final_com_xy - self.goal).norm(dim=-1)
    arrived = (dist < self.radius) & ~self.success & ~env.unstable
    # A diverged world's final x-y is a placeholder (zeros), not a position it reached: no progress.
    reward = torch.where(env.unstable, 0.0, self.prev_dist - dist) + 10.0 * arrived.float()
    self.success |= arrived
    self.final_success = self.success.clone()
    self.success &= ~env.done  # a new episode may arrive again
    # Worlds that finished their episode start from their new position.
    self.prev_dist = torch.where(env.done, (env.com_xy - self.goal).norm(dim=-1), dist)
    return reward


class Waypoints(Task):
  """Ant navigation: 5 waypoints in a fixed order on a 4 m square; +1 within 0.5 m of the next one."""

  description = "reach 5 waypoints in order on a 4 m square (sparse +1 each)"
  has_success = True

  def __init__(self, env: BatchedEnv, side: float = 4.0, radius: float = 0.5):
    super().__init__(env)
    s = side
    self.points = torch.tensor([[s, 0.0], [s, s], [0.0, s], [0.0, 0.0], [s, 0.0]], device=env.torch_device)
    self.radius = radius
    self.next = torch.zeros(env.num_worlds, dtype=torch.long, device=env.torch_device)
    self.final_next = self.next.clone()
    self.obs_dim = 2 + len(self.points)  # offset to the next waypoint + its one-hot index

  def reset(self) -> None:
    super().reset()
    self.next.zero_()
    self.final_next.zero_()

  def observation(self) -> torch.Tensor:
    """The offset to the next waypoint and which one it is (one-hot)."""
    index = self.next.clamp(max=len(self.points) - 1)
    onehot = torch.nn.functional.one_hot(index, len(self.points)).float()
    return torch.cat([self.points[index] - self.env.com_xy, onehot], dim=-1)

  def reward(self) -> torch.Tensor:
    env = self.env
    target = self.points[self.next.clamp(max=len(self.points) - 1)]
    # A diverged world's final x-y is zeros, where the 4th waypoint lies: not a visit.
    hit = ((env.final_com_xy - target).norm(dim=-1) < self.radius) & (self.next < len(self.points)) & ~env.unstable
    self.next += hit.long()
    self.success |= self.next >= len(self.points)
    reward = hit.float()
    self.final_next, self.final_success = self.next.clone(), self.success.clone()  # before the reset
    self.next = torch.where(env.done, torch.zeros_like(self.next), self.next)
    self.success &= ~env.done
    return reward

  def metrics(self) -> dict[str, torch.Tensor]:
    """Waypoints reached in the episode the last step belonged to."""
    return {"waypoints_reached": self.final_next.float()}


class Hurdles(Task):
  """Cheetah hurdles: forward reward of HalfCheetah-v5 on a track with 0.25 m hurdles every 3 m."""

  description = "run forward over 0.25 m hurdles every 3 m"
  obs_dim = 1

  def observation(self) -> torch.Tensor:
    """Distance to the next hurdle ahead (m), read as a sensor of range HURDLE_SPACING: the v5
    observation has no x position. Before the first hurdle (reset noise puts x just below 0) and
    past the last one it reads its range, no hurdle within it."""
    x = self.env.com_xy[:, :1]
    passed = torch.floor(x / HURDLE_SPACING)
    ahead = HURDLE_SPACING * (passed + 1) - x
    return torch.where((passed >= 0) & (passed < HURDLE_COUNT), ahead, torch.full_like(x, HURDLE_SPACING))

  def metrics(self) -> dict[str, torch.Tensor]:
    passed = torch.floor(self.env.final_com_xy[:, 0] / HURDLE_SPACING)
    return {"hurdles_cleared": torch.clamp(passed, 0, HURDLE_COUNT)}


# task name -> (env name, task class, description)
TASKS: dict[str, tuple[str, type[Task]]] = {
  "point_nav_x": ("point_nav", ForwardX),
  "point_nav_goal": ("point_nav", GoalReach),
  "cheetah_hurdle": ("cheetah_hurdle", Hurdles),
  "ant_navigation": ("ant", Waypoints),
}


def _runs_skills_of(task_env: str, skills_env: str) -> bool:
  """Whether a task's env takes skills trained on skills_env (the hurdle track takes half_cheetah's)."""
  return skills_env == task_env or (task_env == "cheetah_hurdle" and skills_env == "half_cheetah")


def _has_v5_twin(env_name: str) -> bool:
  """Whether the env has a Gymnasium v5 twin whose reward `<env>_v5` is (point_nav has none)."""
  from diayn_warp.sim import get_spec

  try:
    return get_spec(env_name).gym_id is not None
  except UnknownEnvError:
    return False


def task_names(env_name: str) -> list[str]:
  """The tasks for skills trained on env_name."""
  v5 = [f"{env_name}_v5"] if _has_v5_twin(env_name) else []
  return sorted([name for name, (env, _) in TASKS.items() if _runs_skills_of(env, env_name)] + v5)


def make_task(name: str, env: BatchedEnv) -> Task:
  """A task bound to an env; `<env>_v5` is the env's own reward."""
  if name == f"{env.spec.name}_v5" and _has_v5_twin(env.spec.name):
    return Task(env)
  if name in TASKS:
    _check_skills_fit(name, env.spec.name)
    return TASKS[name][1](env)
  raise UnknownEnvError(
    f"unknown task {name!r} for env {env.spec.name!r}; choose one of: {', '.join(task_names(env.spec.name))}"
  )


def _check_skills_fit(task: str, skills_env: str) -> None:
  env_name = TASKS[task][0]
  if not _runs_skills_of(env_name, skills_env):
    raise ValueError(
      f"task {task!r} runs on env {env_name!r}, but the skills were trained on {skills_env!r}; "
      f"choose one of: {', '.join(task_names(skills_env))}"
    )


def task_env_name(name: str, skills_env: str) -> str:
  """The env a task runs in (cheetah_hurdle swaps half_cheetah's flat floor for a hurdle track),
  checked against the env the skills were trained on before any env is built."""
  if name in TASKS:
    _check_skills_fit(name, skills_env)
    return TASKS[name][0]
  return skills_env
