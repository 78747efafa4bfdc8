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

import math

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


def _twins(name, num_worlds):
  """Gymnasium's v5 env and ours, with the solver (humanoid: Newton, which MuJoCo-Warp needs) and cone ours use."""
  gym_env = gym.make(get_spec(name).gym_id).unwrapped
  if name == "humanoid":
    gym_env.model.opt.solver = mujoco.mjtSolver.mjSOL_NEWTON
  if CONE[name] == "elliptic":
    gym_env.model.opt.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
  return gym_env, BatchedEnv(name=name, num_worlds=num_worlds, device="cpu", cone=CONE[name])


@pytest.mark.parametrize("name", ["half_cheetah", "hopper", "walker2d", "ant", "humanoid"])
def test_one_step_matches_gymnasium(name):
  gym_env, env = _twins(name, num_worlds=2)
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
      # The x-y velocity of the forward reward; the planar runners report no y velocity, and ours is 0 there.
      velocity = env.xy_velocity[world].tolist()
      assert abs(velocity[0] - info["x_velocity"]) <= REWARD_ATOL
      assert abs(velocity[1] - info.get("y_velocity", 0.0)) <= REWARD_ATOL
  assert contact_states >= NUM_STATES // 8, "the trajectory should exercise contacts"


@pytest.mark.parametrize("name", ["half_cheetah", "ant", "humanoid"])
def test_reset_observation_matches_gymnasium(name):
  """After our masked reset, the observation equals Gymnasium's reset observation of that state: the
  contact forces (ant, humanoid) and actuator forces (humanoid) of the episode the world left are gone."""
  spec = get_spec(name)
  gym_env = gym.make(spec.gym_id).unwrapped
  gym_env.reset(seed=0)
  env = BatchedEnv(name=name, num_worlds=3, device="cpu", seed=11)
  for _ in range(4):  # the ant lands on the 4th step
    env.step(np.random.default_rng(0).uniform(-1, 1, (3, env.act_dim)).astype(np.float32))
  forces = np.array([n.startswith(("cfrc_ext", "qfrc_actuator")) for n in env.obs_names])
  if forces.any():
    assert np.abs(env.obs[1].numpy()[forces]).max() > 0.1  # world 1 leaves forces behind
  env.reset(mask=np.array([False, True, False]))
  qpos, qvel = env.qpos[1].numpy().astype(np.float64), env.qvel[1].numpy().astype(np.float64)
  mujoco.mj_resetData(gym_env.model, gym_env.data)
  gym_env.set_state(qpos, qvel)
  expected = gym_env._get_obs()
  assert np.abs(env.obs[1].numpy() - expected).max() <= 1e-5


# One step, with zero action, from states just past each health bound and a few just inside one:
# (qpos edits, qvel edits, terminated as Gymnasium says). z, pitch and the hopper's state range, both sides.
_PAST_THE_BOUNDS = {
  "hopper": [({2: 0.3}, {}, True), ({2: -0.3}, {}, True), ({1: 0.6}, {}, True), ({}, {0: 150.0}, True),
             ({}, {0: -150.0}, True), ({}, {5: 150.0}, True), ({}, {0: 50.0}, False)],
  "walker2d": [({1: 2.1}, {}, True), ({1: 0.75}, {}, True), ({2: 1.1}, {}, True), ({2: -1.1}, {}, True)],
  "ant": [({2: 1.1}, {}, True), ({2: 0.9}, {}, False)],
  "humanoid": [({2: 2.1}, {}, True), ({2: 0.9}, {}, True), ({2: 1.2}, {}, False)],
}  # fmt: skip


@pytest.mark.parametrize("name", sorted(_PAST_THE_BOUNDS))
def test_one_step_past_each_health_bound_matches_gymnasium(name):
  """The random trajectories above rarely leave the healthy ranges; these states do, on each side of each
  rule: termination, the healthy reward an unhealthy state does not earn, the observation (the hopper's
  clipped velocities) and the humanoid's contact cost at its cap of 10 (a body sunk into the floor)."""
  gym_env, env = _twins(name, num_worlds=1)
  contact = np.array([n.startswith("cfrc_ext") for n in env.obs_names])
  action = np.zeros(gym_env.action_space.shape, np.float32)
  contact_costs = []
  for qpos_edit, qvel_edit, expected in _PAST_THE_BOUNDS[name]:
    qpos, qvel = gym_env.init_qpos.copy(), gym_env.init_qvel.copy()
    qpos[list(qpos_edit)], qvel[list(qvel_edit)] = list(qpos_edit.values()), list(qvel_edit.values())
    qpos, qvel = _as_float32(qpos), _as_float32(qvel)
    gym_env.reset(seed=0)
    gym_env.set_state(qpos, qvel)
    env.set_state(qpos, qvel)
    obs, reward, terminated, _, info = gym_env.step(action)
    env.step(action[None])
    case = f"{name} qpos {qpos_edit} qvel {qvel_edit}"
    assert terminated == expected, f"{case}: Gymnasium terminates={terminated}"
    assert bool(env.terminated[0]) == terminated, case
    for key, value in _reward_terms(info).items():
      assert abs(float(env.reward_terms[key][0]) - value) <= REWARD_ATOL, f"{case}: reward term {key}"
    assert abs(float(env.reward[0]) - reward) <= REWARD_ATOL, case
    err = np.where(contact, 0.0, np.abs(env.final_obs[0].numpy() - obs))
    assert err.max() <= OBS_ATOL, f"{case}: obs differ at {env.obs_names[int(err.argmax())]}"
    contact_costs.append(float(env.reward_terms["contact"][0]))
  if name == "humanoid":  # z 0.9: at the cap; z 1.2: feet pressed into the floor, below it
    assert contact_costs[1] == -10.0 and -10.0 < contact_costs[2] < -0.5


def test_registry_numbers_are_gymnasium_v5_defaults():
  """frame_skip, time limit, reset noise, reward weights and health ranges of each env equal the values its
  Gymnasium 1.4 v5 twin is built with (its constructor's defaults)."""
  for name in ("half_cheetah", "hopper", "walker2d", "ant", "humanoid"):
    spec = get_spec(name)
    gym_env = gym.make(spec.gym_id).unwrapped
    h, r = spec.health, spec.reward
    assert spec.frame_skip == gym_env.frame_skip, name
    assert spec.max_episode_steps == gym.spec(spec.gym_id).max_episode_steps == 1000, name
    assert spec.reset_noise_scale == gym_env._reset_noise_scale, name
    assert (r.forward_weight, r.ctrl_cost_weight) == (gym_env._forward_reward_weight, gym_env._ctrl_cost_weight), name
    assert r.healthy_reward == getattr(gym_env, "_healthy_reward", 0.0), name
    assert r.contact_cost_weight == getattr(gym_env, "_contact_cost_weight", 0.0), name
    assert h.terminate_when_unhealthy == getattr(gym_env, "_terminate_when_unhealthy", False), name
    if hasattr(gym_env, "_healthy_z_range"):
      assert tuple(h.z_range) == tuple(gym_env._healthy_z_range), name
    assert tuple(h.angle_range) == tuple(getattr(gym_env, "_healthy_angle_range", (-math.inf, math.inf))), name
    assert tuple(h.state_range) == tuple(getattr(gym_env, "_healthy_state_range", (-math.inf, math.inf))), name
  ant, humanoid = gym.make("Ant-v5").unwrapped, gym.make("Humanoid-v5").unwrapped
  assert get_spec("ant").reward.contact_force_clip == ant._contact_force_range[1] == -ant._contact_force_range[0] == 1.0
  assert get_spec("ant").reward.main_body == ant._main_body
  assert get_spec("humanoid").reward.contact_cost_max == humanoid._contact_cost_range[1] == 10.0


@pytest.mark.parametrize("name", ["half_cheetah", "hopper", "walker2d", "ant", "humanoid"])
def test_reset_noise_matches_gymnasium(name):
  """The spread of 64 fresh starts matches 64 of Gymnasium's: qpos + U(-s, s) everywhere, qvel + U(-s, s)
  (hopper, walker2d, humanoid) or s * N(0, 1) (half_cheetah, ant), with each env's own s."""
  gym_env = gym.make(get_spec(name).gym_id).unwrapped
  ours = BatchedEnv(name=name, num_worlds=64, device="cpu", seed=0, use_graph=False)
  theirs = {"qpos": [], "qvel": []}
  for seed in range(64):
    gym_env.reset(seed=seed)
    theirs["qpos"].append(gym_env.data.qpos.copy())
    theirs["qvel"].append(gym_env.data.qvel.copy())
  for field, our, start in (("qpos", ours.qpos, gym_env.init_qpos), ("qvel", ours.qvel, gym_env.init_qvel)):
    a, b = (our.numpy() - start).ravel(), (np.array(theirs[field]) - start).ravel()
    assert 0.8 < a.std() / b.std() < 1.25, f"{name} {field}: noise std {a.std():.2e} vs Gymnasium's {b.std():.2e}"
    largest = np.abs(a).max(), np.abs(b).max()
    assert 0.8 < largest[0] / largest[1] < 1.25, f"{name} {field}: largest noise {largest[0]:.2e} vs {largest[1]:.2e}"
