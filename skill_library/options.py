"""Skills as temporally extended actions ("options") over any Gymnasium-style env.

Duck-typed: `env` needs only `step(action) -> (obs, reward, terminated, truncated, info)`, so
this module imports neither gymnasium nor torch. Downstream HRL code picks a skill, calls
`run_skill`, and sees one macro-step.
"""

from __future__ import annotations

import numpy as np

from skill_library.library import SkillLibrary


def run_skill(env, library: SkillLibrary, skill: int, k: int, obs, rng: np.random.Generator | None = None):
  """Run `skill` for up to k env steps from `obs` (stopping early if the episode ends).

  Returns (obs, summed reward, terminated, truncated, info) where info["steps"] counts the env
  steps taken and info["infos"] holds each step's info. With `rng` the skill samples its actions
  (as in training); without, it acts deterministically.
  """
  if k < 1:
    raise ValueError(f"k must be >= 1 (got {k})")
  policy = library.skill(skill)
  total, infos = 0.0, []
  terminated = truncated = False
  for _ in range(k):
    action = library.sample(obs, skill, rng) if rng is not None else policy(obs)
    obs, reward, terminated, truncated, info = env.step(action)
    total += float(reward)
    infos.append(info)
    if terminated or truncated:
      break
  return obs, total, terminated, truncated, {"steps": len(infos), "infos": infos}


class SkillOptionEnv:
  """Wrap an env so that an action is a skill index, run for k steps (a discrete macro-action)."""

  def __init__(self, env, library: SkillLibrary, k: int):
    self.env, self.library, self.k = env, library, k
    self.num_skills = library.num_skills
    self._obs = None

  def reset(self, **kwargs):
    self._obs, info = self.env.reset(**kwargs)
    return self._obs, info

  def step(self, skill: int):
    if self._obs is None:
      raise RuntimeError("call reset() before step()")
    self._obs, reward, terminated, truncated, info = run_skill(self.env, self.library, int(skill), self.k, self._obs)
    return self._obs, reward, terminated, truncated, info
