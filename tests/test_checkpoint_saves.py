"""Checkpoint saves of the training loop on Warp's CPU device: written beside the run from a copy of
one moment, kept to the newest few, a failed write failing the next save, a full disk one line,
a GPU checkpoint resumed on the CPU, and the loop's rates leaving the saves out."""

import json

import pytest
import torch

from diayn_warp.train import Runner, TrainConfig, checkpoint, train
from tests.run_configs import small_run_config, tiny_disc, tiny_sac


def test_throughput_leaves_out_checkpoint_saves(tmp_path, monkeypatch):
  """env steps/s counts the loop's own time: a save inside an interval (~25% of a short one) is left
  out, as evaluation is. A clock that moves 1 s per collection and 1000 s per save tells them apart."""
  import time

  clock = [0.0]
  collect, save = Runner.collect, Runner.save

  def timed(method, seconds):
    def run(self, *args, **kwargs):
      out = method(self, *args, **kwargs)
      clock[0] += seconds
      return out

    return run

  monkeypatch.setattr(time, "perf_counter", lambda: clock[0])
  monkeypatch.setattr(Runner, "collect", timed(collect, 1.0))
  monkeypatch.setattr(Runner, "save", timed(save, 1000.0))
  runner = Runner(
    small_run_config(
      tmp_path,
      run_name="clock",
      skills=3,
      worlds=4,
      steps=1_600,
      log_interval=400,
      checkpoint_interval=400,
      learning_starts=200,
      batch_size=32,
      eval_steps=5,
    )
  )
  runner.train()
  rates = [r["perf/env_steps_per_s"] for r in runner.logger.records()]
  assert len(rates) == 4 and rates == [4.0] * 4  # 4 worlds' steps per collection second, saves or not


def test_a_save_keeps_only_the_newest_checkpoints(tmp_path):
  """--keep-checkpoints N: each save deletes all but the N newest (by env steps), or a long run fills its disk."""
  for steps in (800, 1_600, 9_600, 12_000):
    checkpoint.save(tmp_path, steps, {"env_steps": steps}, keep=2)
  assert [p.name for p in checkpoint.checkpoints(tmp_path)] == ["step_000000009600.pt", "step_000000012000.pt"]
  checkpoint.save(tmp_path, 12_800, {"env_steps": 12_800}, keep=1)
  assert [checkpoint.env_steps_of(p) for p in (tmp_path / "checkpoints").iterdir()] == [12_800]


def test_a_checkpoint_written_on_a_gpu_resumes_and_exports_on_the_cpu(tmp_path, monkeypatch):
  """A GPU run's checkpoint holds CUDA tensors (storages tagged cuda:0) and the CUDA generators'
  states; export and --resume --device cpu read it onto the host, on a machine without a GPU.
  Written here as a GPU run writes it (its bf16 config too, which the CPU runs in float32)."""
  import torch.serialization

  from diayn_warp.bundle import export

  kw = dict(
    skills=4,
    steps=800,
    log_interval=400,
    learning_starts=200,
    batch_size=64,
    eval_steps=10,
    eval_episodes_per_skill=1,
    sac=tiny_sac(),
    disc=tiny_disc(),
    export=False,
  )
  first = Runner(
    small_run_config(tmp_path, run_name="gpu", **kw),
    callback=lambda r: r.request_stop() if r.env_steps == 400 else None,
  ).train()
  state = torch.load(first.checkpoint, weights_only=True)
  state["config"] = {**state["config"], "device": "cuda", "bf16": True}
  state["rng"]["torch"]["cuda"] = [torch.zeros(16, dtype=torch.uint8)]  # one GPU's generator (seed, offset)
  with monkeypatch.context() as m:
    m.setattr(torch.serialization, "location_tag", lambda storage: "cuda:0")
    torch.save(state, first.checkpoint)
  config = json.loads((first.run_dir / "config.json").read_text())
  (first.run_dir / "config.json").write_text(json.dumps({**config, "device": "cuda", "bf16": True}))
  if not torch.cuda.is_available():  # without map_location the file is what a CPU machine refuses
    with pytest.raises(RuntimeError, match="on a CUDA device but torch.cuda.is_available"):
      torch.load(first.checkpoint, weights_only=True)
  bundle = export(first.checkpoint, tmp_path / "gpu.skills")
  assert json.loads((bundle / "manifest.json").read_text())["training"]["env_steps"] == 400
  resumed = train(TrainConfig(resume=str(first.run_dir), device="cpu", progress=False))
  assert resumed.checkpoint.name == "step_000000000800.pt" and not resumed.interrupted
  assert [json.loads(x)["env_steps"] for x in (first.run_dir / "metrics.jsonl").read_text().splitlines()] == [400, 800]


def _gated_saves(monkeypatch, error: BaseException | None = None):
  """checkpoint.save held until the returned event is set (then raising `error`, if given)."""
  import threading

  gate, write = threading.Event(), checkpoint.save

  def held(*args, **kwargs):
    assert gate.wait(30), "the test never let the save go"
    if error is not None:
      raise error
    return write(*args, **kwargs)

  monkeypatch.setattr(checkpoint, "save", held)
  return gate


def test_a_loop_checkpoint_is_written_beside_the_run_from_a_copy_of_that_moment(tmp_path, monkeypatch):
  """The loop's saves return before the file is written (1M replay rows took ~3 s on the GPU
  machine): the file holds the networks and the replay as they were at the save, though the run
  went on changing both in place while it was being written."""
  runner = Runner(
    small_run_config(
      tmp_path,
      run_name="bg",
      skills=3,
      worlds=4,
      buffer_size=64,
      learning_starts=8,
      batch_size=8,
      sac=tiny_sac(),
      disc=tiny_disc(),
    )
  )
  while runner.replay.size < runner.replay.capacity:  # a full CPU buffer: saved from a copy, not the live rows
    runner.collect()
  gate = _gated_saves(monkeypatch)
  actor = {k: v.clone() for k, v in runner.agent.actor.state_dict().items()}
  obs = runner.replay.storage["obs"].clone()
  path = runner.save(wait=False)
  assert not path.exists()  # still being written
  with torch.no_grad():
    for p in runner.agent.actor.parameters():
      p.add_(1.0)
  for _ in range(20):  # 80 rows: every row of the ring rewritten
    runner.collect()
  assert not torch.equal(runner.replay.storage["obs"], obs)
  gate.set()
  runner._saver.wait()
  saved = torch.load(path, weights_only=True)
  saved_actor = {k.removeprefix("actor."): v for k, v in saved["agent"].items() if k.startswith("actor.")}
  assert saved_actor.keys() == actor.keys() and all(torch.equal(saved_actor[k], v) for k, v in actor.items())
  assert torch.equal(saved["replay"]["obs"], obs)
  runner._lock.release()


def test_a_checkpoint_that_could_not_be_written_fails_the_next_save(tmp_path, monkeypatch):
  """A write error on the saving thread (a full disk) is raised by the save after it, not lost: a
  run trained on would have no checkpoint to resume from."""
  runner = Runner(
    small_run_config(
      tmp_path, run_name="full", skills=3, worlds=4, learning_starts=8, batch_size=8, sac=tiny_sac(), disc=tiny_disc()
    )
  )
  gate = _gated_saves(monkeypatch, OSError(28, "No space left on device"))
  runner.save(wait=False)
  gate.set()
  with pytest.raises(OSError, match="No space left on device"):
    runner.save()
  runner._lock.release()


def test_a_run_cut_short_lets_go_of_its_folder_once_the_checkpoint_being_written_is_whole(tmp_path, monkeypatch):
  """A second Ctrl-C (or any error) right after a loop save: train() waits for the file before the
  run's lock is released, so the run can be resumed from it at once."""
  import threading

  cfg = small_run_config(
    tmp_path,
    run_name="cut",
    skills=3,
    worlds=4,
    steps=400,
    checkpoint_interval=40,
    learning_starts=8,
    batch_size=8,
    sac=tiny_sac(),
    disc=tiny_disc(),
  )
  runner = Runner(cfg)
  gate = _gated_saves(monkeypatch)

  def abort(runner):
    if runner.env_steps >= 40:  # just after the first loop save was handed to its thread
      threading.Timer(0.5, gate.set).start()
      raise KeyboardInterrupt

  runner.callback = abort
  with pytest.raises(KeyboardInterrupt):
    runner.train()
  assert [checkpoint.env_steps_of(p) for p in checkpoint.checkpoints(tmp_path / "cut")] == [40]
  Runner(TrainConfig(resume=str(tmp_path / "cut"), progress=False))._lock.release()  # not refused as in use


def test_a_train_on_a_full_disk_is_one_line_naming_the_file_it_could_not_write(tmp_path, monkeypatch, capsys):
  """torch.save reports a failed write as a RuntimeError about stream positions: the run ended in a 46-line
  traceback naming no file. The disk fills when the first checkpoint is handed over (RLIMIT_FSIZE fails the
  writes past it with EFBIG, as a full disk fails them with ENOSPC); the run stops at its next save."""
  import resource
  import signal

  from diayn_warp.cli import main

  soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
  submit = checkpoint.BackgroundSaver.submit

  def fill_the_disk(self, *args):
    resource.setrlimit(resource.RLIMIT_FSIZE, (64 * 1024, hard))  # the checkpoint is ~400 KB, the rest far less
    return submit(self, *args)

  monkeypatch.setattr(checkpoint.BackgroundSaver, "submit", fill_the_disk)
  previous = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # else the kernel stops the process
  try:
    code = main(
      [
        "train",
        "--device",
        "cpu",
        "--out",
        str(tmp_path),
        "--run-name",
        "full",
        "--skills",
        "3",
        "--steps",
        "1600",
        "--log-interval",
        "800",
        "--learning-starts",
        "400",
        "--batch-size",
        "64",
        "--eval-steps",
        "10",
        "--eval-episodes-per-skill",
        "1",
        "--sac.hidden",
        "32",
        "32",
        "--disc.hidden",
        "32",
        "--no-progress",
      ]
    )
  finally:
    resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
    signal.signal(signal.SIGXFSZ, previous)
  path = checkpoint.path_of(tmp_path / "full", 800)
  assert code == 2
  assert capsys.readouterr().err == (
    f"diayn-warp: error: cannot use {path}: file too large; raise the file size limit "
    "(ulimit -f), or choose a path on another disk\n"
  )
  assert checkpoint.checkpoints(tmp_path / "full") == [] and not list((tmp_path / "full" / "checkpoints").iterdir())
