"""The training loop on Warp's CPU device: resume, signals, time limits, bad configs, graphs, metrics."""

import dataclasses
import json
import re

import numpy as np
import pytest
import torch

from diayn_warp.diayn import SACConfig
from diayn_warp.train import Runner, TrainConfig, checkpoint, train
from diayn_warp.train.run_start import check_unchanged_while_building
from tests.run_configs import small_run_config, tiny_disc, tiny_sac


def _four_worlds(tmp_path):
  """Run "r": 4 point_nav worlds, 40 env steps, updates from the 8th transition, batch 8, no export."""
  return small_run_config(tmp_path, worlds=4, steps=40, run_name="r", learning_starts=8, batch_size=8, export=False)


def test_the_resume_help_names_every_flag_a_resume_takes():
  import inspect

  from diayn_warp.checks import flag

  help_text = re.search(r'resume: str \| None = None\n  """(.*?)"""', inspect.getsource(TrainConfig), re.S).group(1)
  named = set(re.findall(r"--[a-z0-9-]+", help_text))
  assert {flag(name) for name in TrainConfig.RESUME_SETTINGS} == named


def test_resume_continues_exactly(tmp_path):
  kw = dict(
    skills=4,
    steps=2_400,
    log_interval=800,
    learning_starts=400,
    batch_size=64,
    eval_steps=30,
    eval_episodes_per_skill=1,
    sac=tiny_sac(),
    disc=tiny_disc(),
  )
  full = train(small_run_config(tmp_path, run_name="full", **kw))

  def stop_at_1200(runner):
    if runner.env_steps == 1_200:
      runner.request_stop()

  cut = Runner(small_run_config(tmp_path, run_name="cut", **kw), callback=stop_at_1200).train()
  assert cut.interrupted and cut.checkpoint.name == "step_000000001200.pt"
  # As a crash leaves it: a record logged after the last checkpoint, then a line cut short.
  with (cut.run_dir / "metrics.jsonl").open("a") as f:
    f.write('{"env_steps": 1600, "stale": true}\n{"env_steps": 2400, "eval/acc')
  unfinished = cut.run_dir / "checkpoints" / ".step_000000001600.pt.k3x9_q2a.tmp.pt"  # a save killed half-way
  unfinished.write_bytes(b"\0" * 4096)
  with pytest.raises(ValueError, match=r"^--steps 1000 is fewer than the 1,200 env steps .*cut has run: pass more"):
    train(TrainConfig(resume=str(cut.run_dir), steps=1_000, progress=False))
  with pytest.raises(ValueError, match=r"^--resume '': pass the directory of the run to continue"):
    train(TrainConfig(resume="", progress=False))
  saved = checkpoint.load(cut.checkpoint, "cpu", ("elapsed_s",))["elapsed_s"]  # before a later save replaces it
  resumed = train(TrainConfig(resume=str(cut.run_dir), progress=False))
  assert not resumed.interrupted and not unfinished.exists()
  a = [json.loads(x) for x in (full.run_dir / "metrics.jsonl").read_text().splitlines()]
  b = [json.loads(x) for x in (resumed.run_dir / "metrics.jsonl").read_text().splitlines()]
  assert [r["env_steps"] for r in b] == [800, 1_600, 2_400] and not any("stale" in r for r in b)
  # The clocks go on from the checkpoint's: time_s and wall_s restarted at 0 in the resumed invocation.
  assert (
    b[0]["time_s"] < saved["loop"] < b[1]["time_s"] < b[2]["time_s"] and b[0]["wall_s"] < saved["wall"] < b[1]["wall_s"]
  )
  for ra, rb in zip(a[1:], b[1:]):  # the records after the interruption
    for key in ra:
      if key.startswith(("eval/", "loss/", "train/")) or key in ("alpha", "updates"):
        assert ra[key] == rb[key], key


def test_a_signal_or_the_time_limit_stops_at_a_checkpoint(tmp_path):
  import signal

  kw = dict(
    skills=4,
    steps=2_400,
    log_interval=800,
    learning_starts=400,
    batch_size=64,
    eval_steps=30,
    eval_episodes_per_skill=1,
    sac=tiny_sac(),
    disc=tiny_disc(),
  )

  def at_1200(action):
    return lambda runner: action(runner) if runner.env_steps == 1_200 else None

  # A real SIGTERM (what schedulers send) and SIGINT (Ctrl-C), each twice at once as GNU timeout
  # sends them (to the command, then to its group): the step finishes, then a checkpoint.
  def twice(sig):
    return lambda runner: (signal.raise_signal(sig), signal.raise_signal(sig))

  # The handlers in place before (SIG_IGN for SIGINT where a shell started the suite in the background).
  before = {sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGINT)}
  for sig in (signal.SIGTERM, signal.SIGINT):
    cut = Runner(small_run_config(tmp_path, run_name=f"sig{sig}", **kw), callback=at_1200(twice(sig))).train()
    assert cut.interrupted and cut.checkpoint.name == "step_000000001200.pt", sig
    assert signal.getsignal(sig) is before[sig]  # handlers put back
  # The time limit: the run's clock is moved past it at 1,200 env steps; it stops there, not interrupted.
  timed = Runner(
    small_run_config(tmp_path, run_name="timed", time_limit=600.0, **kw),
    callback=at_1200(lambda r: setattr(r, "_created", r._created - 601)),
  ).train()
  assert not timed.interrupted and timed.checkpoint.name == "step_000000001200.pt"
  assert timed.last_record["env_steps"] == 1_200  # evaluated where it stopped, not at the last interval (800)
  # A resume takes its limit from its own command: one already spent takes no step, none runs on.
  spent = train(TrainConfig(resume=str(timed.run_dir), time_limit=1e-9, progress=False))
  assert spent.checkpoint.name == "step_000000001200.pt" and not spent.interrupted
  # A --steps of its own moves the run's end, earlier or later.
  shorter = train(TrainConfig(resume=str(timed.run_dir), steps=1_600, progress=False))
  assert shorter.checkpoint.name == "step_000000001600.pt"
  resumed = train(TrainConfig(resume=str(timed.run_dir), steps=2_400, progress=False))
  assert [json.loads(x)["env_steps"] for x in (resumed.run_dir / "metrics.jsonl").read_text().splitlines()] == [
    800,
    1_200,
    1_600,
    2_400,
  ]
  # A damaged latest checkpoint: the error names the one a resume can fall back to.
  latest = resumed.run_dir / "checkpoints" / "step_000000002400.pt"
  latest.write_bytes(latest.read_bytes()[:100])
  with pytest.raises(
    ValueError,
    match=r"step_000000002400.pt \(.*\); move it out of .*checkpoints to resume from "
    r"step_000000001600.pt, the one before it$",
  ):
    train(TrainConfig(resume=str(timed.run_dir), progress=False))
  with pytest.raises(ValueError, match="--time-limit must be a positive"):
    small_run_config(tmp_path, run_name="bad", time_limit=0.0).resolved()


def test_resume_without_replay_refills_before_updating(tmp_path):
  kw = dict(
    skills=4,
    steps=800,
    log_interval=400,
    learning_starts=200,
    batch_size=64,
    eval_steps=10,
    eval_episodes_per_skill=1,
    save_buffer=False,
    sac=tiny_sac(),
    disc=tiny_disc(),
  )
  first = train(small_run_config(tmp_path, run_name="nobuf", **kw))
  state = checkpoint.load(first.checkpoint, "cpu")
  assert "replay" not in state
  resume = dict(resume=str(first.run_dir), steps=1_600, progress=False)
  if not torch.cuda.is_available():  # a run moved from a GPU machine: its saved device is gone, --device picks another
    saved = json.loads((first.run_dir / "config.json").read_text())
    (first.run_dir / "config.json").write_text(json.dumps({**saved, "device": "cuda"}))
    with pytest.raises(
      ValueError,
      match=r"nobuf was trained on cuda, which this machine cannot run \(--device cuda: CUDA is "
      r"not available on this machine; pass --device cpu\); pass --device to continue it",
    ):
      Runner(TrainConfig(**resume))
    resume["device"] = "cpu"
  # The saved run's science stays: a flag that would change it is refused; one that repeats it is fine.
  with pytest.raises(
    ValueError,
    match=r"--resume continues .*nobuf as it was configured: drop --worlds, --no-tf32, --sac.lr "
    r"\(a resume takes only --steps, --time-limit, --device, ",
  ):
    Runner(TrainConfig(**resume, worlds=3, skills=4, tf32=False, sac=dataclasses.replace(tiny_sac(), lr=0.5)))
  runner = Runner(TrainConfig(**resume))
  assert runner.cfg.device == "cpu"
  assert runner.replay.size == 0 and runner.updates_from == 800 + 200
  updates_before = runner.updates
  while runner.env_steps < 992:
    runner.collect()
    runner.update()
  assert runner.updates == updates_before  # still refilling
  refilling = runner._log(0.0, 0.0)  # an interval without updates has no loss means (they read 0.0)
  assert not any(key.startswith(("loss/", "train/")) for key in refilling) and refilling["updates"] == updates_before
  runner.collect()
  runner.update()
  assert runner.updates == updates_before + runner.cfg.updates_per_iteration


@pytest.mark.parametrize(
  "args, message",
  [
    (["--env", "cheeta"], "unknown env 'cheeta'"),
    (["--skills", "1"], "--skills must be >= 2"),
    (["--worlds", "0"], "--worlds must be >= 1"),
    (["--sac.lr", "-1"], "--sac.lr must be a finite number > 0 (got -1.0)"),
    (["--sac.lr", "nan"], "--sac.lr must be a finite number > 0 (got nan)"),
    (["--sac.alpha", "inf"], "--sac.alpha must be a finite number > 0 (got inf)"),
    (["--disc.lr", "nan"], "--disc.lr must be a finite number > 0 (got nan)"),
    (["--sac.log-std-min", "nan"], "--sac.log-std-min must be a finite number (got nan)"),
    (["--sac.autotune-alpha", "--sac.target-entropy", "nan"], "--sac.target-entropy must be a finite number (got nan)"),
    (["--sac.hidden", "0"], "--sac.hidden needs one or more positive widths (got (0,))"),
    (["--disc.input", "indices"], "needs --disc.indices"),
    (["--resume", "/nonexistent/run"], "config.json not found"),
    (["--time-limit", "0"], "--time-limit must be a positive"),
    (["--max-episode-steps", "0"], "--max-episode-steps must be >= 1 (got 0)"),  # not "the default"
    (["--max-episode-steps", "-1"], "--max-episode-steps must be >= 1 (got -1)"),
    (["--log-interval", "0"], "--log-interval must be >= 1 (got 0)"),
    (["--max-episode-steps", "9999999999999"], "--max-episode-steps must be <= 2147483647 (got 9999999999999)"),
    (["--seed", "-1"], "--seed must be >= 0 (got -1)"),
    (["--seed", "4294967296"], "--seed must be <= 4294967295 (got 4294967296)"),
    (["--sac.gamma", "1"], "--sac.gamma must be in [0, 1) (got 1.0)"),
    (["--sac.tau", "0"], "--sac.tau must be in (0, 1] (got 0.0)"),
    (["--eval-steps", "0"], "--eval-steps must be >= 1 (got 0)"),
    (["--buffer-size", "100000000000"], "(its replay buffer 8,568.2 GiB): lower --buffer-size"),
    (["--eval-episodes-per-skill", "100000000"], "(its evaluation worlds "),
    (
      ["--skills", "20000", "--eval-episodes-per-skill", "50"],
      "(its evaluation worlds ",
    ),  # 10**6 inputs of 20,000 floats
    (["--worlds", "300000000", "--buffer-size", "300000000"], "(its training worlds "),  # checked before they are built
    (["--sac.hidden", "1000000000"], "(its networks and optimizer state 905.2 GiB): lower --skills, --sac.hidden or"),
    (["--seed", "99999999999999999999999"], "--seed must be <= 4294967295 (got 99999999999999999999999)"),
    (["--eval-steps", "0"], "--eval-steps must be >= 1 (got 0)"),
    (["--run-name", "../escape"], "--run-name '../escape': a run name is one folder name under --out"),
    (["--run-name", ""], "--run-name '': a run name is one folder name"),
    (["--device", "tpu"], "--device 'tpu': use 'cpu', 'cuda' or 'cuda:N'"),
    (["--device", "cuda:99"], "--device cuda:99: "),
    (["--disc.input", "indices", "--disc.indices", "999"], "999"),  # found once the env is built
    (["--disc.indices", "1", "2"], "--disc.indices is read with --disc.input indices only (got --disc.input obs)"),
    (
      ["--batch-size", "512", "--buffer-size", "100"],
      "--batch-size (512) must not exceed --buffer-size (100): no update",
    ),
    (["--resume", ""], "--resume '': pass the directory of the run to continue"),
    (
      ["--sac.target-entropy", "-2"],
      "--sac.target-entropy is what --sac.autotune-alpha tunes alpha towards: pass both",
    ),
    (["--bf16"], "--bf16 is bfloat16 autocast on CUDA and does nothing on cpu: drop it, or use --device cuda"),
    (["--cublaslt"], "--cublaslt chooses the CUDA matrix-product library: use it with --device cuda, or drop it"),
    (["--sac.gamma", "1"], "--sac.gamma must be in [0, 1) (got 1.0)"),  # no discount: Q grows without bound
    (
      ["--sac.log-std-min", "2", "--sac.log-std-max", "2"],
      "--sac.log-std-min (2.0) must be below --sac.log-std-max (2.0)",
    ),
    (["--updates-per-iteration", "-1"], "--updates-per-iteration must be >= 0 (got -1)"),
    (["--keep-checkpoints", "0"], "--keep-checkpoints must be >= 1 (got 0)"),
    (["--eval-episodes-per-skill", "0"], "--eval-episodes-per-skill must be >= 1 (got 0)"),
    (
      ["--worlds", "32", "--buffer-size", "16", "--batch-size", "8"],
      "--buffer-size (16) must hold one step of every world (32)",
    ),
    (["--compile-autotune"], "--compile-autotune tunes the compiled update: pass --compile-update too"),
    (["--run-name", ".."], "--run-name '..': a run name is one folder name under --out"),
    (["--run-name", "a\\b"], "--run-name 'a\\\\b': a run name is one folder name under --out (no '/' or '\\', not"),
  ],
)
def test_bad_train_config_is_one_line_exit_2(args, message, capsys, tmp_path):
  from diayn_warp.cli import main

  assert main(["train", "--device", "cpu", "--out", str(tmp_path), *args]) == 2
  err = capsys.readouterr().err.strip()
  assert message in err and len(err.splitlines()) == 1 and "Traceback" not in err
  assert not list(tmp_path.iterdir()), "a refused run left its directory behind"
  assert not (tmp_path.parent / "escape").exists()


def test_unusable_run_files_and_folders_are_one_line_exit_2(capsys, tmp_path):
  from diayn_warp.cli import main

  (tmp_path / "afile.txt").write_text("")
  bad_json, not_ours, unstarted = tmp_path / "bad_json", tmp_path / "not_ours", tmp_path / "unstarted"
  newer, listed = tmp_path / "newer", tmp_path / "listed"
  saved = json.dumps(TrainConfig(device="cpu", out=str(tmp_path), run_name="unstarted").resolved().to_json())
  from_newer = json.loads(saved)
  from_newer["sac"]["zeta"] = 1
  for folder, text in (
    (bad_json, "{bad"),
    (not_ours, '{"env": "point_nav"}'),
    (unstarted, saved),
    (newer, json.dumps(from_newer)),
    (listed, "[1, 2]"),
  ):
    folder.mkdir()
    (folder / "config.json").write_text(text)
  cases = {
    ("--out", str(tmp_path / "afile.txt")): f"--out {tmp_path / 'afile.txt'}: is a file; pass a folder",
    ("--out", str(tmp_path), "--run-name", "afile.txt"): (
      f"--run-name afile.txt: {tmp_path / 'afile.txt'} is a file; choose another run name"
    ),
    ("--resume", str(bad_json)): f"{bad_json / 'config.json'}: not valid JSON",
    ("--resume", str(not_ours)): f"{not_ours / 'config.json'}: not a diayn-warp train config (no field 'sac')",
    (
      "--resume",
      str(newer),
    ): (
      f"{newer / 'config.json'}: not a diayn-warp train config (unknown field sac.zeta: saved by "
      "another diayn-warp version?)"
    ),
    (
      "--resume",
      str(listed),
    ): f"{listed / 'config.json'}: not a diayn-warp train config (it is a JSON list, not an object)",
    ("--resume", str(unstarted)): f"no checkpoint in {unstarted / 'checkpoints'}; nothing to resume",
  }
  for args, message in cases.items():
    assert main(["train", "--device", "cpu", "--steps", "100", *args]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1 and "Traceback" not in err, err
  assert (
    sorted(p.name for p in unstarted.iterdir()) == ["config.json"] and (unstarted / "config.json").read_text() == saved
  )
  assert not list(tmp_path.glob("point_nav-*"))


def test_a_repeated_signal_is_one_request_and_a_later_one_aborts():
  import signal

  from diayn_warp.interrupt import StopOnSignal, Terminated

  clock = [100.0]
  before = signal.getsignal(signal.SIGINT)  # SIG_IGN where a shell started the suite in the background
  with StopOnSignal(clock=lambda: clock[0]) as stop:
    signal.raise_signal(signal.SIGINT)
    clock[0] += 0.001
    signal.raise_signal(signal.SIGINT)  # GNU timeout's second copy
    assert stop.requested
    clock[0] += 1.5
    with pytest.raises(KeyboardInterrupt):
      signal.raise_signal(signal.SIGINT)  # the user's second Ctrl-C
    with pytest.raises(RuntimeError, match="already active"):
      stop.__enter__()
  assert signal.getsignal(signal.SIGINT) is before
  with StopOnSignal(clock=lambda: clock[0]):
    signal.raise_signal(signal.SIGTERM)
    clock[0] += 1.5
    with pytest.raises(Terminated):  # a scheduler's second SIGTERM: exits 143, not 130
      signal.raise_signal(signal.SIGTERM)


def test_a_time_limit_spent_before_the_first_evaluation_exits_cleanly(capsys, tmp_path):
  from diayn_warp.cli import main

  assert (
    main(
      ["train", "--device", "cpu", "--out", str(tmp_path), "--run-name", "t", "--time-limit", "1e-9", "--no-progress"]
    )
    == 0
  )
  out = capsys.readouterr().out
  assert "time limit of 1e-09 s reached at 0 env steps" in out and "--resume" in out
  assert (tmp_path / "t" / "checkpoints" / "step_000000000000.pt").exists()
  assert not (tmp_path / "t" / "library.skills").exists()  # nothing trained, nothing exported


@pytest.mark.parametrize("store_reward", [False, True])
def test_a_runs_planned_replay_and_networks_are_the_bytes_it_allocates(store_reward):
  from diayn_warp.diayn import DiscriminatorConfig, SACConfig
  from diayn_warp.diayn.agent import DIAYNAgent
  from diayn_warp.diayn.features import FeatureSpec
  from diayn_warp.diayn.replay import ReplayBuffer
  from diayn_warp.train.memory import _mlp_parameters, check_fits

  replay = ReplayBuffer(1000, obs_dim=5, feat_dim=3, act_dim=2, device="cpu", store_reward=store_reward)
  assert (
    1000 * ReplayBuffer.bytes_per_row(5, 3, 2, store_reward) == replay.nbytes == 1000 * (4 * (21 + store_reward) + 8)
  )
  sac, disc = SACConfig(hidden=(32, 16)), DiscriminatorConfig(hidden=(8,))
  agent = DIAYNAgent(
    5, 2, 7, FeatureSpec("obs", 5, tuple(range(5)), tuple("abcde")), -np.ones(2), np.ones(2), sac, disc, "cpu"
  )
  trained = sum(p.numel() for net in (agent.actor, agent.critic, agent.discriminator) for p in net.parameters())
  counted = _mlp_parameters(12, 32, 16, 4) + 2 * _mlp_parameters(14, 32, 16, 1) + _mlp_parameters(5, 8, 7)
  assert counted == trained
  parts = {"a": (600, "--a"), "b": (500, "--b")}
  check_fits(parts, "cpu", 1100)
  check_fits(parts, "cpu", None)  # free memory unknown: no check
  with pytest.raises(
    ValueError, match=r"^this run needs about 0.0 GiB on cpu, more than the 0.0 GiB free \(its a 0.0 GiB\): lower --a$"
  ):
    check_fits(parts, "cpu", 1099)


def test_cuda_graph_steps_refuse_the_cpu_and_the_cpu_runs_eagerly(tmp_path):
  from diayn_warp.train.graphs import CapturedStep

  with pytest.raises(ValueError, match="CUDA graphs need a CUDA device"):
    CapturedStep(lambda: None, torch.device("cpu"), "collection")
  runner = Runner(_four_worlds(tmp_path))
  for _ in range(4):
    runner.collect()
    runner.update()
  # Updates start once 8 transitions are in: iterations 2-4, two updates each (the CPU preset).
  assert runner.graph_status == {"env": "graph", "collection": "eager", "update": "eager"} and runner.updates == 6
  assert runner.replay.size == 16 == int(runner.replay._size)


def test_a_run_another_runner_is_writing_is_refused(tmp_path):
  """Two trains into one run directory both went ahead and interleaved metrics and checkpoints."""
  import os

  from diayn_warp.train.run_lock import RunInUse

  cfg = _four_worlds(tmp_path)
  first = Runner(cfg)
  with pytest.raises(
    RunInUse,
    match=r"r is being written by diayn-warp train \(pid \d+\); wait for it to finish, or pass "
    r"another --run-name$",
  ):
    Runner(cfg)
  holder = (tmp_path / "r" / ".train.lock").read_text()
  assert holder == f"diayn-warp train (pid {os.getpid()})"  # the refused run left it whole
  first.save()
  with pytest.raises(
    RunInUse, match=r"r is being written by diayn-warp train \(pid \d+\); wait for it to finish, then resume it$"
  ):
    Runner(TrainConfig(resume=str(tmp_path / "r"), progress=False))

  def abort(runner):  # a second Ctrl-C, caught (a notebook): the run is let go all the same
    raise KeyboardInterrupt

  first.callback = abort
  with pytest.raises(KeyboardInterrupt):
    first.train()
  first = Runner(TrainConfig(resume=str(tmp_path / "r"), progress=False))
  first.train()  # its end lets go of the run
  resumed = Runner(TrainConfig(resume=str(tmp_path / "r"), steps=80, progress=False))
  # A run that got a checkpoint while another process was building its env is not trained over.
  resumed.collect()
  resumed.save()
  with pytest.raises(RunInUse, match=r"moved on to step_\d+\.pt while this resume was starting; resume it again$"):
    check_unchanged_while_building(tmp_path / "r", checkpoint.checkpoints(tmp_path / "r")[0])
  with pytest.raises(RunInUse, match=r"got a checkpoint from another process while this run was starting"):
    check_unchanged_while_building(tmp_path / "r", None)


def test_the_run_lock_is_checked_before_anything_is_built(trained, tmp_path, monkeypatch):
  """A second --resume of a run in progress was refused only after its env was built (19 s)."""
  import shutil

  from diayn_warp.train import runner as runner_module
  from diayn_warp.train.run_lock import RunInUse, RunLock

  run = tmp_path / "busy"
  shutil.copytree(trained[0].run_dir, run, ignore=shutil.ignore_patterns("library.skills"))

  def no_building(*args, **kwargs):
    raise AssertionError("built an env for a run that is in use")

  monkeypatch.setattr(runner_module, "BatchedEnv", no_building)
  with RunLock(run):
    with pytest.raises(RunInUse) as refused:
      Runner(TrainConfig(resume=str(run), progress=False))
  assert "--run-name" not in str(refused.value)
  # A new run refused while building leaves no folder behind (the lock's is removed again).
  monkeypatch.undo()  # building again
  monkeypatch.setattr(runner_module, "check_fits", lambda *a: (_ for _ in ()).throw(ValueError("too big")))
  with pytest.raises(ValueError, match="too big"):
    Runner(TrainConfig(env="point_nav", device="cpu", out=str(tmp_path / "new" / "runs"), run_name="r", progress=False))
  assert not (tmp_path / "new").exists()


@pytest.mark.parametrize("options", [False, True])
def test_compiled_stages_train_exactly_like_the_eager_ones(tmp_path, options):
  """agent.compiled_stages() (what --compile-update swaps in) traces each stage as one graph
  (fullgraph) and, run through AOTAutograd without a code generator, reproduces the eager update
  (with --sac.critic-layer-norm and --sac.normalize-obs too)."""
  from diayn_warp.diayn import DIAYNAgent, DiscriminatorConfig, FeatureSpec, SACConfig

  disc = DiscriminatorConfig(hidden=(32, 32))
  features = FeatureSpec.resolve(disc, ["x", "y", "vx", "vy"])

  def agent():
    torch.manual_seed(0)
    return DIAYNAgent(
      4,
      2,
      4,
      features,
      [-1.0, -1.0],
      [1.0, 1.0],
      SACConfig(hidden=(32, 32), autotune_alpha=True, critic_layer_norm=options, normalize_obs=options),
      disc,
      "cpu",
    )

  g = torch.Generator().manual_seed(1)
  batch = dict(
    obs=torch.randn(64, 4, generator=g),
    next_obs=torch.randn(64, 4, generator=g),
    action=torch.rand(64, 2, generator=g) * 2 - 1,
    skill=torch.randint(0, 4, (64,), generator=g),
    terminated=(torch.rand(64, generator=g) < 0.2).float(),
    valid=torch.ones(64),
  )
  batch["feat"], batch["next_feat"] = batch["obs"], batch["next_obs"]
  eager, compiled = agent(), agent()
  for a in (eager, compiled):  # statistics away from (0, 1), as collection leaves them (no-op when off)
    a.actor.observe(batch["obs"] * 3 + 1)
  start = [p.clone() for p in eager.parameters()]
  compiled.stages = compiled.compiled_stages(backend="aot_eager")
  for i in range(3):
    torch.manual_seed(10 + i)
    m_eager = eager.update(batch)
    torch.manual_seed(10 + i)
    m_compiled = compiled.update(batch)
  assert all(fn.__class__.__name__ != "method" for fn in compiled.stages.values())
  assert (
    max((a - b).abs().max().item() for a, b in zip(eager.parameters(), start)) > 5e-4
  )  # 3 Adam steps of lr 3e-4 moved them
  for a, b in zip(eager.state_dict().values(), compiled.state_dict().values()):
    assert torch.allclose(a, b, atol=1e-6, rtol=0)
  for key in m_eager:
    assert abs(float(m_eager[key]) - float(m_compiled[key])) <= 1e-6, key
  if options:
    return  # the Runner's compiled path below is the same with these options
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
      compile_update=True,
    )
  )
  assert all(fn.__class__.__name__ != "method" for fn in runner.agent.stages.values())  # --compile-update wires them in


def test_metric_sums_add_every_update_and_restart_at_each_log(tmp_path):
  runner = Runner(
    small_run_config(
      tmp_path, worlds=4, skills=3, learning_starts=0, batch_size=32, sac=tiny_sac(), disc=tiny_disc(), export=False
    )
  )
  update, seen = runner.agent.update, []

  def recorded(batch, sums=None):
    metrics = update(batch, sums=sums)
    seen.append({key: float(value) for key, value in metrics.items()})
    return metrics

  runner.agent.update = recorded
  while runner.replay.size < 32:
    runner.collect()
  for _ in range(3):
    runner.update()
  assert len(seen) == 3 * runner.cfg.updates_per_iteration == runner.sum_count
  assert list(runner.sums) == list(runner.agent.METRICS)  # the agent adds into them from the second update on
  for key, value in runner.sums.items():
    assert abs(float(value) - sum(s[key] for s in seen)) <= 1e-5 * max(1.0, abs(float(value))), key
  record = runner._log(0.0, 0.0)
  assert abs(record["loss/critic"] - sum(s["loss/critic"] for s in seen) / len(seen)) <= 1e-5 * max(
    1.0, record["loss/critic"]
  )
  assert all(float(v) == 0.0 for v in runner.sums.values()) and runner.sum_count == 0


def test_the_no_update_warning_counts_whole_steps_of_every_world(tmp_path, caplog):
  """16 worlds: --steps 2000 runs 2,000 env steps, 2004 runs 2,016; updates start at --learning-starts."""
  import logging

  kw = dict(skills=2, worlds=16, sac=tiny_sac(), disc=tiny_disc())
  for name, steps, starts, warned in (
    ("a", 2_000, 2_000, False),
    ("b", 2_000, 2_001, True),
    ("c", 2_004, 2_016, False),
  ):
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="diayn_warp.train.runner"):
      Runner(small_run_config(tmp_path, run_name=name, steps=steps, learning_starts=starts, **kw))
    assert any("no gradient update will run" in r.getMessage() for r in caplog.records) == warned, name
  caplog.clear()
  with caplog.at_level(logging.WARNING, logger="diayn_warp.train.runner"):
    Runner(small_run_config(tmp_path, run_name="d", steps=2_004, learning_starts=2_017, **kw))
  assert [r.getMessage() for r in caplog.records] == [
    "--learning-starts 2017 > the run's 2016 env steps (--steps 2004, rounded up to whole steps of 16 worlds): "
    "no gradient update will run, and the skills stay untrained"
  ]


def test_a_config_built_in_python_is_held_to_the_command_lines_types_and_choices(tmp_path):
  from diayn_warp.diayn import DiscriminatorConfig

  for disc, message in (
    (DiscriminatorConfig(input="bogus"), "--disc.input must be one of obs, xy, indices (got 'bogus')"),
    (DiscriminatorConfig(on="bogus"), "--disc.on must be one of next_state, state (got 'bogus')"),
  ):
    with pytest.raises(ValueError, match=f"^{re.escape(message)}$"):
      small_run_config(tmp_path, disc=disc).resolved()
  with pytest.raises(ValueError, match=r"^--sac.update-order must be one of simultaneous, sequential \(got 'bogus'\)$"):
    small_run_config(tmp_path, sac=SACConfig(update_order="bogus")).resolved()
  for changes, message in (
    (dict(seed=1.5), "--seed must be an integer (got float 1.5)"),
    (dict(steps="x"), "--steps must be an integer (got str 'x')"),
    (dict(worlds=True), "--worlds must be an integer (got bool True)"),
  ):
    with pytest.raises(TypeError, match=f"^{re.escape(message)}$"):
      small_run_config(tmp_path, **changes).resolved()
  assert not list(tmp_path.iterdir())


def test_the_defaults_are_the_papers_and_fill_in_for_the_env_and_the_run(tmp_path):
  """DIAYN's appendix: SAC of 2 x 300 units, lr 3e-4, discount 0.99, Polyak 0.01, alpha 0.1, the
  discriminator on s', 50 skills; point_nav's small run; the intervals from --steps and --worlds."""
  sac, disc = SACConfig(), TrainConfig().disc
  assert (sac.hidden, sac.lr, sac.gamma, sac.tau, sac.alpha) == ((300, 300), 3e-4, 0.99, 0.01, 0.1)
  assert (disc.input, disc.on, disc.hidden, disc.lr) == ("obs", "next_state", (300, 300), 3e-4)
  cheetah = small_run_config(tmp_path, env="half_cheetah").resolved()
  assert (cheetah.skills, cheetah.steps, cheetah.log_interval, cheetah.eval_steps) == (50, 50_000_000, 5_000_000, 1000)
  short = small_run_config(tmp_path, env="half_cheetah", steps=100).resolved()
  assert (short.log_interval, short.checkpoint_interval) == (16, 16)  # a log interval of at least one step of 16 worlds
  point = small_run_config(tmp_path, log_interval=1_000, max_episode_steps=30).resolved()
  assert (point.skills, point.steps, point.checkpoint_interval, point.eval_steps) == (6, 20_000, 1_000, 30)


def test_a_config_at_the_ends_of_its_ranges_is_accepted(tmp_path):
  """No updates (collection only), updates from the first step, a batch as large as the buffer,
  gamma 0 and a Polyak rate of 1 (hard target copies)."""
  cfg = small_run_config(
    tmp_path,
    updates_per_iteration=0,
    learning_starts=0,
    batch_size=16,
    buffer_size=16,
    sac=SACConfig(gamma=0.0, tau=1.0),
  ).resolved()
  assert (cfg.updates_per_iteration, cfg.learning_starts, cfg.batch_size, cfg.sac.tau) == (0, 0, 16, 1.0)
  with pytest.raises(ValueError, match=r"^--sac.tau must be in \(0, 1\] \(got 0.0\)$"):
    small_run_config(tmp_path, sac=SACConfig(tau=0.0)).resolved()
  assert not list(tmp_path.iterdir())


def test_the_largest_seed_runs_its_evaluation_on_a_wrapped_seed(tmp_path):
  runner = Runner(small_run_config(tmp_path, seed=2**32 - 1, steps=64, skills=2, sac=tiny_sac(), disc=tiny_disc()))
  assert runner.evaluator.seed == 7918  # 2**32 - 1 + 7919, within the env's 32-bit seeds


def test_a_saved_config_without_a_newer_field_resumes_with_a_warning_naming_it(trained, tmp_path, caplog):
  import logging
  import shutil

  run = tmp_path / "old"
  shutil.copytree(trained[0].run_dir, run, ignore=shutil.ignore_patterns("library.skills"))
  saved = json.loads((run / "config.json").read_text())
  del saved["cublaslt"], saved["sac"]["update_order"]  # as a version before these fields saved it
  (run / "config.json").write_text(json.dumps(saved))
  config, filled = TrainConfig.load(run)
  assert config.sac.update_order == SACConfig().update_order and config.skills == saved["skills"]
  assert filled == ["cublaslt = False", f"sac.update_order = {SACConfig().update_order!r}"]
  assert TrainConfig.load(trained[0].run_dir)[1] == []
  # A refused resume gets its error alone; one that goes on warns once.
  with pytest.raises(ValueError, match="^--resume continues"), caplog.at_level(logging.WARNING):
    Runner(TrainConfig(resume=str(run), seed=3, progress=False))
  assert caplog.records == []
  with caplog.at_level(logging.WARNING):
    Runner(TrainConfig(resume=str(run), progress=False))
  assert [r.getMessage() for r in caplog.records] == [
    f"{run / 'config.json'} lacks cublaslt = False, sac.update_order = {SACConfig().update_order!r} (saved by an "
    "older diayn-warp): the run continues with this version's defaults"
  ]


@pytest.mark.parametrize("reward_at_collection", [False, True])
def test_a_diverged_world_in_a_prior_run_leaves_every_network_finite(tmp_path, reward_at_collection):
  from diayn_warp.diayn import DiscriminatorConfig

  runner = Runner(
    small_run_config(
      tmp_path,
      run_name=f"nan{reward_at_collection}",
      skills=4,
      batch_size=64,
      learning_starts=256,
      buffer_size=2048,
      sac=tiny_sac(),
      disc=DiscriminatorConfig(input="xy", hidden=(32, 32), reward_at_collection=reward_at_collection),
    )
  )
  while runner.updates < 20:
    runner.collect()
    runner.update()
  runner.env.qpos[3, 0] = float("nan")  # one world diverges; its row is stored with valid = 0
  runner.collect()
  assert bool(runner.env.unstable[3])
  for _ in range(20):
    runner.update()
  for name in ("actor", "critic", "discriminator"):
    assert all(torch.isfinite(p).all() for p in getattr(runner.agent, name).parameters()), name


def test_the_summary_states_wall_time_with_the_build_and_the_training_loop_apart(trained):
  from diayn_warp.sim import get_spec
  from diayn_warp.train.logger import summary

  record = trained[0].last_record
  assert record["wall_s"] > record["time_s"] > 0  # the build (kernels, graphs) is in wall_s only
  line = summary(record, trained[0].run_dir, get_spec("point_nav").moving).splitlines()[1]
  assert line.endswith(f"wall {record['wall_s']:.0f} s (training loop {record['time_s']:.0f} s)")


def test_the_summary_states_what_moved(trained):
  """The movement line and the end-distance column, by the env's rule; a record logged before the
  evaluation measured movement (a resumed older run's last) gets neither."""
  from diayn_warp.sim.types import MovingMeasure, MovingRule
  from diayn_warp.train.logger import summary

  record = {
    **trained[0].last_record,
    "eval/moving_skills": 3,
    "eval/x_velocity_min": -1.234,
    "eval/x_velocity_max": 6.5,
    "eval/far_skills": 2,
    "eval/far_skill_octants": 1,
    "eval/per_skill_end_distance": [0.5, 2.25, 5.0, 7.125],
  }
  lines = summary(record, trained[0].run_dir, MovingRule(MovingMeasure.X_VELOCITY, 1.0)).splitlines()
  assert lines[6] == (
    "moving skills 3 of 4 (|mean x-velocity| >= 1 m/s)   mean x-velocity -1.23 .. 6.50 m/s   "
    "2 ending >= 5 m away, in 1 of 8 octants"
  )
  assert lines[8].endswith("end distance") and [line[-12:].strip() for line in lines[9:13]] == [
    "0.50",
    "2.25",
    "5.00",
    "7.12",
  ]
  older = {k: v for k, v in record.items() if k not in ("eval/moving_skills", "eval/per_skill_end_distance")}
  lines = summary(older, trained[0].run_dir, MovingRule(MovingMeasure.X_VELOCITY, 1.0)).splitlines()
  assert not any("moving" in line or "end distance" in line for line in lines)


def test_resume_continues_the_skill_and_action_streams(tmp_path):
  """Episodes of 10 steps: by the cut every world has drawn 7 new skills, and the checkpoint's draw
  stream must go on from there (the 100-step episodes of the exact-resume test end after its cut)."""
  kw = dict(
    skills=4,
    steps=1_600,
    log_interval=800,
    learning_starts=400,
    batch_size=64,
    eval_steps=10,
    eval_episodes_per_skill=1,
    max_episode_steps=10,
    sac=tiny_sac(),
    disc=tiny_disc(),
  )
  full = Runner(small_run_config(tmp_path, run_name="full", **kw))
  full.train()

  def stop_at_1200(runner):
    if runner.env_steps == 1_200:
      runner.request_stop()

  cut = Runner(small_run_config(tmp_path, run_name="cut", **kw), callback=stop_at_1200)
  cut.train()
  fresh = Runner(small_run_config(tmp_path, run_name="fresh", **kw))
  resumed = Runner(TrainConfig(resume=str(cut.run_dir), progress=False))
  for stream in ("skills", "acting"):  # the skills' draws and the action noise's
    assert torch.equal(getattr(resumed, stream).rng_state, getattr(cut, stream).rng_state)
    assert not torch.equal(getattr(resumed, stream).rng_state, getattr(fresh, stream).rng_state)
  resumed.train()
  assert resumed.env_steps == full.env_steps == 1_600
  assert torch.equal(resumed.skills.skill, full.skills.skill)
  assert torch.equal(resumed.skills.rng_state, full.skills.rng_state)
  assert torch.equal(resumed.acting.rng_state, full.acting.rng_state)


def test_a_runs_planned_bytes_by_part(monkeypatch):
  """planned_bytes against hand counts: a world's Warp arrays (1000 bytes, stubbed) and its policy
  input, the model (50,000 bytes) once per env, the replay rows, five float32 copies of every
  network's weights plus the target critics, and the evaluation worlds with their x-y traces."""
  from types import SimpleNamespace

  from diayn_warp.diayn import DiscriminatorConfig, SACConfig
  from diayn_warp.diayn.agent import DIAYNAgent
  from diayn_warp.diayn.features import FeatureSpec
  from diayn_warp.train import memory

  monkeypatch.setattr(memory, "world_bytes", lambda env: 1000.0)
  monkeypatch.setattr(memory, "array_bytes", lambda model: 50_000)
  cfg = TrainConfig(
    env="point_nav",
    skills=7,
    worlds=10,
    buffer_size=1000,
    eval_episodes_per_skill=2,
    eval_steps=20,
    sac=SACConfig(hidden=(32, 16)),
    disc=DiscriminatorConfig(hidden=(8,)),
  )
  probe = SimpleNamespace(obs_dim=5, act_dim=2, model=None)  # world_bytes and array_bytes stubbed
  parts = memory.planned_bytes(cfg, probe, feat_dim=3)
  per_world = 1000 + 4 * (5 + 7)
  assert parts["training worlds"] == (10 * per_world + 50_000, "--worlds")
  assert parts["replay buffer"] == (1000 * (4 * 21 + 8), "--buffer-size")
  assert parts["evaluation worlds"][0] == 7 * 2 * (per_world + 8 * 20) + 50_000 == 66_912
  features = FeatureSpec("obs", 3, (0, 1, 2), tuple("abc"))
  agent = DIAYNAgent(5, 2, 7, features, -np.ones(2), np.ones(2), cfg.sac, cfg.disc, "cpu")
  trained = sum(p.numel() for net in (agent.actor, agent.critic, agent.discriminator) for p in net.parameters())
  critics = sum(p.numel() for p in agent.critic.parameters())
  assert parts["networks and optimizer state"][0] == 4 * (5 * trained + critics) == 71_340
  cfg.disc.reward_at_collection = True  # a reward column more per row
  assert memory.planned_bytes(cfg, probe, 3)["replay buffer"][0] == 1000 * (4 * 22 + 8)


def test_the_cpus_free_memory_is_meminfos_available_bytes(monkeypatch):
  import io

  from diayn_warp.train import memory

  meminfo = "MemTotal:       1000 kB\nMemFree:          10 kB\nMemAvailable:     37 kB\nBuffers:           5 kB\n"
  monkeypatch.setattr(memory, "open", lambda path: io.StringIO(meminfo), raising=False)
  assert memory.free_bytes("cpu") == 37 * 1024

  def unreadable(path):
    raise PermissionError(path)

  monkeypatch.setattr(memory, "open", unreadable, raising=False)
  assert memory.free_bytes("cpu") is None


def test_a_refused_resume_changes_nothing_in_the_run(trained, tmp_path, capsys):
  """A truncated or empty checkpoint was refused only after config.json was rewritten and a TensorBoard events
  file started; a checkpoint whose tensors do not fit the run was a traceback. All are refused before anything is
  built or written: the run's files (the lock file too) are as they were."""
  import shutil

  from diayn_warp.cli import main
  from tests import hostile

  run = tmp_path / "run"
  shutil.copytree(trained[0].run_dir, run, ignore=shutil.ignore_patterns("library.skills"))
  latest = checkpoint.checkpoints(run)[-1]
  whole = latest.read_bytes()
  state = torch.load(latest, weights_only=True)
  state["agent"]["actor.mean.weight"] = torch.zeros(3, 3)
  cases = {
    "truncated": (whole[: len(whole) // 2], f"cannot read checkpoint {latest} ("),
    "empty": (
      b"",
      f"cannot read checkpoint {latest} (the file is empty or cut short); move it out of {latest.parent} "
      f"to resume from {checkpoint.checkpoints(run)[0].name}, the one before it",
    ),
    "misfit": (
      None,
      f"cannot resume from {latest}: its state does not fit the run (Error(s) in loading state_dict for ",
    ),
  }
  for case, (raw, message) in cases.items():
    if raw is None:
      torch.save(state, latest)
    else:
      latest.write_bytes(raw)
    before = hostile.tree(run)
    assert main(["train", "--resume", str(run), "--device", "cpu", "--no-progress"]) == 2, case
    err = capsys.readouterr().err
    assert err.startswith(f"diayn-warp: error: {message}") and err.count("\n") == 1, (case, err)
    assert hostile.tree(run) == before, case


def test_a_resume_removes_the_staging_folder_a_killed_final_export_left_in_the_run(trained, tmp_path):
  import shutil

  run = tmp_path / "run"
  shutil.copytree(trained[0].run_dir, run, ignore=shutil.ignore_patterns("library.skills"))
  (run / ".export-k1lled00" / "bundle").mkdir(parents=True)
  (run / ".export-k1lled00" / ".lock").write_text("")
  (run / ".export-k1lled00" / "bundle" / "policy.onnx").write_bytes(b"half")
  Runner(TrainConfig(resume=str(run), device="cpu", progress=False))._lock.release()
  assert not (run / ".export-k1lled00").exists()


def test_a_saved_config_of_the_wrong_type_names_the_file_and_the_field_not_a_flag(trained, tmp_path, capsys):
  """ "worlds": "16" in config.json was a TypeError traceback naming --worlds, which the user never passed."""
  import shutil

  from diayn_warp.cli import main
  from tests import hostile

  run = tmp_path / "run"
  shutil.copytree(trained[0].run_dir, run, ignore=shutil.ignore_patterns("library.skills"))
  saved = json.loads((run / "config.json").read_text())
  for edit, message in (
    (lambda c: c.update(worlds="16"), "field worlds must be an integer or null (got str '16')"),
    (lambda c: c.update(seed=1.5), "field seed must be an integer (got float 1.5)"),
    (lambda c: c["sac"].update(lr="fast"), "field sac.lr must be a number (got str 'fast')"),
    (lambda c: c["sac"].update(hidden=[64, "64"]), "field sac.hidden must be a list of integers (got tuple (64, '64'))"),
    (lambda c: c["disc"].update(on="later"), "field disc.on must be one of 'next_state', 'state' (got str 'later')"),
    (lambda c: c.update(save_buffer="yes"), "field save_buffer must be a boolean (true or false) (got str 'yes')"),
  ):  # fmt: skip
    config = json.loads(json.dumps(saved))
    edit(config)
    (run / "config.json").write_text(json.dumps(config))
    before = hostile.tree(run)
    assert main(["train", "--resume", str(run), "--device", "cpu"]) == 2
    assert capsys.readouterr().err == f"diayn-warp: error: {run / 'config.json'}: {message}\n"
    assert hostile.tree(run) == before


def test_steps_not_a_multiple_of_the_worlds_are_said_and_counted_by_the_bar(tmp_path, caplog, capsys):
  """--steps 3000 on 16 worlds ran 3,008 steps, and the progress bar lost its total past 3,000."""
  import logging

  with caplog.at_level(logging.INFO):
    runner = Runner(
      small_run_config(
        tmp_path,
        run_name="odd",
        skills=2,
        worlds=16,
        steps=100,
        learning_starts=32,
        batch_size=32,
        log_interval=64,
        eval_steps=5,
        eval_episodes_per_skill=1,
        progress=True,
        sac=tiny_sac(),
        disc=tiny_disc(),
      )
    )
  assert runner.last_env_steps == 112
  assert "--steps 100 runs 112 env steps: whole steps of all 16 worlds (7 of each)" in caplog.messages
  result = runner.train()
  assert result.last_record["env_steps"] == 112
  err = capsys.readouterr().err
  assert "112/112" in err and "/100 " not in err


def test_a_run_whose_end_is_hours_away_says_so_early_with_the_flags_that_shorten_it(tmp_path, monkeypatch, capsys):
  """On a CPU, train --env ant starts a 50 M-step run with an ETA of 1,244 hours and said nothing."""
  monkeypatch.setattr(Runner, "ETA_MEASURED_FOR_S", 0.0)
  monkeypatch.setattr(Runner, "ETA_WARN_ABOVE_S", 0.0)  # any run is "long" here
  runner = Runner(
    small_run_config(
      tmp_path,
      run_name="long",
      skills=2,
      worlds=16,
      steps=320,
      learning_starts=32,
      batch_size=32,
      log_interval=320,
      eval_steps=5,
      eval_episodes_per_skill=1,
      sac=tiny_sac(),
      disc=tiny_disc(),
    )
  )
  runner.train()
  warnings = [line for line in capsys.readouterr().err.splitlines() if line.startswith("warning: at ")]
  assert len(warnings) == 1, warnings
  assert re.search(
    r"this run's 320 env steps take about .* on cpu; for about an hour pass --steps \d+ \(or --time-limit "
    r"SECONDS, which stops with a checkpoint that --resume continues\)$",
    warnings[0],
  ), warnings[0]
  monkeypatch.setattr(Runner, "ETA_WARN_ABOVE_S", 3600.0)  # a short run: not a word
  Runner(
    small_run_config(
      tmp_path,
      run_name="short",
      skills=2,
      worlds=16,
      steps=320,
      learning_starts=32,
      batch_size=32,
      log_interval=320,
      eval_steps=5,
      eval_episodes_per_skill=1,
      sac=tiny_sac(),
      disc=tiny_disc(),
    )
  ).train()
  assert "warning: at " not in capsys.readouterr().err
