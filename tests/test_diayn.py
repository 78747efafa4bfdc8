"""DIAYN kernels, skills, replay and learning on Warp's CPU device."""

import json
import math
import re

import numpy as np
import pytest
import torch

from diayn_warp.diayn import SkillSampler, diayn_reward
from diayn_warp.sim import BatchedEnv
from diayn_warp.train import Runner, TrainConfig, checkpoint, train
from tests.run_configs import six_skills_config, small_run_config


def test_reward_kernel_equals_torch_log_softmax():
  """Within 1e-6 of a float64 log-softmax at moderate logits, and never further off than torch's
  float32 log_softmax (float32 exponentials, a float64 sum)."""
  gen = torch.Generator().manual_seed(0)
  for k, scale in ((2, 3), (6, 3), (50, 1), (50, 10), (200, 30)):
    logits = torch.randn(2048, k, generator=gen) * scale
    skill = torch.randint(0, k, (2048,), generator=gen)
    ours = diayn_reward(logits, skill, -math.log(k))
    ref = torch.log_softmax(logits.double(), -1).gather(1, skill[:, None]).squeeze(1) + math.log(k)
    torch_f32 = torch.log_softmax(logits, -1).gather(1, skill[:, None]).squeeze(1) + math.log(k)
    error = (ours.double() - ref).abs().max().item()
    assert error <= (torch_f32.double() - ref).abs().max().item()
    if scale == 1:
      assert error <= 1e-6
  # Extreme logits stay finite and exact (the kernel subtracts the row maximum, wherever it lies: the last
  # column too, where exp(2000) would overflow to inf).
  big = torch.tensor([[1000.0, -1000.0, 0.0], [-1000.0, 0.0, 1000.0], [0.0, -1000.0, 1000.0]])
  reward = diayn_reward(big, torch.tensor([1, 2, 0]), -math.log(3))
  assert reward.tolist() == pytest.approx([-2000 + math.log(3), math.log(3), -1000 + math.log(3)], abs=1e-3)


def test_discriminator_features_cut_the_declared_inputs():
  from diayn_warp.diayn import DiscriminatorConfig
  from diayn_warp.diayn.features import FeatureSpec

  names = ["x_vel", "y_vel", "z", "angle"]
  obs = torch.arange(8.0).reshape(2, 4)
  com_xy = torch.tensor([[10.0, 11.0], [12.0, 13.0]])
  picked = FeatureSpec.resolve(DiscriminatorConfig(input="indices", indices=(3, 0)), names)
  assert picked.names == ("angle", "x_vel")
  assert picked.extract(obs, com_xy).tolist() == [[3.0, 0.0], [7.0, 4.0]]
  assert picked.extract(obs + 1, com_xy).tolist() == [[4.0, 1.0], [8.0, 5.0]]  # cached index tensor reused
  assert FeatureSpec.resolve(DiscriminatorConfig(input="xy"), names).extract(obs, com_xy) is com_xy
  assert FeatureSpec.resolve(DiscriminatorConfig(), names).extract(obs, com_xy) is obs
  # what a bundle's manifest states of them
  assert FeatureSpec.resolve(DiscriminatorConfig(input="xy"), names).to_json() == {
    "kind": "xy",
    "dim": 2,
    "indices": [],
    "names": ["com_x", "com_y"],
  }
  assert FeatureSpec.resolve(DiscriminatorConfig(), names).to_json() == {
    "kind": "obs",
    "dim": 4,
    "indices": [0, 1, 2, 3],
    "names": names,
  }
  for indices in ((4,), (0, -1)):  # one past the last, and negative (torch would read it from the end)
    message = f"--disc.indices must lie in [0, 4) for this env (got {indices})"
    with pytest.raises(ValueError, match=f"^{re.escape(message)}$"):
      FeatureSpec.resolve(DiscriminatorConfig(input="indices", indices=indices), names)


def _draws(seed, rounds=40, k=8):
  env = BatchedEnv(name="point_nav", num_worlds=64, device="cpu")
  sampler = SkillSampler(env, k, seed)
  draws = [sampler.skill.clone()]
  for _ in range(rounds - 1):
    sampler.resample(everywhere=True)
    draws.append(sampler.skill.clone())
  return torch.stack(draws), sampler, env


def test_skill_resampling_is_uniform_and_follows_the_seed():
  draws, sampler, env = _draws(seed=3)
  k = 8
  counts = torch.bincount(draws.flatten().long(), minlength=k).double()
  expected = draws.numel() / k
  chi2 = float(((counts - expected) ** 2 / expected).sum())
  assert chi2 < 24.3, f"chi-square {chi2:.1f} over 7 dof (p = 0.001 at 24.3)"
  again, _, _ = _draws(seed=3)
  other, _, _ = _draws(seed=4)
  assert torch.equal(draws, again) and not torch.equal(draws, other)
  # The policy input is concat(obs, one_hot(z)) for every world.
  one_hot = torch.nn.functional.one_hot(sampler.skill.long(), k).float()
  assert torch.equal(sampler.policy_obs, torch.cat([env.obs, one_hot], dim=1))


def test_the_skills_of_envs_with_first_worlds_are_those_of_one_larger_env():
  """Each process of a distributed run draws the skills of its own worlds of one large env."""
  whole = SkillSampler(BatchedEnv(name="point_nav", num_worlds=8, device="cpu"), 5, seed=2)
  parts = [
    SkillSampler(BatchedEnv(name="point_nav", num_worlds=4, device="cpu", first_world=f), 5, seed=2) for f in (0, 4)
  ]
  for sampler in (whole, *parts):
    sampler.resample(everywhere=True)
  assert torch.equal(torch.cat([part.skill for part in parts]), whole.skill)
  assert torch.equal(torch.cat([part.rng_state for part in parts]), whole.rng_state)


def test_only_finished_worlds_get_new_skills():
  env = BatchedEnv(name="point_nav", num_worlds=32, device="cpu", max_episode_steps=3)
  sampler = SkillSampler(env, 50, seed=0)
  env.step(torch.zeros(32, 2))
  env.reset(mask=torch.arange(32) < 16)  # the first half restarts its episodes now
  before = sampler.skill.clone()
  for _ in range(2):
    env.step(torch.zeros(32, 2))
    done = env.done.clone()
    sampler.resample()
  # the second half finished on its third step: its skills were redrawn, the first half's were not
  assert bool(done[16:].all()) and not bool(done[:16].any())
  assert torch.equal(sampler.skill[:16], before[:16])
  assert not torch.equal(sampler.skill[16:], before[16:])


def test_a_new_sampler_draws_every_worlds_first_skill_and_its_inputs_match_the_torch_ones():
  """Each world gets its first skill when the sampler is built (not skill 0 everywhere until an episode
  ends); the Warp-written policy input equals policy_input(), the one the update builds for replayed rows,
  also after set_skills. One skill is refused (nothing to discriminate)."""
  from diayn_warp.diayn import policy_input

  env = BatchedEnv(name="point_nav", num_worlds=64, device="cpu")
  sampler = SkillSampler(env, 8, seed=1)
  assert torch.unique(sampler.skill).numel() == 8  # 64 draws of 8 skills: every one comes up
  assert torch.equal(sampler.policy_obs, policy_input(env.obs, sampler.skill, 8))
  fixed = torch.arange(64) % 8
  sampler.set_skills(fixed)
  assert torch.equal(sampler.skill.long(), fixed)
  assert torch.equal(sampler.policy_obs, policy_input(env.obs, fixed, 8))
  assert torch.equal(sampler.policy_obs[:3, -8:], torch.eye(8)[:3])
  with pytest.raises(ValueError, match=r"^skills must be >= 2 \(got 1\)$"):
    SkillSampler(env, 1, seed=0)


def test_skill_streams_are_not_the_envs_reset_noise_streams():
  """The runner seeds the env and the skill sampler with one seed: the skills must come from other streams
  than the reset noise, or each world's skill draws would be the very numbers its start state was made of."""
  import warp as wp

  from diayn_warp.diayn import kernels as diayn_kernels
  from diayn_warp.sim import kernels as sim_kernels

  wp.init()
  n, seed = 256, 7
  noise, skills = (wp.zeros(n, dtype=wp.uint32, device="cpu") for _ in range(2))
  every = wp.full(n, True, dtype=wp.bool, device="cpu")
  wp.launch(
    sim_kernels.init_rng, n, inputs=[seed, 0, every], outputs=[noise], device="cpu"
  )  # as reset(seed) seeds them
  wp.launch(diayn_kernels.init_world_rng, n, inputs=[seed, diayn_kernels.SKILL_STREAM], outputs=[skills], device="cpu")
  noise, skills = noise.numpy(), skills.numpy()
  assert len(set(noise.tolist())) == len(set(skills.tolist())) == n  # one stream per world in each
  assert not set(noise.tolist()) & set(skills.tolist())


def test_point_nav_six_skills_become_distinguishable(six_skills):
  _, result, _ = six_skills
  rec = result.last_record
  assert rec["eval/accuracy_normalized"] >= 0.9, rec["eval/accuracy_normalized"]
  assert rec["eval/mi_bound_fraction"] > 0.5  # early states near the common start blur every skill
  ends = np.array(rec["eval/per_skill_end_xy"])
  gaps = np.linalg.norm(ends[:, None] - ends[None], axis=-1)[np.triu_indices(6, 1)]
  assert gaps.min() > 0.5, f"skills should end apart: closest pair {gaps.min():.2f} m"
  assert rec["eval/coverage_cells"] >= 12
  records = [json.loads(line) for line in (result.run_dir / "metrics.jsonl").read_text().splitlines()]
  assert [r["env_steps"] for r in records] == [3_200, 6_400, 9_600]
  assert records[0]["eval/accuracy_normalized"] < rec["eval/accuracy_normalized"]
  assert (result.run_dir / "config.json").exists() and list((result.run_dir / "tensorboard").iterdir())


def test_point_nav_skills_spread_where_untrained_ones_stay_put(six_skills):
  """The movement metrics tell learnt skills from the untrained agent's. Measured at seeds 0-3:
  untrained, 0 of 6 moving (ends 0.24-0.93 m from the start, the rule 2 m), 4 cells visited and a
  mean x-velocity span under 0.09 m/s; trained, 5-6 moving, their ends in 4-6 compass octants,
  27-34 cells and a span of 0.62-0.81 m/s."""
  from diayn_warp.sim import get_spec
  from diayn_warp.train.evaluate import octant

  untrained, result, _ = six_skills
  trained = result.last_record
  span = lambda r: r["eval/x_velocity_max"] - r["eval/x_velocity_min"]  # noqa: E731
  assert untrained["eval/moving_skills"] <= 1 and trained["eval/moving_skills"] >= 4, (untrained, trained)
  assert untrained["eval/coverage_cells"] <= 8 and trained["eval/coverage_cells"] >= 18
  assert span(untrained) <= 0.2 and span(trained) >= 0.4, (span(untrained), span(trained))
  # the moving skills head different ways (the starts lie within 0.1 m of the origin)
  ends, distance = torch.tensor(trained["eval/per_skill_end_xy"]), torch.tensor(trained["eval/per_skill_end_distance"])
  assert torch.unique(octant(ends[distance >= get_spec("point_nav").moving.threshold])).numel() >= 3


def test_disc_noise_spreads_point_nav_skills_farther(six_skills, tmp_path):
  """--disc.noise 0.3 (m, on the x-y the discriminator sees) against the same run without it:
  skills too close to tell apart through the noise are pushed apart. Measured at 9,600 env steps,
  seeds 0-2: mean end distance 4.56-5.06 m against 3.58-4.19, 37-45 cells visited against 27-34,
  6 of 6 moving against 5, normalized accuracy 0.94-0.98 against 0.97-1.00."""
  from diayn_warp.diayn import DiscriminatorConfig

  _, clean, _ = six_skills
  noisy = train(six_skills_config(tmp_path, "pn-noise", disc=DiscriminatorConfig(noise=0.3)))
  a, b = clean.last_record, noisy.last_record
  mean_end = lambda r: float(np.mean(r["eval/per_skill_end_distance"]))  # noqa: E731
  assert mean_end(b) >= mean_end(a) + 0.4, (mean_end(a), mean_end(b))
  assert b["eval/coverage_cells"] >= a["eval/coverage_cells"] + 4, (a["eval/coverage_cells"], b["eval/coverage_cells"])
  assert b["eval/moving_skills"] >= a["eval/moving_skills"] and b["eval/accuracy_normalized"] >= 0.85


def test_half_cheetah_fifty_skills_smoke(tmp_path):
  result = train(
    small_run_config(
      tmp_path,
      env="half_cheetah",
      run_name="cheetah",
      skills=50,
      worlds=4,
      steps=320,
      learning_starts=160,
      batch_size=64,
      log_interval=320,
      eval_steps=10,
      eval_episodes_per_skill=1,
    )
  )
  rec = result.last_record
  for key, value in rec.items():
    if isinstance(value, float):
      assert math.isfinite(value), key
  assert rec["updates"] > 0 and result.checkpoint.exists()
  state = checkpoint.load(result.checkpoint, "cpu")
  assert state["env_steps"] == 320 and state["replay"]["size"] == 320
  assert all(torch.isfinite(v).all() for v in state["agent"].values() if v.is_floating_point())


def test_replay_ring_counters_live_on_the_device():
  from diayn_warp.diayn.replay import ReplayBuffer

  def rows(start):
    return dict(
      obs=torch.full((4, 2), float(start)) + torch.arange(4.0)[:, None],
      next_obs=torch.zeros(4, 2),
      feat=torch.zeros(4, 2),
      next_feat=torch.zeros(4, 2),
      action=torch.zeros(4, 1),
      skill=torch.arange(4),
      terminated=torch.zeros(4),
      truncated=torch.zeros(4),
      valid=torch.ones(4),
    )

  replay = ReplayBuffer(10, obs_dim=2, feat_dim=2, act_dim=1, device="cpu")
  for start in (0, 4, 8):  # three batches of 4 rows: the third wraps around
    replay.write(**rows(start))
    replay.count(4)
  assert (replay.size, replay.ptr) == (10, 2) == (int(replay._size), int(replay._ptr))
  assert replay.storage["obs"][:, 0].tolist() == [10, 11, 2, 3, 4, 5, 6, 7, 8, 9]  # rows 8..11 wrapped to 8, 9, 0, 1
  torch.manual_seed(0)
  drawn = replay.sample(4000)["obs"][:, 0]
  assert set(drawn.long().tolist()) == set(range(2, 12))  # every stored row, nothing else
  counts = torch.bincount(drawn.long() - 2, minlength=10).float()
  assert counts.min() > 300 and counts.max() < 500  # uniform: 400 expected per row

  half = ReplayBuffer(10, obs_dim=2, feat_dim=2, act_dim=1, device="cpu")
  half.load_state_dict(
    {k: v[:3] for k, v in replay.state_dict().items() if k not in ("ptr", "size")} | {"ptr": 3, "size": 3}
  )
  assert int(half._size) == 3 and set(half.sample(500)["obs"][:, 0].tolist()) == {10.0, 11.0, 2.0}  # the first 3 rows
  # Saving takes no second copy of a full buffer, and a part-filled one's saved rows are its filled
  # rows only (a view would save the whole storage): one block of 3 rows its columns view.
  full, part = replay.state_dict(), half.state_dict()
  assert all(full[k].data_ptr() == v.data_ptr() for k, v in replay.storage.items())
  assert (
    all(part[k].shape[0] == 3 for k in half.storage) and part["obs"].untyped_storage().nbytes() == half.rows[:3].nbytes
  )
  assert torch.equal(part["obs"], half.storage["obs"][:3]) and torch.equal(part["skill"], half.skills[:3])
  again = ReplayBuffer(10, obs_dim=2, feat_dim=2, act_dim=1, device="cpu")
  again.load_state_dict(full)
  assert all(torch.equal(again.storage[k], v) for k, v in replay.storage.items()) and (again.size, again.ptr) == (10, 2)
  # A loaded buffer writes on where the saved one left off, on the device as on the host.
  half.add(**rows(20))
  assert half.storage["obs"][:7, 0].tolist() == [10, 11, 2, 20, 21, 22, 23] and int(half._ptr) == half.ptr == 7
  again.add(**rows(20))
  assert again.storage["obs"][:, 0].tolist() == [10, 11, 20, 21, 22, 23, 6, 7, 8, 9] and int(again._ptr) == 6
  # No capacity, or a batch larger than the ring (its rows would overwrite each other), is refused.
  with pytest.raises(ValueError, match=r"^replay capacity must be >= 1 \(got 0\)$"):
    ReplayBuffer(0, obs_dim=2, feat_dim=2, act_dim=1, device="cpu")
  small = ReplayBuffer(3, obs_dim=2, feat_dim=2, act_dim=1, device="cpu")
  with pytest.raises(ValueError, match=r"^a batch of 4 rows does not fit a replay buffer of 3$"):
    small.add(**rows(0))
  assert (small.size, small.ptr, int(small._size)) == (0, 0, 0)


def test_replay_writes_each_column_where_it_lies():
  """The collection passes the env's own arrays: bool flags, features that are a strided view of
  the observations, int32 skills and a reward. They land in the ring's rows as the layout says
  (flags as 0 / 1, a nonzero float flag as 1), the batch wrapping around the ring's end."""
  from diayn_warp.diayn.replay import ReplayBuffer

  replay = ReplayBuffer(5, obs_dim=3, feat_dim=2, act_dim=1, device="cpu", store_reward=True)
  replay.add(
    **{
      key: torch.zeros(3, *shape)
      for key, shape in dict(
        obs=(3,),
        next_obs=(3,),
        feat=(2,),
        next_feat=(2,),
        action=(1,),
        terminated=(),
        truncated=(),
        valid=(),
        reward=(),
        skill=(),
      ).items()
    }
  )
  obs = torch.arange(12.0).reshape(4, 3)
  next_obs = 100 + obs
  replay.add(
    obs=obs,
    next_obs=next_obs,
    feat=obs[:, 1:],
    next_feat=next_obs[:, 1:],
    action=-obs[:, :1],
    terminated=torch.tensor([True, False, False, True]),
    truncated=torch.tensor([False, True, False, False]),
    valid=torch.tensor([1.0, 1.0, 0.0, 0.25]),
    reward=torch.tensor([0.5, 1.5, 2.5, 3.5]),
    skill=torch.tensor([3, 1, 4, 1], dtype=torch.int32),
  )
  expected = torch.tensor(
    [
      [*obs[i], *next_obs[i], *obs[i, 1:], *next_obs[i, 1:], -obs[i, 0], t, u, v, r]
      for i, (t, u, v, r) in enumerate([(1, 0, 1, 0.5), (0, 1, 1, 1.5), (0, 0, 0, 2.5), (1, 0, 1, 3.5)])
    ]
  )
  assert torch.equal(replay.rows[[3, 4, 0, 1]], expected)  # after 3 zero rows: transitions 0..3 at rows 3, 4, 0, 1
  assert replay.skills.tolist() == [4, 1, 0, 3, 1] and replay.storage["reward"].tolist() == [2.5, 3.5, 0, 0.5, 1.5]
  assert replay.rows[2].abs().sum() == 0 and (replay.ptr, replay.size, int(replay._ptr)) == (2, 5, 2)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_replay_takes_a_cuda_device_without_an_index():
  """`--device cuda` reaches the buffer as torch.device("cuda"), whose index is None: Warp's
  device_from_torch indexes its CUDA devices by it (a TypeError from 60a4564 until 2026-12-20)."""
  from diayn_warp.diayn.replay import ReplayBuffer

  replay = ReplayBuffer(8, obs_dim=2, feat_dim=2, act_dim=1, device="cuda")
  rows = dict(
    obs=torch.arange(8.0)[:, None].repeat(1, 2),
    next_obs=torch.zeros(8, 2),
    feat=torch.zeros(8, 2),
    next_feat=torch.zeros(8, 2),
    action=torch.zeros(8, 1),
    skill=torch.arange(8),
    terminated=torch.zeros(8),
    truncated=torch.zeros(8),
    valid=torch.ones(8),
  )
  replay.add(**{key: column.cuda() for key, column in rows.items()})
  assert set(replay.sample(256)["obs"][:, 0].tolist()) == set(map(float, range(8)))


def test_replay_draws_reach_every_row_of_a_buffer_past_two_to_the_24():
  """Rows were floor(u * size) with a float32 u, which takes only 2**24 values: past 16.8 M rows most
  were never drawn, and at 1 M each was drawn 16 or 17 times in 2**24 (6% apart). Now a row is an
  integer draw in [0, 2**62) mod size, here fed by hand to the kernel."""
  import warp as wp

  from diayn_warp.diayn import kernels
  from diayn_warp.diayn.replay import DRAW_LIMIT

  size = 3 * 2**24 + 7  # the size the kernel reduces by; the rows stored are a few stand-ins
  wp.init()
  draws = torch.tensor([DRAW_LIMIT - 1, size - 1, size, 2**24 + 5, 12_345_678_901_234, 7], dtype=torch.int64)
  expected = draws % size
  assert expected.max() > 2**25  # rows float32 draws could never reach
  stand_in = torch.arange(len(draws), dtype=torch.float32)[:, None]  # row i of the batch reads stored row i...
  rows_in = torch.zeros(int(expected.max()) + 1, 1)  # ...sparse storage: only the rows drawn are read
  rows_in[expected, 0] = stand_in[:, 0] + 100
  out = torch.empty(len(draws), 1)
  skills_out = torch.empty(len(draws), dtype=torch.int64)
  wp.launch(
    kernels.gather_replay_rows,
    out.shape,
    inputs=[
      wp.from_torch(draws, dtype=wp.int64),
      wp.from_torch(torch.tensor([size]), dtype=wp.int64),
      wp.from_torch(rows_in),
      wp.from_torch(torch.zeros(len(rows_in), dtype=torch.int64), dtype=wp.int64),
    ],
    outputs=[wp.from_torch(out), wp.from_torch(skills_out, dtype=wp.int64)],
    device="cpu",
  )
  assert out[:, 0].tolist() == (stand_in[:, 0] + 100).tolist()  # batch row i read stored row draws[i] % size


@pytest.mark.parametrize("disc_input", ["obs", "xy", "indices"])
def test_replay_stores_the_features_before_and_after_the_step(tmp_path, disc_input):
  """feat is cut from the observation before the step (never a view of a buffer the step
  overwrites), next_feat from the final observation of the step."""
  from diayn_warp.diayn import DiscriminatorConfig

  disc = DiscriminatorConfig(input=disc_input, indices=(3, 0) if disc_input == "indices" else ())
  runner = Runner(
    TrainConfig(
      env="point_nav",
      worlds=4,
      steps=40,
      device="cpu",
      out=str(tmp_path),
      run_name="r",
      progress=False,
      export=False,
      disc=disc,
    )
  )
  env, store = runner.env, runner.replay.storage
  for step in range(6):
    obs_before, com_before = env.obs.clone(), env.com_xy.clone()
    runner.collect()
    rows = slice(4 * step, 4 * step + 4)
    assert torch.equal(store["feat"][rows], runner.features.extract(obs_before, com_before))
    assert torch.equal(store["next_feat"][rows], runner.features.extract(env.final_obs, env.final_com_xy))
    assert not torch.equal(store["feat"][rows], store["next_feat"][rows])  # the point moved


@pytest.mark.parametrize("on", ["next_state", "state"])
def test_collection_at_an_episode_end_stores_the_terminal_state_and_redraws_the_skill(tmp_path, on):
  """Episodes of 3 steps in 32 worlds, 50 skills: every row of an episode carries the skill drawn at
  its start; the step that ends it stores the terminal state (not the reset one), truncated and not
  terminated (a time limit bootstraps), and its world then gets a new skill in its policy input.
  A reward stored at collection is log q(z|x) - log p(z) of the x the discriminator trains on."""
  from diayn_warp.diayn import DiscriminatorConfig

  disc = DiscriminatorConfig(input="xy", hidden=(16, 16), on=on, reward_at_collection=True)
  runner = Runner(
    TrainConfig(
      env="point_nav",
      worlds=32,
      skills=50,
      steps=96,
      max_episode_steps=3,
      device="cpu",
      out=str(tmp_path),
      run_name="r",
      progress=False,
      export=False,
      disc=disc,
    )
  )
  env, store, skills = runner.env, runner.replay.storage, runner.skills
  first = skills.skill.clone()
  for step in range(3):
    runner.collect()
    rows = slice(32 * step, 32 * step + 32)
    assert torch.equal(store["skill"][rows], first.long()), f"step {step}: a skill changed inside its episode"
    assert bool(env.done.all()) == (step == 2)
  assert store["truncated"][rows].tolist() == [1.0] * 32 and store["terminated"][rows].tolist() == [0.0] * 32
  assert (env.final_obs - env.obs).abs().max() > 0.05  # the terminal and the reset states differ
  assert torch.equal(store["next_obs"][rows], env.final_obs)
  assert torch.equal(store["next_feat"][rows], env.final_com_xy)
  assert (skills.skill != first).float().mean() > 0.8  # 50 skills: about 98% of redraws differ
  one_hot = torch.nn.functional.one_hot(skills.skill.long(), 50).float()
  assert torch.equal(skills.policy_obs, torch.cat([env.obs, one_hot], dim=1))
  scored, other = ("next_feat", "feat") if on == "next_state" else ("feat", "next_feat")
  z = store["skill"][:96]
  expected = runner.agent.reward(store[scored][:96], z)
  assert torch.allclose(store["reward"][:96], expected, atol=1e-6)
  assert (store["reward"][:96] - runner.agent.reward(store[other][:96], z)).abs().max() > 1e-4  # tells them apart


def test_replay_samples_keep_each_rows_skill_with_its_columns():
  """The skill of a sampled row is the one stored with that row's observation (they live in two tensors)."""
  from diayn_warp.diayn.replay import ReplayBuffer

  replay = ReplayBuffer(8, obs_dim=1, feat_dim=1, act_dim=1, device="cpu")
  skill_of = torch.tensor([3, 1, 4, 0, 5, 2, 6])
  n = len(skill_of)
  replay.add(
    obs=torch.arange(n, dtype=torch.float32)[:, None],
    next_obs=torch.zeros(n, 1),
    feat=torch.zeros(n, 1),
    next_feat=torch.zeros(n, 1),
    action=torch.zeros(n, 1),
    skill=skill_of,
    terminated=torch.zeros(n),
    truncated=torch.zeros(n),
    valid=torch.ones(n),
  )
  torch.manual_seed(0)
  batch = replay.sample(700)
  assert set(batch["obs"][:, 0].long().tolist()) == set(range(n))
  assert torch.equal(batch["skill"], skill_of[batch["obs"][:, 0].long()])
