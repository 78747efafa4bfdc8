"""Behaviour of the batched env on Warp's CPU device: resets, noise, the guard, overflow, adapters."""

import dataclasses
import re

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

from diayn_warp.sim import (
  BatchedEnv,
  SimulationOverflowError,
  UnknownEnvError,
  WarpVectorEnv,
  env_names,
  get_spec,
  gym_id,
  kernels,
  quiet,
  register,
)
from diayn_warp.sim.types import NoiseKind


@pytest.fixture(scope="module")
def cheetah():
  return BatchedEnv(name="half_cheetah", num_worlds=4, device="cpu", seed=3)


def test_registry_lists_the_paper_envs():
  assert {"half_cheetah", "hopper", "walker2d", "ant", "humanoid", "point_nav"} <= set(env_names())
  with pytest.raises(UnknownEnvError, match="unknown env 'cheeta'; choose one of"):
    BatchedEnv(name="cheeta", device="cpu")
  # A user env under a taken name is refused, not swapped in for the registered one.
  with pytest.raises(ValueError, match=r"^env 'hopper' is already registered$"):
    register(dataclasses.replace(get_spec("walker2d"), name="hopper"))
  assert get_spec("hopper").gym_id == "Hopper-v5"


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


def test_envs_with_first_worlds_draw_the_reset_noise_of_one_larger_env():
  """Distributed training gives each process's env its first_world: together they start as one env
  of all their worlds, so no two processes draw the same noise."""
  whole = BatchedEnv(name="half_cheetah", num_worlds=4, device="cpu", seed=3)
  parts = [BatchedEnv(name="half_cheetah", num_worlds=2, device="cpu", seed=3, first_world=first) for first in (0, 2)]
  assert torch.equal(torch.cat([part.rng_state for part in parts]), whole.rng_state)
  assert torch.equal(torch.cat([part.qpos for part in parts]), whole.qpos)
  parts[1].reset(seed=5)
  whole.reset(seed=5)
  assert torch.equal(parts[1].qvel, whole.qvel[2:])
  for first in (-1, 2**31 - 2, 1.0):
    with pytest.raises(ValueError, match=r"^first_world must be an integer in \[0, 2\*\*31 - num_worlds\) "):
      BatchedEnv(name="point_nav", num_worlds=2, device="cpu", first_world=first)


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
  cheetah.qvel[3, 0] = 1e11  # the same in an entry the observation holds (x is left out of it); physics keeps it finite
  cheetah.step(torch.zeros(4, 6))
  assert cheetah.unstable.tolist() == [False, True, False, True]
  assert cheetah.final_obs[[1, 3]].abs().sum() == 0 and cheetah.final_com_xy[[1, 3]].abs().sum() == 0
  cheetah.step(torch.zeros(4, 6))
  assert not cheetah.unstable.any()


def test_overflow_gives_a_clear_error():
  env = BatchedEnv(name="half_cheetah", num_worlds=2, device="cpu", nconmax=1, overflow_check_interval=1000)
  for _ in range(40):
    env.step(torch.zeros(2, 6))
  with pytest.raises(
    SimulationOverflowError, match=r"half_cheetah: contacts overflowed .* rebuild the env with nconmax=\d+"
  ) as err:
    env.check_overflow()
  suggested = int(str(err.value).rsplit("=", 1)[1])
  total = int(re.search(r"contacts overflowed \((\d+) over 2 worlds", str(err.value)).group(1))
  assert suggested < total  # an allocation per world, not the count over both worlds (x4096 worlds: out of memory)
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


def test_the_kernels_env_params_carry_each_registered_spec_as_float32():
  """One EnvParams struct per env replaces two dozen launch arguments; every number of the spec lands
  in its field, rounded to float32 as a kernel argument was, an infinite bound as the largest float32."""
  big = np.float32(kernels.FLOAT32_BIG)
  for name in env_names():
    spec = get_spec(name)
    h, r = spec.health, spec.reward
    p = kernels.env_params(spec, dt=0.05, max_episode_steps=17)
    assert (p.dt, p.max_episode_steps) == (np.float32(0.05), 17)
    assert (p.position_source, p.main_body, p.planar_xy) == (int(r.position_source), r.main_body, spec.planar_xy)
    for field in ("forward_weight", "ctrl_cost_weight", "healthy_reward", "contact_cost_weight"):
      assert getattr(p, field) == np.float32(getattr(r, field)), (name, field)
    assert p.contact_force_clip == np.float32(min(r.contact_force_clip, big))
    assert p.contact_cost_max == np.float32(min(r.contact_cost_max, big))
    for rule in ("z", "angle", "state"):
      lo, hi = getattr(h, f"{rule}_range")
      assert getattr(p, f"{rule}_lo") == (np.float32(lo) if np.isfinite(lo) else -big), (name, rule)
      assert getattr(p, f"{rule}_hi") == (np.float32(hi) if np.isfinite(hi) else big), (name, rule)
    assert (p.z_index, p.angle_index, p.state_start) == (h.z_index, h.angle_index, h.state_start)
    assert (p.require_finite, p.inclusive, p.terminate_when_unhealthy) == (
      h.require_finite,
      h.inclusive,
      h.terminate_when_unhealthy,
    )
    assert p.reset_noise_scale == np.float32(spec.reset_noise_scale)
    assert p.qvel_normal == (spec.qvel_noise == NoiseKind.NORMAL)


def test_captured_cpu_step_replays_the_eager_launches_bitwise():
  """Warp's CPU graph replay runs the same kernels as the eager step, resets and branch included."""
  envs = [
    BatchedEnv(name="half_cheetah", num_worlds=4, device="cpu", seed=5, max_episode_steps=7, use_graph=g)
    for g in (False, True)
  ]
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
  assert (
    infos["_final_info"].all() and final["_com_xy"].all() and np.array_equal(final["com_xy"], infos["final_com_xy"])
  )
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
  for seed, error, message in (
    (2**32, ValueError, r"seed must lie in \[0, 2\*\*32\) \(got 4294967296\)"),
    (-1, ValueError, r"seed must lie in \[0, 2\*\*32\) \(got -1\)"),
    (1.5, TypeError, r"seed must be an integer in \[0, 2\*\*32\) \(got float 1.5\)"),
  ):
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
  # As Gymnasium's SyncVectorEnv: a mask of no env is refused, and nothing is reset.
  venv.step(np.ones((2, 2), np.float32))
  steps = venv.env.episode_step.tolist()
  with pytest.raises(
    ValueError, match=r"^options\['reset_mask'\] must hold at least one True; to reset no env, do not call reset$"
  ):
    venv.reset(options={"reset_mask": np.zeros(2, bool)})
  with pytest.raises(ValueError, match="at least one True"):
    gym.vector.SyncVectorEnv([lambda: gym.make("CartPole-v1")] * 2).reset(options={"reset_mask": np.zeros(2, bool)})
  assert venv.env.episode_step.tolist() == steps and min(steps) > 0


def test_constraint_overflow_suggests_an_njmax_with_headroom_that_fits():
  env = BatchedEnv(name="half_cheetah", num_worlds=1, device="cpu", njmax=4, overflow_check_interval=1000)
  for _ in range(10):
    env.step(torch.zeros(1, 6))
  with pytest.raises(
    SimulationOverflowError,
    match=r"^half_cheetah: constraint rows overflowed \(a world needed (\d+) "
    r"with njmax=4 per world\); rebuild the env with njmax=\d+$",
  ) as err:
    env.check_overflow()
  needed = int(re.search(r"needed (\d+)", str(err.value)).group(1))
  suggested = int(str(err.value).rsplit("=", 1)[1])
  assert needed > 4 and suggested > needed  # headroom over the peak it saw
  env = BatchedEnv(name="half_cheetah", num_worlds=1, device="cpu", njmax=suggested, overflow_check_interval=1000)
  for _ in range(10):
    env.step(torch.zeros(1, 6))
  env.check_overflow()


def test_an_unstable_world_is_cut_off_without_reward_even_where_it_would_terminate():
  """A hopper with a NaN is unhealthy too (its state leaves the healthy range): it must read as truncated,
  never terminated. One whose x (outside the health rules) diverged is still healthy: it must earn nothing,
  not its healthy reward. An acceleration past 1e10 alone (MuJoCo's mj_checkAcc) marks a world diverged,
  though its velocity and position are still finite."""
  import warp as wp

  env = BatchedEnv(name="hopper", num_worlds=3, device="cpu", seed=1)
  env.step(torch.zeros(3, 3))
  env.qvel[1, 4] = float("nan")
  env.qpos[2, 0] = 1e20
  env.step(torch.zeros(3, 3))
  assert env.unstable.tolist() == [False, True, True] and env.truncated.tolist() == [False, True, True]
  assert env.terminated.tolist() == [False, False, False]
  assert float(env.reward[0]) > 0.9  # the stable world earns its 1.0 for standing
  for world in (1, 2):
    assert [float(env.reward_terms[k][world]) for k in ("forward", "ctrl", "contact", "healthy")] == [0.0] * 4
    assert float(env.reward[world]) == 0.0
  point = BatchedEnv(name="point_nav", num_worlds=2, device="cpu", seed=1)
  wp.to_torch(point.data.qfrc_applied)[1, 0] = 5e10  # unit mass, dt 0.1: qacc 5e10, qvel 5e9, x 5e8
  point.step(torch.zeros(2, 2))
  assert point.unstable.tolist() == [False, True] and point.truncated.tolist() == [False, True]
  assert int(point.episode_step[1]) == 0 and float(point.qpos[1].abs().max()) <= 0.1 + 1e-6  # reset to a fresh start
  assert float(wp.to_torch(point.data.qfrc_applied)[1].abs().max()) == 0.0  # the force went with the reset
  point.step(torch.zeros(2, 2))
  assert not point.unstable.any()


def test_terminate_when_unhealthy_off_runs_a_fallen_world_on_without_its_healthy_reward():
  """A hopper dropped below its 0.7 m healthy height ends its episode by default (Gymnasium v5); with
  terminate_when_unhealthy=False it runs on, unhealthy, earning no healthy reward, while the standing
  world earns its 1.0 either way."""
  for terminate, ended in ((None, True), (False, False)):
    env = BatchedEnv(name="hopper", num_worlds=2, device="cpu", seed=1, terminate_when_unhealthy=terminate)
    assert env.terminate_when_unhealthy is ended and env.describe()["terminate_when_unhealthy"] is ended
    env.step(torch.zeros(2, 3))
    env.qpos[1, 1] = 0.3
    env.step(torch.zeros(2, 3))
    assert env.terminated.tolist() == [False, ended] and not env.truncated.any()
    assert env.episode_step.tolist() == [2, 0 if ended else 2]
    assert env.reward_terms["healthy"].tolist() == [1.0, 0.0]


def test_unfinished_worlds_observe_their_terminal_state_and_reset_clears_the_step_flags():
  """A world that did not finish starts its next step where this one ended: obs is final_obs and com_xy
  is final_com_xy (half_cheetah's com is its mass centre, not qpos), even on steps where another world
  reset and the body frames were recomputed. After building the env and after reset() the same holds,
  and no world is left flagged done."""
  env = BatchedEnv(name="half_cheetah", num_worlds=3, device="cpu", seed=2, max_episode_steps=4)
  assert torch.equal(env.final_obs, env.obs) and torch.equal(env.final_com_xy, env.com_xy)
  env.step(torch.full((3, 6), 0.5))
  env.reset(mask=np.array([True, False, False]))  # world 0 now ends its episodes a step after the others
  assert not (env.done.any() or env.truncated.any() or env.terminated.any() or env.unstable.any())
  assert torch.equal(env.final_obs, env.obs) and torch.equal(env.final_com_xy, env.com_xy)
  gen = torch.Generator().manual_seed(0)
  ends = 0
  for _ in range(8):
    env.step(torch.rand(3, 6, generator=gen) * 2 - 1)
    going = ~env.done
    assert torch.equal(env.obs[going], env.final_obs[going]) and torch.equal(env.com_xy[going], env.final_com_xy[going])
    if env.done.any():
      ends += 1
      assert going.any()  # some world went on through the reset of another
      assert (env.obs[env.done] - env.final_obs[env.done]).abs().max() > 1e-3  # a finished world starts afresh
  assert ends == 4 and env.truncated.tolist() == [True, False, False]  # worlds 1, 2 end at steps 3, 7; world 0 at 4, 8
  env.reset(mask=np.array([False, True, True]))
  assert not (env.done.any() or env.truncated.any())  # world 0's end is not reported again
  assert torch.equal(env.final_obs, env.obs) and torch.equal(env.final_com_xy, env.com_xy)


def test_a_reset_world_forgets_its_previous_episode():
  """Reset to the same start, a world follows the same trajectory bit for bit whatever it did before:
  the solver's warm start, actuator and contact forces of the last episode are cleared with it. The ant
  observes its contact forces, so a stale one would show in its first observation."""
  actions = torch.rand(12, 1, 8, generator=torch.Generator().manual_seed(0)) * 2 - 1
  used, fresh = (BatchedEnv(name="ant", num_worlds=1, device="cpu", seed=3) for _ in range(2))
  for a in actions[:4]:
    used.step(a)
  contact = torch.tensor([n.startswith("cfrc_ext") for n in used.obs_names])
  assert float(used.obs[0, contact].abs().max()) > 0.1  # it landed: contact forces in its observation
  traces = []
  for env in (used, fresh):
    env.reset(seed=5)
    trace = [env.obs.clone()]
    for a in actions:
      env.step(a)
      trace += [env.final_obs.clone(), env.reward.clone()]
    traces.append(trace)
  assert torch.equal(traces[0][0], traces[1][0])  # the first observation
  assert all(torch.equal(a, b) for a, b in zip(traces[0], traces[1]))


def test_each_episode_of_a_world_starts_from_new_reset_noise():
  """The noise stream moves on with every reset: a world's episodes start apart, after a time limit and
  after reset() without a seed, as a Gymnasium env's do."""
  env = BatchedEnv(name="point_nav", num_worlds=2, device="cpu", seed=0, max_episode_steps=2)
  starts = [env.qvel.clone()]
  for _ in range(3):
    env.step(torch.zeros(2, 2))
    env.step(torch.zeros(2, 2))
    assert bool(env.done.all())
    starts.append(env.qvel.clone())
  env.reset()
  starts.append(env.qvel.clone())
  starts = torch.stack(starts)  # [episode, world, dof]
  for w in range(2):
    assert torch.unique(starts[:, w, 0]).numel() == len(starts), f"world {w} repeated a start: {starts[:, w, 0]}"


def test_include_xy_overrides_the_envs_default():
  """half_cheetah leaves x out of its observation (v5) unless asked; point_nav keeps its x-y unless told not to."""
  cheetah = BatchedEnv(name="half_cheetah", num_worlds=2, device="cpu", include_xy=True)
  assert cheetah.include_xy and cheetah.obs_dim == 18 and cheetah.obs_names[0].startswith("qpos[0]")
  cheetah.step(torch.full((2, 6), 0.5))
  assert torch.equal(cheetah.obs[:, :9], cheetah.qpos) and torch.equal(cheetah.obs[:, 9:], cheetah.qvel)
  point = BatchedEnv(name="point_nav", num_worlds=2, device="cpu", include_xy=False)
  assert not point.include_xy and point.obs_dim == 2
  point.step(torch.ones(2, 2))
  assert torch.equal(point.obs, point.qvel)


def test_a_loaded_state_continues_the_episodes_exactly():
  """load_state_dict() into an env elsewhere in its own episodes: the next steps equal the saved env's, the
  first one's reward too (its x velocity differentiates against the position before the step), and the
  time-limit resets with their noise."""
  actions = torch.rand(9, 2, 6, generator=torch.Generator().manual_seed(0)) * 2 - 1
  saved, loaded = (
    BatchedEnv(name="half_cheetah", num_worlds=2, device="cpu", seed=seed, max_episode_steps=4) for seed in (1, 2)
  )
  for a in actions[:2]:
    saved.step(a)
  loaded.step(-actions[0])
  loaded.load_state_dict(saved.state_dict())
  for a in actions[2:]:
    saved.step(a)
    loaded.step(a)
    for key in ("obs", "final_obs", "reward", "xy_velocity", "com_xy", "final_com_xy", "done", "episode_step"):
      assert torch.equal(getattr(saved, key), getattr(loaded, key)), key


def test_warp_device_gives_an_indexless_cuda_device_the_current_index(monkeypatch):
  """`--device cuda` is torch.device("cuda"), index None: Warp's device_from_torch indexes its CUDA
  devices by it and raised a TypeError on every GPU run from 60a4564 to cb0eab6, which no CPU test
  reached. Every Warp device the package and its tools take from torch goes through warp_device."""
  from pathlib import Path

  import warp as wp

  from diayn_warp.sim.streams import warp_device

  assert warp_device("cpu") == wp.get_device("cpu") == warp_device(torch.device("cpu"))
  asked = []
  monkeypatch.setattr(wp, "device_from_torch", lambda device: asked.append(device) or device)
  monkeypatch.setattr(torch.cuda, "current_device", lambda: 1)
  assert [warp_device("cuda"), warp_device("cuda:0"), warp_device(torch.device("cuda"))] == asked
  assert asked == [torch.device("cuda", 1), torch.device("cuda", 0), torch.device("cuda", 1)]
  root = Path(__file__).resolve().parents[1]
  callers = sorted(
    str(f.relative_to(root))
    for folder in ("diayn_warp", "tools")
    for f in (root / folder).rglob("*.py")
    if "device_from_torch(" in f.read_text()
  )
  assert callers == ["diayn_warp/sim/streams.py"]


def test_a_captured_env_and_its_bare_physics_launch_on_the_envs_device(unscoped_warp_launches):
  """The env step's capture and bench-env's bare-physics capture issued MuJoCo-Warp's launches,
  which name no device, outside the env's device scope: on a machine with a GPU they went to
  cuda:0, so a `--device cpu` (or cuda:1) env lost its graph to a failed capture (20-70x slower
  steps) and bench-env failed. The CPU tests saw the same device either way."""
  from diayn_warp.sim.bench import bare_physics

  env = BatchedEnv(name="point_nav", num_worlds=2, device="cpu")
  assert env.captured
  env.step(torch.zeros(2, env.act_dim))
  env.reset(seed=1)
  bare_physics(env)()
  assert unscoped_warp_launches == []


def test_a_non_finite_or_huge_action_is_a_diverged_world_never_a_non_finite_reward():
  """A NaN, inf or 1e30 action gave a NaN or -inf reward (its ctrl cost) with no world flagged: the ctrl was
  clipped, so the state stayed finite, and every task reward built on it was poisoned. Such a world is now flagged,
  truncated, earns 0 and is reset; the other worlds step exactly as without it."""
  bad = BatchedEnv(name="point_nav", num_worlds=5, device="cpu", seed=3)
  good = BatchedEnv(name="point_nav", num_worlds=5, device="cpu", seed=3)
  actions = torch.full((5, 2), 0.5)
  good.step(actions)
  actions[0, 0], actions[1, 1], actions[2, 0], actions[3, 1] = float("nan"), float("inf"), 1e30, -1e12
  bad.step(actions)
  assert bad.unstable.tolist() == [True, True, True, True, False] and bad.truncated.tolist()[:4] == [True] * 4
  assert torch.isfinite(bad.reward).all() and bad.reward[:4].tolist() == [0.0] * 4
  assert all(torch.isfinite(term).all() for term in bad.reward_terms.values())
  assert bad.episode_step[:4].tolist() == [0] * 4 and torch.isfinite(bad.obs).all() and torch.isfinite(bad.qpos).all()
  assert torch.equal(bad.reward[4], good.reward[4]) and torch.equal(bad.obs[4], good.obs[4])
  assert torch.equal(bad.final_obs[:4], torch.zeros(4, 4))  # as a diverged world's terminal observation
  bad.step(torch.full((5, 2), 0.5))
  assert not bad.unstable.any()


def test_half_cheetahs_settotalmass_is_applied_without_mujocos_warning():
  """Gymnasium's half_cheetah.xml sets settotalmass="14", which MuJoCo deprecates with a warning at
  every compile: compile_model applies it to the compiled model instead, with the same masses."""
  import mujoco

  from diayn_warp.sim.assets import cheetah_hurdle_xml, compile_model, gymnasium_xml

  warned = []
  mujoco.set_mju_user_warning(warned.append)
  try:
    for xml in (gymnasium_xml("half_cheetah.xml"), cheetah_hurdle_xml()):
      assert 'settotalmass="14"' in xml
      ours = compile_model(xml)
      assert warned == []
      theirs = mujoco.MjModel.from_xml_string(xml)  # MuJoCo's compiler scaling, with its warning
      assert [w for w in warned if "settotalmass" in w] and warned.clear() is None
      assert ours.body_mass.sum() == pytest.approx(14.0)
      for name in (
        "body_mass",
        "body_inertia",
        "body_subtreemass",
        "dof_invweight0",
        "body_invweight0",
        "actuator_acc0",
      ):
        np.testing.assert_array_equal(getattr(ours, name), getattr(theirs, name), err_msg=name)
  finally:
    quiet.route_mujoco_warnings()  # the session's handler again (tests/conftest.py)


def test_the_library_is_quiet(tmp_path):
  """gym.make printed Warp's banner, its no-driver notice, ~50 'Module ... load' lines and MuJoCo's
  settotalmass warning (twice), and MuJoCo wrote MUJOCO_LOG.TXT into the working directory."""
  import os
  import pathlib
  import subprocess
  import sys

  script = (
    "import gymnasium as gym\n"
    "env = gym.make('diayn_warp.sim:diayn_warp/half_cheetah-v0')\n"
    "env.reset(seed=0)\n"
    "env.step(env.action_space.sample())\n"
  )
  root = str(pathlib.Path(__file__).resolve().parents[1])
  env = {key: value for key, value in os.environ.items() if key != "DIAYN_WARP_VERBOSE"}
  env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
  proc = subprocess.run(
    [sys.executable, "-c", script], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300
  )
  assert proc.returncode == 0, proc.stderr
  assert proc.stdout == "" and proc.stderr == ""
  assert list(tmp_path.iterdir()) == []  # no MUJOCO_LOG.TXT
