"""Training over two processes on the CPU with gloo (diayn_warp/train/distributed.py): the
processes stay alike and update as one process on both batches, learn point_nav as one process
does, stop together, resume exactly and end together when one fails."""

import json
import os
import pathlib
import socket
import subprocess
import sys
import time
import traceback

import pytest
import torch

from tests.run_configs import small_agent_batch, small_run_config

WORKTREE = pathlib.Path(__file__).resolve().parents[1]


def _free_port() -> int:
  with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    return s.getsockname()[1]


def _rank_main(rank: int, size: int, port: int, out: str, job, args) -> None:
  """A spawned rank: torchrun's environment, then job(rank, *args); its result (or its error) in out/rankR.pt."""
  os.environ.update(
    MASTER_ADDR="127.0.0.1",
    MASTER_PORT=str(port),
    RANK=str(rank),
    WORLD_SIZE=str(size),
    LOCAL_RANK=str(rank),
    LOCAL_WORLD_SIZE=str(size),
  )
  import faulthandler

  import warp as wp

  wp.config.quiet = True
  faulthandler.dump_traceback_later(
    float(os.environ.get("DIAYN_TEST_DUMP_AFTER", "1e6")), exit=True
  )  # a deadlock's stacks
  try:
    result = {"result": job(rank, *args)}
  except BaseException as exc:  # noqa: BLE001 - handed to the test, which asserts on it
    result = {"error": f"{type(exc).__name__}: {exc}", "traceback": traceback.format_exc()}
  torch.save(result, pathlib.Path(out) / f"rank{rank}.pt")


def _spawn(job, *args, tmp_path, size: int = 2, timeout: float = 120.0) -> list[dict]:
  """Run job(rank, *args) on `size` spawned processes joined by gloo; each rank's {"result"} or {"error"}."""
  ctx = torch.multiprocessing.get_context("spawn")
  out = tmp_path / f"ranks-{job.__name__}"
  out.mkdir()
  port = _free_port()
  procs = [ctx.Process(target=_rank_main, args=(rank, size, port, str(out), job, args)) for rank in range(size)]
  for proc in procs:
    proc.start()
  deadline = time.monotonic() + timeout
  for proc in procs:
    proc.join(max(0.0, deadline - time.monotonic()))
  hung = [rank for rank, proc in enumerate(procs) if proc.is_alive()]
  for proc in procs:
    if proc.is_alive():
      proc.kill()  # our own child, by its handle
  assert not hung, f"ranks {hung} still running after {timeout:.0f} s: a deadlock between the processes?"
  return [torch.load(out / f"rank{rank}.pt", weights_only=False) for rank in range(size)]


def _results(outcomes: list[dict]) -> list:
  for rank, outcome in enumerate(outcomes):
    assert "error" not in outcome, f"rank {rank}: {outcome['error']}\n{outcome['traceback']}"
  return [outcome["result"] for outcome in outcomes]


# ------------------------------------------------------------------------------ one update
def _agent(seed: int):
  """small_agent's networks with alpha tuned and the discriminator's input normalized: every
  network and statistic an update changes."""
  from diayn_warp.diayn import DIAYNAgent, DiscriminatorConfig, FeatureSpec, SACConfig

  disc = DiscriminatorConfig(hidden=(16,), normalize=True)
  torch.manual_seed(seed)
  return DIAYNAgent(
    4,
    2,
    3,
    FeatureSpec.resolve(disc, ["a", "b", "c", "d"]),
    [-1.0, -1.0],
    [1.0, 1.0],
    SACConfig(hidden=(16, 16), autotune_alpha=True),
    disc,
    "cpu",
  )


def _state(agent) -> dict[str, torch.Tensor]:
  """Weights, buffers and Adam's moments and step counts, by name."""
  state = {f"agent.{key}": value.clone() for key, value in agent.state_dict().items()}
  for name, opt in (
    ("actor", agent.actor_opt),
    ("critic", agent.critic_opt),
    ("disc", agent.disc_opt),
    ("alpha", agent.alpha_opt),
  ):
    state.update(
      {f"{name}.{key}": value for key, value in opt.state_dict()["state"][0].items()}
    )  # the first parameter's
    state[f"{name}.exp_avg"] = opt._exp_avg.clone()
  return state


def _one_update(rank: int) -> dict:
  from diayn_warp.train.distributed import join

  ranks = join()
  agent = _agent(seed=100 + rank)  # unlike weights: rank 0's must reach rank 1
  ranks.share_weights(agent)
  ranks.average_updates(agent)
  start = _state(agent)
  agent.update(small_agent_batch(seed=rank)[0])
  return {"start": start, "end": _state(agent)}


# ------------------------------------------------------------------------------ runs
RUN = {
  "skills": 4,
  "worlds": 4,
  "steps": 1_600,
  "log_interval": 800,
  "checkpoint_interval": 400,
  "learning_starts": 400,
  "batch_size": 32,
  "eval_steps": 20,
  "eval_episodes_per_skill": 1,
}


def _streams(runner) -> dict:
  """What a run's next steps depend on, of this rank: its weights, replay and RNG streams."""
  return {
    "agent": {key: value.clone() for key, value in runner.agent.state_dict().items()},
    "replay": runner.replay.rows[: runner.replay.size].clone(),
    "env_rng": runner.env.rng_state.clone(),
    "skills_rng": runner.skills.rng_state.clone(),
    "acting_rng": runner.acting.rng_state.clone(),
    "torch_rng": torch.get_rng_state(),
    "env_steps": runner.env_steps,
    "updates": runner.updates,
  }


def _runs(rank: int, out: str) -> dict:
  """A run to its end; the same run stopped by rank 1 alone at 1,200 env steps, then resumed."""
  from diayn_warp.train import Runner, TrainConfig
  from tests.run_configs import tiny_disc, tiny_sac

  kw = dict(RUN, sac=tiny_sac(), disc=tiny_disc())
  full = Runner(small_run_config(out, run_name="full", **kw))
  full_result = full.train()

  def rank_1_stops_at_1200(runner):
    if rank == 1 and runner.env_steps == 1_200:
      runner.request_stop()

  cut = Runner(small_run_config(out, run_name="cut", **kw), callback=rank_1_stops_at_1200)
  cut_result = cut.train()
  cut_streams = _streams(cut)
  resumed = Runner(TrainConfig(resume=str(cut_result.run_dir), progress=False))
  resumed_result = resumed.train()
  results = {"full": full_result, "cut": cut_result, "resumed": resumed_result}
  return {"results": results, "full": _streams(full), "cut": cut_streams, "resumed": _streams(resumed)}


def _failure(rank: int, out: str) -> dict:
  """A run whose rank 1 fails at 800 env steps, just after a checkpoint."""
  from diayn_warp.train import Runner
  from tests.run_configs import tiny_disc, tiny_sac

  def rank_1_fails_at_800(runner):
    if rank == 1 and runner.env_steps == 800:
      raise RuntimeError("rank 1 broke")

  Runner(
    small_run_config(out, run_name="fail", **RUN, sac=tiny_sac(), disc=tiny_disc()), callback=rank_1_fails_at_800
  ).train()


def _session(rank: int, out: str) -> dict:
  """The jobs of the tests below, in one pair of processes (each costs seconds to start): each
  job's {"result"} or {"error"}; the failure last, as it ends the pair."""
  done = {}
  for name, job, args in (("update", _one_update, ()), ("runs", _runs, (out,)), ("failure", _failure, (out,))):
    try:
      done[name] = {"result": job(rank, *args)}
    except Exception as exc:  # noqa: BLE001 - the tests assert on each job's error
      done[name] = {"error": f"{type(exc).__name__}: {exc}", "traceback": traceback.format_exc()}
      break  # the process ends, as a failed process of a run does: the other one's next collective fails
  return done


@pytest.fixture(scope="module")
def two_ranks(tmp_path_factory):
  out = tmp_path_factory.mktemp("two-ranks")
  ranks = _results(_spawn(_session, str(out / "runs"), tmp_path=out, timeout=300))
  return {"out": out / "runs", "ranks": ranks}


def test_one_update_on_two_ranks_is_one_process_update_on_both_batches(two_ranks):
  """The ranks start from rank 0's weights and after an update on their own 32 rows each hold,
  bit for bit, the same weights and Adam moments: those of one process's update on all 64 rows
  (the mean of two equal-sized batches' mean gradients is the mean gradient of both)."""
  ranks = _results([rank["update"] for rank in two_ranks["ranks"]])
  single = _agent(seed=100)
  assert all(
    torch.equal(single.state_dict()[key[len("agent.") :]], value)
    for key, value in ranks[1]["start"].items()
    if key.startswith("agent.")
  )
  halves = [small_agent_batch(seed=rank)[0] for rank in (0, 1)]
  single.update({key: torch.cat([half[key] for half in halves]) for key in halves[0]})
  expected = _state(single)
  worst = {}
  for key, value in ranks[0]["end"].items():
    assert torch.equal(value, ranks[1]["end"][key]), f"{key} differs between the ranks"
    worst[key] = float((value.float() - expected[key].float()).abs().max())
  assert max(worst.values()) < 1e-6, sorted(worst.items(), key=lambda kv: -kv[1])[:3]
  # The update moved every network, and the averaged moments are not one rank's alone.
  moved = [
    key
    for key in ("agent.actor.mean.weight", "agent.discriminator.feature_mean", "agent.log_alpha")
    if not torch.equal(ranks[0]["start"][key], ranks[0]["end"][key])
  ]
  assert len(moved) == 3, moved
  alone = _agent(seed=100)
  alone.update(halves[0])
  assert float((_state(alone)["critic.exp_avg"] - expected["critic.exp_avg"]).abs().max()) > 1e-4


def test_two_ranks_stop_together_and_resume_exactly(two_ranks):
  """Rank 1 alone asks to stop at 1,200 env steps (counted over both ranks' 4 worlds): both stop
  there and rank 0 writes one checkpoint with both ranks' worlds, streams and replay; resumed on
  two processes the run ends as the run that was never stopped, on each rank. Only rank 0 logs
  and writes; each rank's worlds draw their own streams; one process cannot resume it."""
  from diayn_warp.train import Runner, TrainConfig, checkpoint

  ranks = _results([rank["runs"] for rank in two_ranks["ranks"]])
  out = two_ranks["out"]
  cut = [rank["results"]["cut"] for rank in ranks]
  assert all(result.interrupted and result.checkpoint.name == "step_000000001200.pt" for result in cut)
  assert [result.main for result in cut] == [True, False] and cut[1].last_record == {}
  saved = checkpoint.load(out / "cut" / "checkpoints" / "step_000000001200.pt", "cpu", checkpoint.RESUME_KEYS)
  assert saved["world_size"] == 2 and len(saved["ranks"]) == 1 and set(checkpoint.RANK_KEYS) <= set(saved["ranks"][0])
  for rank, own in ((0, saved), (1, saved["ranks"][0])):  # each rank's own part, as it was at the cut
    streams = ranks[rank]["cut"]
    for key in ("env", "skills", "acting"):
      assert torch.equal(own[key]["rng_state"], streams[f"{key}_rng"]), (rank, key)
    obs = own["replay"]["obs"]
    assert own["replay"]["size"] == 600 and torch.equal(obs, streams["replay"][:, : obs.shape[1]]), rank
  for rank in ranks:
    full, resumed = rank["full"], rank["resumed"]
    assert resumed["env_steps"] == full["env_steps"] == 1_600 and resumed["updates"] == full["updates"] > 0
    for key in ("replay", "env_rng", "skills_rng", "acting_rng", "torch_rng"):
      assert torch.equal(resumed[key], full[key]), key
    assert all(torch.equal(resumed["agent"][key], value) for key, value in full["agent"].items())
  # The ranks' worlds are their own: no stream or transition of one is the other's.
  assert not set(ranks[0]["full"]["env_rng"].tolist()) & set(ranks[1]["full"]["env_rng"].tolist())
  assert not set(ranks[0]["full"]["skills_rng"].tolist()) & set(ranks[1]["full"]["skills_rng"].tolist())
  assert not torch.equal(ranks[0]["full"]["replay"], ranks[1]["full"]["replay"])
  # One log of the run, its env steps counted over both ranks; the resumed run's as the full one's.
  logs = {
    name: [json.loads(line) for line in (out / name / "metrics.jsonl").read_text().splitlines()]
    for name in ("full", "cut")
  }
  assert (
    [record["env_steps"] for record in logs["full"]] == [800, 1_600] == [record["env_steps"] for record in logs["cut"]]
  )
  for key, value in logs["full"][-1].items():
    if key.startswith(("eval/", "loss/", "train/")) or key in ("alpha", "updates"):
      assert logs["cut"][-1][key] == value, key
  message = (
    r"step_000000001600.pt was written by a run of 2 processes, and this one has 1: resume it with torchrun "
    r"and 2 processes in all$"
  )
  with pytest.raises(ValueError, match=message):
    Runner(TrainConfig(resume=str(out / "cut"), steps=2_000, progress=False))


def test_a_failing_rank_ends_the_run_and_leaves_its_last_checkpoint_whole(two_ranks):
  """Rank 1 fails just after the checkpoint at 800 env steps: rank 0 stops at its next step with
  one line that says so and names that checkpoint, written whole; no later one is begun."""
  from diayn_warp.train import checkpoint

  ranks = two_ranks["ranks"]
  assert ranks[1]["failure"]["error"] == "RuntimeError: rank 1 broke"
  error = ranks[0]["failure"]["error"]
  run = two_ranks["out"] / "fail"
  assert error.startswith("PeerFailed: lost touch with another process of the run (") and "\n" not in error
  assert error.endswith(
    f"the run stops; its last checkpoint, {run / 'checkpoints' / 'step_000000000800.pt'}, is whole: continue "
    f"with torchrun --nproc-per-node 2 -m diayn_warp.cli train --resume {run} once the cause is fixed"
  )
  assert sorted(path.name for path in (run / "checkpoints").iterdir()) == [
    "step_000000000400.pt",
    "step_000000000800.pt",
  ]
  saved = checkpoint.load(run / "checkpoints" / "step_000000000800.pt", "cpu", checkpoint.RESUME_KEYS)
  assert saved["env_steps"] == 800 and len(saved["ranks"]) == 1


def test_torchruns_environment_and_an_explicit_gpu_are_refused_with_one_line():
  from diayn_warp.train.distributed import Ranks, join

  assert (
    join({}) == Ranks() and join({"WORLD_SIZE": "1", "RANK": "0", "LOCAL_RANK": "0"}) == Ranks()
  )  # one process: no groups
  for environ, message in (
    ({"WORLD_SIZE": "2"}, "WORLD_SIZE=2 without RANK and LOCAL_RANK: launch each process with torchrun"),
    ({"WORLD_SIZE": "2", "RANK": "2", "LOCAL_RANK": "0"}, "RANK=2 is not below WORLD_SIZE=2"),
    ({"WORLD_SIZE": "two"}, "WORLD_SIZE='two': torchrun's WORLD_SIZE must be a whole number"),
  ):
    with pytest.raises(ValueError, match=f"^{message}"):
      join(environ)
  with pytest.raises(
    ValueError, match=r"^--device cuda:1: each of torchrun's processes uses the GPU of its LOCAL_RANK; pass "
  ):
    Ranks(rank=1, size=2, local_rank=1).check_device("cuda:1")
  Ranks(rank=1, size=2).check_device("cuda")
  Ranks().check_device("cuda:1")  # one process takes any GPU


def test_two_processes_under_torchrun_learn_point_nav_as_one_does(tmp_path):
  """`torchrun --nproc-per-node 2 -m diayn_warp.cli train`: two processes of 8 worlds and 128-row
  batches against one of 16 and 256 (the CPU defaults), 6,400 env steps. Measured normalized
  accuracy on seeds 0, 1, 2: 0.980, 0.972, 0.968 on two processes, 0.962, 0.976, 0.694 on one (at
  3,200 steps 0.34 to 0.42); the bar, at seed 0, is the one-process learning test's 0.9. Rank 0
  alone logs, prints the summary and exports; env steps and updates are counted as one process of
  16 worlds counts them."""
  command = [
    sys.executable,
    "-m",
    "torch.distributed.run",
    "--standalone",
    "--nproc-per-node",
    "2",
    "-m",
    "diayn_warp.cli",
    "train",
    "--device",
    "cpu",
    "--out",
    str(tmp_path),
    "--run-name",
    "pn",
    "--skills",
    "6",
    "--steps",
    "6400",
    "--log-interval",
    "3200",
    "--worlds",
    "8",
    "--batch-size",
    "128",
    "--no-progress",
    "--no-report",
  ]
  done = subprocess.run(
    command,
    check=False,
    cwd=WORKTREE,
    capture_output=True,
    text=True,
    timeout=300,
    env={**os.environ, "OMP_NUM_THREADS": "1"},
  )
  assert done.returncode == 0, done.stderr[-3000:]
  assert done.stdout.count("discriminator accuracy") == 1 and done.stdout.count("skill bundle: ") == 1, done.stdout
  records = [json.loads(line) for line in (tmp_path / "pn" / "metrics.jsonl").read_text().splitlines()]
  assert [(r["env_steps"], r["updates"]) for r in records] == [(3200, 152), (6400, 552)]  # as one process's
  assert records[-1]["eval/accuracy_normalized"] >= 0.9, records[-1]["eval/accuracy_normalized"]
  assert records[0]["eval/accuracy_normalized"] < records[-1]["eval/accuracy_normalized"]
  assert (tmp_path / "pn" / "library.skills" / "manifest.json").is_file()
  assert json.loads((tmp_path / "pn" / "config.json").read_text())["worlds"] == 8
