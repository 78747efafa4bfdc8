"""One env step from the same state and action matches Gymnasium's own C-MuJoCo v5 env.

Tolerances, measured on 24 states along a random trajectory per env (float32 MuJoCo-Warp against
float64 MuJoCo, both started from the same float32-representable state):

- hopper and walker2d, their own pyramidal cone: worst obs errors 1.4e-6 and 4.1e-5.
- humanoid, Gymnasium's model switched to Newton like ours (MuJoCo-Warp has no PGS): 1e-4 except
  on its raw contact forces, up to 4.4e-3 (solver tolerance 1e-6 in MuJoCo-Warp vs 1e-8), bound 1e-2.
- half_cheetah and ant with the elliptic cone on both sides: 6.8e-5 and 4.1e-5.

Why the cone is switched for half_cheetah and ant: for capsule-plane contacts MuJoCo-Warp 4.0.0
picks a different tangent frame than MuJoCo (C aligns the first tangent with the capsule axis),
and a pyramidal friction cone is not invariant to rotating that frame, so the same contact gets
a different friction force (ant: obs errors up to 1.0 in clipped contact forces, half_cheetah:
4e-4 in one of 24 states). The elliptic cone with isotropic friction is rotation invariant, which
isolates what this test is about: our observation layout, reward terms, health rules and the
env step around the physics. All three hold at 1e-4, the Ant included, so no looser Ant bound is
needed.
"""

import gymnasium as gym
import mujoco
import numpy as np
import pytest

from diayn_warp.sim import BatchedEnv, get_spec

OBS_ATOL = 1e-4
REWARD_ATOL = 1e-4
NUM_STATES = 24
CONE = {"half_cheetah": "elliptic", "hopper": None, "walker2d": None, "ant": "elliptic", "humanoid": None}
# Humanoid's observation holds raw (unclipped) contact forces, which carry the constraint solver's
# stopping point: MuJoCo-Warp runs at tolerance 1e-6 (float32), MuJoCo at 1e-8. Those entries get
# 1e-2 (worst seen 4.4e-3, on forces of order 1e2); every other humanoid entry holds at 1e-4.
CONTACT_FORCE_ATOL = {"humanoid": 1e-2}


def _as_float32(x):
  return np.asarray(x, dtype=np.float32).astype(np.float64)


def _states_along_random_trajectory(gym_env, rng, count):
  """Yield (qpos, qvel, qacc_warmstart) from a random-action trajectory, resetting when it ends."""
  gym_env.reset(seed=int(rng.integers(1 << 30)))
  for _ in range(count):
    for _ in range(int(rng.integers(2, 6))):
      _, _, terminated, _, _ = gym_env.step(rng.uniform(-1, 1, gym_env.action_space.shape))
      if terminated:
        gym_env.reset(seed=int(rng.integers(1 << 30)))
    d = gym_env.unwrapped.data
    yield _as_float32(d.qpos), _as_float32(d.qvel), _as_float32(d.qacc_warmstart)


def _reward_terms(info):
  """Gymnasium's info reward terms with our signs (costs negative)."""
  return {
    "forward": info["reward_forward"],
    "ctrl": -abs(info["reward_ctrl"]),
    "healthy": info.get("reward_survive", 0.0),
    "contact": -abs(info.get("reward_contact", 0.0)),
  }


@pytest.mark.parametrize("name", ["half_cheetah", "hopper", "walker2d", "ant", "humanoid"])
def test_one_step_matches_gymnasium(name):
  spec = get_spec(name)
  gym_env = gym.make(spec.gym_id).unwrapped
  if name == "humanoid":
    gym_env.model.opt.solver = mujoco.mjtSolver.mjSOL_NEWTON
  if CONE[name] == "elliptic":
    gym_env.model.opt.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
  env = BatchedEnv(name=name, num_worlds=2, device="cpu", cone=CONE[name])
  assert env.obs_dim == gym_env.observation_space.shape[0]
  rng = np.random.default_rng(0)
  contact_states = 0
  for qpos, qvel, warm in _states_along_random_trajectory(gym_env, rng, NUM_STATES):
    action = rng.uniform(-1, 1, gym_env.action_space.shape).astype(np.float32)
    gym_env.set_state(qpos, qvel)
    gym_env.data.qacc_warmstart[:] = warm
    env.set_state(qpos, qvel, warm)
    obs, reward, terminated, _, info = gym_env.step(action)
    env.step(np.tile(action, (2, 1)))
    contact_states += gym_env.data.ncon > 0

    for world in range(2):  # both worlds got the same state and action
      ours = env.final_obs[world].numpy()
      err = np.abs(ours - obs)
      if name in CONTACT_FORCE_ATOL:
        contact = np.array([n.startswith("cfrc_ext") for n in env.obs_names])
        assert err[contact].max() <= CONTACT_FORCE_ATOL[name], f"contact forces differ by {err[contact].max():.2e}"
        err = np.where(contact, 0.0, err)
      assert err.max() <= OBS_ATOL, f"obs differ by {err.max():.2e} at {env.obs_names[int(err.argmax())]}"
      for key, expected in _reward_terms(info).items():
        got = float(env.reward_terms[key][world])
        assert abs(got - expected) <= REWARD_ATOL, f"reward term {key}: ours {got} vs gymnasium {expected}"
      assert abs(float(env.reward[world]) - reward) <= REWARD_ATOL
      assert bool(env.terminated[world]) == terminated
  assert contact_states >= NUM_STATES // 8, "the trajectory should exercise contacts"


@pytest.mark.parametrize("name", ["half_cheetah", "ant"])
def test_reset_observation_matches_gymnasium(name):
  """After our masked reset, the observation equals Gymnasium's reset observation of that state."""
  spec = get_spec(name)
  gym_env = gym.make(spec.gym_id).unwrapped
  gym_env.reset(seed=0)
  env = BatchedEnv(name=name, num_worlds=3, device="cpu", seed=11)
  for _ in range(3):
    env.step(np.random.default_rng(0).uniform(-1, 1, (3, env.act_dim)).astype(np.float32))
  env.reset(mask=np.array([False, True, False]))
  qpos, qvel = env.qpos[1].numpy().astype(np.float64), env.qvel[1].numpy().astype(np.float64)
  mujoco.mj_resetData(gym_env.model, gym_env.data)
  gym_env.set_state(qpos, qvel)
  expected = gym_env._get_obs()
  assert np.abs(env.obs[1].numpy() - expected).max() <= 1e-5
