"""Behaviour of the batched env on Warp's CPU device: resets, noise, the guard, overflow, adapters."""

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

from diayn_warp.sim import BatchedEnv, SimulationOverflowError, UnknownEnvError, WarpVectorEnv, env_names, gym_id


@pytest.fixture(scope="module")
def cheetah():
  return BatchedEnv(name="half_cheetah", num_worlds=4, device="cpu", seed=3)


def test_registry_lists_the_paper_envs():
  assert {"half_cheetah", "hopper", "walker2d", "ant", "humanoid", "point_nav"} <= set(env_names())
  with pytest.raises(UnknownEnvError, match="unknown env 'cheeta'; choose one of"):
    BatchedEnv(name="cheeta", device="cpu")


def test_masked_reset_touches_only_chosen_worlds(cheetah):
  cheetah.reset(seed=1)
  for _ in range(5):
    cheetah.step(torch.full((4, 6), 0.5))
  before_qpos, before_obs = cheetah.qpos.clone(), cheetah.obs.clone()
  before_steps = cheetah.episode_step.clone()
  mask = torch.tensor([False, True, False, True])
  cheetah.reset(mask=mask)
  assert torch.equal(cheetah.qpos[~mask], before_qpos[~mask])
  assert torch.equal(cheetah.obs[~mask], before_obs[~mask])
  assert torch.equal(cheetah.episode_step[~mask], before_steps[~mask])
  assert torch.all(cheetah.episode_step[mask] == 0)
  # Reset worlds are back near qpos0 (noise scale 0.1), the others have moved on.
  qpos0 = torch.as_tensor(cheetah.mj_model.qpos0, dtype=torch.float32)
  assert torch.all((cheetah.qpos[mask] - qpos0).abs() <= 0.1 + 1e-6)
  assert not torch.allclose(cheetah.qpos[mask], before_qpos[mask])
  # Indices or 0/1 numbers would cast to booleans naming other worlds: refused, as is a wrong length.
  with pytest.raises(ValueError, match=r"reset mask must be booleans, one per world \(got dtype torch.int64\)"):
    cheetah.reset(mask=[1, 3, 0, 0])
  with pytest.raises(ValueError, match=r"reset mask must have shape \(4,\), got \(2,\)"):
    cheetah.reset(mask=np.array([True, False]))


def test_reset_noise_follows_the_seed(cheetah):
  cheetah.reset(seed=7)
  first = cheetah.qpos.clone(), cheetah.qvel.clone()
  cheetah.reset(seed=7)
  assert torch.equal(cheetah.qpos, first[0]) and torch.equal(cheetah.qvel, first[1])
  cheetah.reset(seed=8)
  assert not torch.allclose(cheetah.qpos, first[0])
  # Worlds draw from independent streams: no two worlds start alike.
  assert torch.unique(cheetah.qpos[:, 1]).numel() == 4


def test_reset_noise_distribution_matches_v5():
  env = BatchedEnv(name="point_nav", num_worlds=512, device="cpu", seed=0)
  qpos0 = torch.as_tensor(env.mj_model.qpos0, dtype=torch.float32)
  noise = (env.qpos - qpos0).flatten().numpy()
  vel = env.qvel.flatten().numpy()
  # point_nav: U(-0.1, 0.1) on qpos and qvel: mean 0, std 0.1/sqrt(3) = 0.0577
  assert abs(noise.mean()) < 0.01 and abs(noise.std() - 0.0577) < 0.005
  assert np.all(np.abs(noise) <= 0.1 + 1e-6) and np.all(np.abs(vel) <= 0.1 + 1e-6)
  cheetah = BatchedEnv(name="half_cheetah", num_worlds=256, device="cpu", seed=0)
  vel = cheetah.qvel.flatten().numpy()
  # half_cheetah: qvel = 0.1 * N(0, 1)
  assert abs(vel.mean()) < 0.01 and abs(vel.std() - 0.1) < 0.01 and np.abs(vel).max() > 0.25


def test_nan_in_one_world_resets_that_world_only(cheetah):
  cheetah.reset(seed=2)
  cheetah.step(torch.zeros(4, 6))
  cheetah.qvel[2, 3] = float("nan")
  steps_before = cheetah.episode_step.clone()
  cheetah.step(torch.zeros(4, 6))
  assert cheetah.unstable.tolist() == [False, False, True, False]
  assert cheetah.truncated[2] and not cheetah.terminated[2]
  assert int(cheetah.episode_step[2]) == 0
  assert torch.equal(cheetah.episode_step[[0, 1, 3]], steps_before[[0, 1, 3]] + 1)
  assert torch.isfinite(cheetah.qvel).all() and torch.isfinite(cheetah.obs).all()
  assert torch.isfinite(cheetah.final_obs).all()
  assert float(cheetah.reward[2]) == 0.0
  # Its terminal observation and x-y (what the replay stores, and DIAYN+prior's feature) are zeros:
  # a NaN or 1e20 there turned the losses of its zero-weight replay row into NaN.
  assert cheetah.final_obs[2].abs().sum() == 0 and cheetah.final_com_xy[2].tolist() == [0.0, 0.0]
  assert (cheetah.final_obs[[0, 1, 3]].abs().sum(1) > 0).all()
  cheetah.qpos[1, 0] = 1e20  # finite, past the instability limit
  cheetah.step(torch.zeros(4, 6))
  assert cheetah.unstable.tolist() == [False, True, False, False]
  assert cheetah.final_obs[1].abs().sum() == 0 and cheetah.final_com_xy[1].tolist() == [0.0, 0.0]
  cheetah.step(torch.zeros(4, 6))
  assert not cheetah.unstable.any()


def test_overflow_gives_a_clear_error():
  env = BatchedEnv(name="half_cheetah", num_worlds=2, device="cpu", nconmax=1, overflow_check_interval=1000)
  for _ in range(40):
    env.step(torch.zeros(2, 6))
  with pytest.raises(SimulationOverflowError, match=r"half_cheetah: contacts overflowed .* rebuild the env with nconmax=\d+") as err:
    env.check_overflow()
  suggested = int(str(err.value).rsplit("=", 1)[1])
  # The suggested allocation fits the same rollout.
  env = BatchedEnv(name="half_cheetah", num_worlds=2, device="cpu", nconmax=suggested, overflow_check_interval=1000)
  for _ in range(40):
    env.step(torch.zeros(2, 6))
  env.check_overflow()


def test_episode_time_limit_truncates_and_never_terminates():
  """Truncation (a time limit) must not read as termination: SAC would stop bootstrapping there."""
  for name, act_dim in (("point_nav", 2), ("half_cheetah", 6)):
    env = BatchedEnv(name=name, num_worlds=3, device="cpu", max_episode_steps=5)
    for t in range(5):
      env.step(torch.zeros(3, act_dim))
      assert bool(env.truncated.all()) == (t == 4) and not bool(env.terminated.any())
    assert torch.all(env.episode_step == 0)


def test_captured_cpu_step_replays_the_eager_launches_bitwise():
  """Warp's CPU graph replay runs the same kernels as the eager step, resets and branch included."""
  envs = [BatchedEnv(name="half_cheetah", num_worlds=4, device="cpu", seed=5, max_episode_steps=7, use_graph=g)
          for g in (False, True)]  # fmt: skip
  assert [e.captured for e in envs] == [False, True]
  gen = torch.Generator().manual_seed(0)
  resets = 0
  for _ in range(20):
    action = torch.rand(4, 6, generator=gen) * 2 - 1
    for e in envs:
      e.step(action)
    resets += int(envs[0].done.sum())
    for key in ("obs", "final_obs", "reward", "done", "com_xy", "qpos"):
      assert torch.equal(getattr(envs[0], key), getattr(envs[1], key)), key
  assert resets == 4 * 2  # two time-limit resets per world went through the captured branch
  for e in envs:  # a reset with a new seed, then the training path (launch_step replays on the CPU)
    e.reset(seed=9)
  for _ in range(5):
    action = torch.rand(4, 6, generator=gen) * 2 - 1
    envs[0].step(action)
    envs[1].action.copy_(action)
    envs[1].launch_step()
    envs[1].count_step()
    for key in ("obs", "reward", "qpos"):
      assert torch.equal(getattr(envs[0], key), getattr(envs[1], key)), key


def test_point_nav_moves_at_the_commanded_velocity():
  env = BatchedEnv(name="point_nav", num_worlds=2, device="cpu")
  env.reset(seed=0)
  start = env.com_xy.clone()
  for _ in range(20):
    env.step(torch.tensor([[1.0, 0.0], [0.0, -1.0]]))
  moved = env.com_xy - start
  # 20 steps of 0.1 s at up to 1 m/s, minus the velocity ramp-up.
  assert 1.7 < float(moved[0, 0]) <= 2.0 and abs(float(moved[0, 1])) < 0.1
  assert -2.0 <= float(moved[1, 1]) < -1.7
  assert abs(float(env.xy_velocity[0, 0]) - 1.0) < 0.05


def test_check_env_passes_on_the_single_world_adapter():
  env = gym.make(gym_id("point_nav")).unwrapped
  check_env(env, skip_render_check=True)


def test_gym_make_max_episode_steps_sets_the_episode_length():
  """It went to gym.make's TimeLimit alone: the world's own limit still cut longer episodes at its
  default, and the registered spec stated no limit."""
  from diayn_warp.sim.registry import get_spec

  default = get_spec("point_nav").max_episode_steps
  assert gym.spec(gym_id("point_nav")).max_episode_steps == default
  for limit in (3, default + 20):
    env = gym.make(gym_id("point_nav"), max_episode_steps=limit)
    env.reset(seed=0)
    ends = [t + 1 for t in range(limit) if any(env.step(np.zeros(2, np.float32))[2:4])]
    assert ends == [limit], (limit, ends)
  env = gym.make(gym_id("point_nav"))  # the registered limit, as Gymnasium's v5 envs have theirs
  env.reset(seed=0)
  assert [t + 1 for t in range(default) if any(env.step(np.zeros(2, np.float32))[2:4])] == [default]


def test_vector_env_same_step_autoreset():
  venv = WarpVectorEnv("point_nav", num_envs=3, device="cpu", max_episode_steps=4)
  obs, _ = venv.reset(seed=0)
  assert obs.shape == (3, 4) and venv.action_space.shape == (3, 2)
  for _ in range(3):
    obs, reward, terminated, truncated, infos = venv.step(np.ones((3, 2), np.float32))
  assert not truncated.any()
  obs, reward, terminated, truncated, infos = venv.step(np.ones((3, 2), np.float32))
  assert truncated.all() and infos["_final_obs"].all()
  # The returned obs starts the new episode near the origin; final_obs ended ~0.3 m along +x, +y.
  assert np.all(np.abs(obs[:, :2]) < 0.2)
  assert np.all(infos["final_obs"][:, :2] > 0.15)
  assert np.allclose(infos["final_com_xy"], infos["final_obs"][:, :2]) and np.allclose(infos["com_xy"], obs[:, :2])
  # final_info holds the terminal infos, masked as Gymnasium's SyncVectorEnv masks them.
  final = infos["final_info"]
  assert infos["_final_info"].all() and final["_com_xy"].all() and np.array_equal(final["com_xy"], infos["final_com_xy"])
  assert np.array_equal(final["reward_ctrl"], infos["reward_ctrl"]) and set(final) >= {"x_velocity", "unstable"}
  _, _, _, _, infos = venv.step(np.ones((3, 2), np.float32))
  assert not infos["_final_info"].any() and not infos["final_info"]["_x_velocity"].any()
  made = gym.make_vec(gym_id("point_nav"), num_envs=2, vectorization_mode="vector_entry_point", device="cpu")
  assert isinstance(made, WarpVectorEnv) and made.reset(seed=0)[0].shape == (2, 4)
  # Two envs reset without a seed start apart (as Gymnasium's own do); a config seed is kept.
  a, b = (WarpVectorEnv("point_nav", num_envs=2, device="cpu").reset()[0] for _ in range(2))
  assert not np.array_equal(a, b)
  c, d = (WarpVectorEnv("point_nav", num_envs=2, device="cpu", seed=3).reset()[0] for _ in range(2))
  assert np.array_equal(c, d)
  with pytest.raises(TypeError, match=r"^seed must be one integer for all worlds \(got list\)"):
    WarpVectorEnv("point_nav", num_envs=2, device="cpu").reset(seed=[1, 2])
  with pytest.raises(ValueError, match=r"^render_mode 'rgb_array': these envs do not render"):
    gym.make_vec(gym_id("point_nav"), num_envs=2, vectorization_mode="vector_entry_point", render_mode="rgb_array")


def test_the_single_world_adapter_reports_the_terminal_state_and_checks_its_action():
  from diayn_warp.sim.gym_adapters import WarpEnv

  env = WarpEnv("point_nav", max_episode_steps=3)  # the env's own limit (gym.make's would wrap it)
  env.reset(seed=0)
  for _ in range(3):
    obs, _, _, truncated, info = env.step(np.ones(2, np.float32))
  assert truncated and np.allclose(info["com_xy"], obs[:2])  # the episode's end, not the next one's start
  with pytest.raises(ValueError, match=r"^action must have shape \(2,\) \(got \(1,\)\)$"):
    env.step(np.ones(1, np.float32))  # would drive both actuators


def test_batched_env_takes_one_action_row_per_world_and_32_bit_seeds():
  env = BatchedEnv(name="point_nav", num_worlds=3, device="cpu")
  for action in (torch.zeros(2), torch.zeros(1, 2), torch.zeros(3, 1), torch.zeros(3, 3)):
    with pytest.raises(ValueError, match=r"^action must have shape \(3, 2\), one row per world \(got "):
      env.step(action)
  env.step(torch.zeros(3, 2, requires_grad=True))
  assert not env.action.requires_grad  # a policy's output is copied, not tracked
  for seed, error, message in ((2**32, ValueError, r"seed must lie in \[0, 2\*\*32\) \(got 4294967296\)"),
                               (-1, ValueError, r"seed must lie in \[0, 2\*\*32\) \(got -1\)"),
                               (1.5, TypeError, r"seed must be an integer in \[0, 2\*\*32\) \(got float 1.5\)")):  # fmt: skip
    with pytest.raises(error, match=f"^{message}"):
      env.reset(seed=seed)
  env.reset(seed=np.int64(5))
  with pytest.raises(TypeError, match=r"^num_worlds must be an integer \(got float 2.5\)$"):
    BatchedEnv(name="point_nav", num_worlds=2.5, device="cpu")


def test_gym_adapters_first_reset_uses_the_config_seed_and_close_releases_the_worlds():
  """A config seed started the first reset from the stream's second episodes (building the env
  drew the first), unlike reset(seed=it); the vector env's np_random_seed ignored reset's seed;
  close() kept every world's memory."""
  from diayn_warp.sim.gym_adapters import WarpEnv

  configured = WarpVectorEnv("point_nav", num_envs=2, device="cpu", seed=3)
  given = WarpVectorEnv("point_nav", num_envs=2, device="cpu")
  assert np.array_equal(configured.reset()[0], given.reset(seed=3)[0])
  assert configured.np_random_seed == given.np_random_seed == 3
  single_configured, single_given = WarpEnv("point_nav", seed=3), WarpEnv("point_nav")
  assert np.array_equal(single_configured.reset()[0], single_given.reset(seed=3)[0])
  assert single_configured.np_random_seed == single_given.np_random_seed == 3  # as the vector env's
  for env, action in ((given, np.zeros((2, 2), np.float32)), (WarpEnv("point_nav"), np.zeros(2, np.float32))):
    env.reset(seed=0)
    env.close()
    env.close()  # closing twice is allowed, as Gymnasium asks
    assert env.env is None
    with pytest.raises(RuntimeError, match=r"^Warp(Vector)?Env is closed$"):
      env.step(action)


def test_a_masked_reset_with_a_seed_reseeds_only_the_worlds_it_resets():
  """reset(mask, seed) re-seeded every world's noise stream: a world outside the mask then drew
  its next episode's start from the new seed, unlike Gymnasium, which seeds only the envs reset."""
  env, fresh = (BatchedEnv(name="point_nav", num_worlds=2, device="cpu", use_graph=False) for _ in range(2))
  env.reset(seed=1)
  kept_stream = env.rng_state[1].clone()
  env.reset(mask=np.array([True, False]), seed=5)
  fresh.reset(seed=5)
  assert env.rng_state[1] == kept_stream
  assert env.rng_state[0] == fresh.rng_state[0] and torch.equal(env.obs[0], fresh.obs[0])  # as a full reset with 5


def _mass_center_xy(env, qpos):
  """The x-y centre of mass C MuJoCo's kinematics put each world at, from its qpos alone."""
  import mujoco

  m, d = env.mj_model, mujoco.MjData(env.mj_model)
  out = []
  for q in np.asarray(qpos, dtype=np.float64):
    d.qpos[:] = q
    mujoco.mj_kinematics(m, d)
    out.append((m.body_mass[:, None] * d.xipos).sum(0)[:2] / m.body_mass.sum())
  return np.array(out)


def test_a_reset_worlds_centre_of_mass_comes_from_its_new_pose():
  """A reset world's com_xy (DIAYN+prior's feature, and the first s of its next transition) is read
  after a forward pass of its new qpos, at a step's autoreset and at reset(): skipped, it kept the
  body frames of the pose it left (half_cheetah's com is its bodies' mass centre, not qpos[:2])."""
  env = BatchedEnv(name="half_cheetah", num_worlds=3, device="cpu", seed=4, max_episode_steps=6)
  for _ in range(6):
    env.step(torch.full((3, 6), 0.7))
  assert bool(env.done.all())  # every world reset in its sixth step
  moved = np.abs(env.final_com_xy.numpy() - _mass_center_xy(env, env.qpos.numpy())).max()
  assert moved > 1e-2  # the terminal and the new pose are far enough apart to tell
  np.testing.assert_allclose(env.com_xy.numpy(), _mass_center_xy(env, env.qpos.numpy()), atol=1e-5)
  for _ in range(3):
    env.step(torch.full((3, 6), 0.7))
  mask = np.array([True, False, True])
  env.reset(mask=mask, seed=9)
  np.testing.assert_allclose(env.com_xy.numpy()[mask], _mass_center_xy(env, env.qpos.numpy()[mask]), atol=1e-5)


def test_the_single_world_adapter_truncates_at_its_time_limit_without_terminating():
  """A time limit is truncation alone (terminated=True there would stop a learner's bootstrap)."""
  from diayn_warp.sim.gym_adapters import WarpEnv

  env = WarpEnv("point_nav", max_episode_steps=3)
  env.reset(seed=0)
  flags = [env.step(np.ones(2, np.float32))[2:4] for _ in range(4)]
  assert flags == [(False, False), (False, False), (False, True), (False, False)]


def test_a_vector_env_reset_mask_resets_only_those_envs_and_final_obs_masks_the_finished():
  """options={"reset_mask": ...} restarts only the masked envs' episodes; afterwards the envs finish on
  different steps, and _final_obs flags exactly the ones that finished on each."""
  venv = WarpVectorEnv("point_nav", num_envs=2, device="cpu", max_episode_steps=3)
  venv.reset(seed=0)
  kept = venv.step(np.ones((2, 2), np.float32))[0]
  obs, _ = venv.reset(options={"reset_mask": np.array([True, False])})
  assert np.array_equal(obs[1], kept[1]) and not np.array_equal(obs[0], kept[0])
  seen = []
  for _ in range(3):
    _, _, terminated, truncated, infos = venv.step(np.ones((2, 2), np.float32))
    assert not terminated.any()
    seen.append((truncated.tolist(), infos["_final_obs"].tolist(), infos["_final_info"].tolist()))
  assert seen == [([False, False],) * 3, ([False, True],) * 3, ([True, False],) * 3]
