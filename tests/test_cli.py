"""Bad inputs to every command: one line naming the flag and the fix, exit code 2, nothing written."""

import pathlib
import warnings

import pytest

from diayn_warp.cli import main
from tests.cli_errors import one_line_error as _one_line_error

MISSING = "none.skills"  # the checks below come before any bundle is opened

COMMANDS = {
  "best-skill": ["--task", "point_nav_x", MISSING],
  "finetune": ["--task", "point_nav_x", MISSING],
  "hrl": ["--task", "point_nav_goal", MISSING],
  "imitate": ["--expert", MISSING, MISSING],
  "make-experts": [MISSING, "--out", "experts"],
  "bench-env": ["--envs", "point_nav"],
}


@pytest.mark.parametrize("command", COMMANDS)
def test_every_command_checks_its_device_first(command, capsys, tmp_path, monkeypatch):
  err = _one_line_error(capsys, [command, "--device", "tpu", *COMMANDS[command]], tmp_path, monkeypatch)
  assert err == "--device 'tpu': use 'cpu', 'cuda' or 'cuda:N'"


@pytest.mark.parametrize(
  "command, flags, message",
  [
    ("best-skill", ["--steps", "0"], "--steps must be >= 1 (got 0)"),
    ("best-skill", ["--episodes", "-1"], "--episodes must be >= 1 (got -1)"),
    ("finetune", ["--worlds", "0"], "--worlds must be >= 1 (got 0)"),
    ("finetune", ["--batch-size", "-3"], "--batch-size must be >= 1 (got -3)"),
    ("finetune", ["--learning-starts", "-1"], "--learning-starts must be >= 0 (got -1)"),
    ("finetune", ["--eval-episodes", "0"], "--eval-episodes must be >= 1 (got 0)"),
    (
      "finetune",
      ["--batch-size", "512", "--buffer-size", "100"],
      "--batch-size (512) must not exceed --buffer-size (100): no update could run",
    ),
    ("hrl", ["--epochs", "0"], "--epochs must be >= 1 (got 0)"),
    ("hrl", ["--iterations", "-3"], "--iterations must be >= 1 (got -3)"),
    ("hrl", ["--gamma", "5"], "--gamma must lie in [0.0, 1.0] (got 5.0)"),
    ("hrl", ["--lr", "-1"], "--lr must be > 0 (got -1.0)"),
    ("hrl", ["--lr", "0"], "--lr must be > 0 (got 0.0)"),
    ("hrl", ["--hidden", "0"], "--hidden needs one or more positive widths (got (0,))"),
    ("make-experts", ["--noise", "-1"], "--noise must be >= 0 (got -1.0)"),
    ("make-experts", ["--noise", "nan"], "--noise must be >= 0 (got nan)"),
    ("make-experts", ["--steps", "-5"], "--steps must be >= 1 (got -5)"),
    ("best-skill", ["--seed", "-1"], "--seed must be >= 0 (got -1)"),
    ("hrl", ["--seed", "4294967296"], "--seed must be <= 4294967295 (got 4294967296)"),
    ("make-experts", ["--seed", "-5"], "--seed must be >= 0 (got -5)"),
    ("bench-env", ["--steps", "0"], "--steps must be >= 1 (got 0)"),
    ("bench-env", ["--rounds", "0"], "--rounds must be >= 1 (got 0)"),
    ("bench-env", ["--worlds", "-1"], "--worlds must be >= 1 (got -1)"),
  ],
)
def test_out_of_range_values_name_their_flag(command, flags, message, capsys, tmp_path, monkeypatch):
  err = _one_line_error(capsys, [command, "--device", "cpu", *flags, *COMMANDS[command]], tmp_path, monkeypatch)
  assert err == message


def test_the_ranges_include_their_ends(tmp_path):
  """--gamma and --gae-lambda take 0 and 1 (one-step TD, Monte Carlo), a batch may be the whole buffer,
  and a file appended to is probed without leaving one behind or changing one that is there."""
  from diayn_warp.checks import appendable_file
  from diayn_warp.uses.finetune import FinetuneConfig
  from diayn_warp.uses.hrl import HRLConfig

  for gamma, gae_lambda in ((0.0, 1.0), (1.0, 0.0)):
    HRLConfig(MISSING, "point_nav_goal", gamma=gamma, gae_lambda=gae_lambda).validate()
  with pytest.raises(ValueError, match=r"^--gae-lambda must lie in \[0.0, 1.0\] \(got -0.01\)$"):
    HRLConfig(MISSING, "point_nav_goal", gae_lambda=-0.01).validate()
  FinetuneConfig(MISSING, "point_nav_x", batch_size=100, buffer_size=100, out=str(tmp_path / "ft")).validate()
  appendable_file("out", tmp_path / "new" / "bench.jsonl")
  assert list((tmp_path / "new").iterdir()) == []  # its folder made, the probe's file removed
  (tmp_path / "old.jsonl").write_text('{"a": 1}\n')
  appendable_file("out", tmp_path / "old.jsonl")
  assert (tmp_path / "old.jsonl").read_text() == '{"a": 1}\n'


def test_output_paths_are_checked_before_any_work(capsys, tmp_path, monkeypatch):
  work = tmp_path / "work"
  work.mkdir()
  (work / "afile.txt").write_text("")
  (work / "adir" / "taken").mkdir(parents=True)
  (work / "adir" / "taken" / "hrl.json").write_text("{}")
  cases = [
    (["best-skill", "--out", "afile.txt", *COMMANDS["best-skill"]], "--out afile.txt: is a file; pass a folder"),
    (["imitate", "--out", "afile.txt", *COMMANDS["imitate"]], "--out afile.txt: is a file; pass a folder"),
    (
      ["best-skill", "--out", "rank.json", *COMMANDS["best-skill"]],  # --out was the ranking's file once
      "--out rank.json: --out is the folder that holds result folders (default runs); name the result folder with --run-name",
    ),
    (
      ["hrl", "--run-name", "a/b", *COMMANDS["hrl"]],
      "--run-name 'a/b': a run name is one folder name under --out (no '/' or '\\', not '.' or '..')",
    ),
    # An earlier result is not written over unless asked (hrl and finetune wrote runs/hrl, runs/finetune every time).
    (
      ["hrl", "--out", "adir", "--run-name", "taken", *COMMANDS["hrl"]],
      "adir/taken already holds an earlier result; pass another --run-name, or --overwrite to replace it",
    ),
    (
      ["finetune", "--out", "adir", "--run-name", "taken", *COMMANDS["finetune"]],
      "adir/taken already holds an earlier result; pass another --run-name, or --overwrite to replace it",
    ),
    (
      ["best-skill", "--out", "adir", "--run-name", "taken", *COMMANDS["best-skill"]],
      "adir/taken already holds an earlier result; pass another --run-name, or --overwrite to replace it",
    ),
    (
      ["bench-env", "--out", "afile.txt/x.jsonl", *COMMANDS["bench-env"]],
      "--out afile.txt/x.jsonl: afile.txt is a file, not a folder; choose another path",
    ),
    (["finetune", "--out", "afile.txt", *COMMANDS["finetune"]], "--out afile.txt: is a file; pass a folder"),
    (
      ["hrl", "--out", "afile.txt/run", *COMMANDS["hrl"]],
      "--out afile.txt/run: afile.txt is a file, not a folder; choose another path",
    ),
    (["make-experts", "afile.txt", "--out", "afile.txt"], "--out afile.txt: is a file; pass a folder"),
    (["train", "--out", ""], "--out '': pass a folder (an unset shell variable?)"),  # it wrote the run into the cwd
    (["best-skill", "--out", "", *COMMANDS["best-skill"]], "--out '': pass a folder (an unset shell variable?)"),
    (["best-skill", "--out", " ", *COMMANDS["best-skill"]], "--out ' ': pass a folder (an unset shell variable?)"),
  ]
  monkeypatch.chdir(work)
  for argv, message in cases:
    assert main([argv[0], "--device", "cpu", *argv[1:]]) == 2, argv
    err = capsys.readouterr().err.strip()
    assert err == f"diayn-warp: error: {message}", (argv, err)
  assert sorted(p.name for p in work.iterdir()) == ["adir", "afile.txt"] and [
    p.name for p in (work / "adir").iterdir()
  ] == ["taken"]


def test_render_and_report_check_sizes_before_any_rollout(capsys, tmp_path, monkeypatch):
  from diayn_warp.viz.render import RenderConfig, render

  # render picks its GL backend before mujoco is imported, which this test process already did;
  # its checks come first in render() itself, before any GL or bundle is touched.
  for kw, message in [
    ({"width": 0}, "--width must be >= 2 (got 0)"),
    ({"fps": 0}, "--fps must be >= 1 (got 0)"),
    ({"steps": -1}, "--steps must be >= 1 (got -1)"),
    ({"width": 321}, "--width must be even for an H.264 video (got 321); pass 320 or 322"),
    ({"height": 75}, "--height must be even for an H.264 video (got 75); pass 74 or 76"),
  ]:
    with pytest.raises(ValueError, match=f"^{message}$".replace("(", r"\(").replace(")", r"\)")):
      render(RenderConfig(MISSING, gl="nosuch", **kw))
  err = _one_line_error(capsys, ["report", "--no-videos", "--episodes", "0", "run"], tmp_path, monkeypatch)
  assert err == "--episodes must be >= 1 (got 0)"
  run = tmp_path.parent / f"{tmp_path.name}-run"
  run.mkdir()
  import json

  from diayn_warp.viz.report import SUMMARY_KEYS

  (run / "metrics.jsonl").write_text(json.dumps(dict.fromkeys(SUMMARY_KEYS, 1)) + "\n{bad\n")
  assert main(["report", "--no-videos", str(run)]) == 2
  err = capsys.readouterr().err.strip()
  assert (
    err
    == f"diayn-warp: error: {run / 'metrics.jsonl'}: line 2 is not a JSON record (Expecting property name enclosed in double quotes); a run writes one per line"
  )


def test_export_names_what_is_wrong_with_its_source(capsys, tmp_path, monkeypatch):
  (tmp_path / "src").mkdir()
  (tmp_path / "src" / "fake.pt").write_text("not a checkpoint")
  (tmp_path / "src" / "empty_run").mkdir()
  monkeypatch.chdir(tmp_path / "src")
  assert main(["export", "empty_run", "--out", str(tmp_path / "b.skills")]) == 2
  assert capsys.readouterr().err.strip().endswith("empty_run/checkpoints; nothing to export")
  assert main(["export", "fake.pt", "--out", str(tmp_path / "b.skills")]) == 2
  err = capsys.readouterr().err.strip()
  assert err.startswith("diayn-warp: error: cannot read checkpoint fake.pt (") and len(err.splitlines()) == 1
  assert err.endswith("); pass a step_*.pt file written by diayn-warp train")
  assert sorted(p.name for p in tmp_path.iterdir()) == ["src"]
  (tmp_path / "afile").write_text("")
  for out in ("afile/b.skills", "afile/b.skills.zip"):
    assert main(["export", "fake.pt", "--out", str(tmp_path / out)]) == 2
    assert capsys.readouterr().err.strip() == (
      f"diayn-warp: error: --out {tmp_path / out}: {tmp_path / 'afile'} is a file, not a folder; choose another path"
    )


@pytest.mark.skipif(not pathlib.Path("/proc/self").is_dir(), reason="needs Linux's /proc, where no file can be made")
def test_an_unwritable_folder_is_named_not_the_temp_file_beside_the_target():
  from diayn_warp.atomic import write_text

  with pytest.raises(OSError) as error:
    write_text("/proc/report.json", "{}")
  assert error.value.filename == "/proc"


def test_a_name_near_the_length_limit_is_written_and_one_past_it_is_named(tmp_path):
  """The temp file beside the target has a longer name: it used to fail for targets of ~240 bytes,
  with an error naming the folder."""
  import errno

  from diayn_warp.atomic import write_text
  from diayn_warp.cli import _os_error_line

  near = "a" * 250 + ".json"
  write_text(tmp_path / near, "{}")
  assert [p.name for p in tmp_path.iterdir()] == [near] and (tmp_path / near).read_text() == "{}"
  with pytest.raises(OSError) as error:
    write_text(tmp_path / ("b" * 256), "{}")
  assert error.value.errno == errno.ENAMETOOLONG and error.value.filename == str(tmp_path / ("b" * 256))
  assert _os_error_line(error.value).endswith(": file name too long; choose a shorter name (at most 255 bytes)")


def test_export_refuses_empty_foreign_and_edited_checkpoints_in_one_line(capsys, tmp_path, monkeypatch):
  import json

  import torch

  from diayn_warp.train.config import TrainConfig

  monkeypatch.chdir(tmp_path)
  config = TrainConfig(device="cpu", skills=3, run_name="x").resolved().to_json()
  env_info = json.dumps(
    {"name": "point_nav", "obs_names": ["x", "y", "vx", "vy"], "action_low": [-1.0, -1.0], "action_high": [1.0, 1.0]}
  )
  newer = {**config, "sac": {**config["sac"], "zeta": 1}}
  full = {"config": config, "env_info": env_info, "agent": {}, "env_steps": 0, "updates": 0}
  pathlib.Path("empty.pt").write_bytes(b"")
  torch.save([1, 2], "list.pt")
  torch.save({"format": 1, "agent": {}}, "partial.pt")
  torch.save({**full, "config": newer}, "newer.pt")
  torch.save(full, "no_weights.pt")
  expected = {
    "empty.pt": (
      "cannot read checkpoint empty.pt (the file is empty or cut short); pass a step_*.pt file written by diayn-warp "
      "train"
    ),
    "list.pt": (
      "list.pt is not a diayn-warp training checkpoint (no config, env_info, agent, env_steps, updates); pass a "
      "step_*.pt file written by diayn-warp train"
    ),
    "partial.pt": (
      "partial.pt is not a diayn-warp training checkpoint (no config, env_info, env_steps, updates); pass a "
      "step_*.pt file written by diayn-warp train"
    ),
    "newer.pt": (
      "the config in newer.pt: not a diayn-warp train config (unknown field sac.zeta: saved by another "
      "diayn-warp version?)"
    ),
    "no_weights.pt": (
      "the checkpoint's networks do not match its config (Error(s) in loading state_dict for DIAYNAgent: "
      "Missing key(s) in state_dict: "
    ),
  }
  for name, message in expected.items():
    assert main(["export", name, "--out", "b.skills"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"diayn-warp: error: {message}") and len(err.splitlines()) == 1, err
  assert not pathlib.Path("b.skills").exists()


def test_expert_files_are_checked_for_arrays_and_length(tmp_path):
  import numpy as np

  from diayn_warp.uses.imitation import load_expert

  np.savez(tmp_path / "empty.npz", obs=np.zeros((0, 4), np.float32), com_xy=np.zeros((0, 2), np.float32))
  np.savez(tmp_path / "objects.npz", obs=np.array([{"a": 1}], dtype=object), com_xy=np.zeros((1, 2)))
  (tmp_path / "text.npz").write_text("hello")
  np.savez(tmp_path / "scalar.npz", obs=np.float32(1), com_xy=np.zeros((1, 2)))
  np.savez(tmp_path / "whole.npz", obs=np.ones((3, 4), np.float32), com_xy=np.zeros((3, 2), np.float32))
  (tmp_path / "truncated.npz").write_bytes((tmp_path / "whole.npz").read_bytes()[:100])
  np.savez(tmp_path / "ok.npz", obs=np.ones((3, 4), np.float32), com_xy=np.zeros((3, 2), np.float32))
  with pytest.raises(
    ValueError, match=r"empty.npz: an empty trajectory \(obs \(0, 4\), com_xy \(0, 2\)\); T must be >= 1$"
  ):
    load_expert(tmp_path / "empty.npz")
  with pytest.raises(ValueError, match=r"scalar.npz: obs has shape \(\) \(expected obs \[T, obs_dim\]"):
    load_expert(tmp_path / "scalar.npz")
  for name in ("objects.npz", "text.npz", "truncated.npz"):
    with pytest.raises(
      ValueError, match=rf"{name}: not an .npz of numeric arrays \(expected obs \[T, obs_dim\] and com_xy"
    ):
      load_expert(tmp_path / name)
  np.savez(tmp_path / "nan.npz", obs=np.full((3, 4), np.nan, np.float32), com_xy=np.zeros((3, 2), np.float32))
  np.savez(tmp_path / "words.npz", obs=np.ones((3, 4), np.float32), com_xy=np.full((3, 2), "a"))
  np.savez(tmp_path / "huge.npz", obs=np.full((3, 4), 1e300), com_xy=np.zeros((3, 2)))  # inf as float32
  for name in ("nan.npz", "huge.npz"):
    with (
      pytest.raises(
        ValueError,
        match=rf"{name}: obs must hold finite numbers \(it has dtype float(32|64) and NaN, infinite "
        r"or beyond-float32 entries\)$",
      ),
      warnings.catch_warnings(),
    ):
      warnings.simplefilter("error")  # the float32 cast's overflow warning was a second line on stderr
      load_expert(tmp_path / name)
  ok = {"obs": np.ones((3, 4), np.float32), "com_xy": np.zeros((3, 2), np.float32)}
  bad = {
    "xy3.npz": ({**ok, "com_xy": np.zeros((3, 3))}, r"com_xy has shape \(3, 3\) \(expected \[T, 2\]"),
    "lengths.npz": ({**ok, "com_xy": np.zeros((2, 2))}, r"obs has 3 states but com_xy 2; both must hold the same T states$"),
    "label_vector.npz": ({**ok, "skill": np.zeros(3, int)}, r"skill \(the label .*\) must be one integer \(got dtype int64, shape \(3,\)\)"),
    "label_float.npz": ({**ok, "skill": 1.7}, r"skill \(the label .*\) must be one integer \(got dtype float64, shape \(\)\)"),
    "label_text.npz": ({**ok, "skill": "a"}, r"skill \(the label .*\) must be one integer \(got dtype <U1"),
    "env_number.npz": ({**ok, "env": 3}, r"env \(the env it was recorded on\) must be one string"),
  }  # fmt: skip
  for name, (arrays, message) in bad.items():
    np.savez(tmp_path / name, **arrays)
    with pytest.raises(ValueError, match=rf"^{tmp_path / name}: {message}"):
      load_expert(tmp_path / name)
  with pytest.raises(ValueError, match=r"words.npz: com_xy must hold finite numbers \(it has dtype <U1\)$"):
    load_expert(tmp_path / "words.npz")
  np.save(tmp_path / "bare.npy", np.ones((3, 4), np.float32))  # np.save, not np.savez: one unnamed array
  (tmp_path / "renamed.npz").write_bytes((tmp_path / "bare.npy").read_bytes())
  for name in ("bare.npy", "renamed.npz"):
    with pytest.raises(
      ValueError,
      match=rf"{name}: not an .npz .*; it holds one array of shape \(3, 4\), as np.save writes: save with np.savez$",
    ):
      load_expert(tmp_path / name)
  assert load_expert(tmp_path / "ok.npz")["obs"].shape == (3, 4)


def test_an_expert_the_bundle_cannot_read_is_one_line_naming_the_file(trained, capsys, tmp_path, monkeypatch):
  """Checked against the bundle before any env is built: the file named, even in a folder of many."""
  import numpy as np

  _, bundle = trained
  experts = tmp_path.parent / f"{tmp_path.name}-experts"
  experts.mkdir()
  ok = {"obs": np.zeros((5, 4), np.float32), "com_xy": np.zeros((5, 2), np.float32)}
  cases = {
    "wide.npz": (
      {**ok, "obs": np.zeros((5, 17), np.float32)},
      "obs has shape (5, 17), but this bundle's 'point_nav' observations are [T, 4]; is it an expert of another env?",
    ),
    "cheetah.npz": (
      {**ok, "env": "half_cheetah"},
      "recorded on env 'half_cheetah', but the skills were trained on 'point_nav'; pass an expert of the bundle's env",
    ),
    "label.npz": ({**ok, "skill": 4}, "skill label 4 is not one of this bundle's skills [0, 4)"),
  }
  for name, (arrays, message) in cases.items():
    np.savez(experts / name, **arrays)
    err = _one_line_error(
      capsys, ["imitate", str(bundle), "--expert", str(experts / name), "--device", "cpu"], tmp_path, monkeypatch
    )
    assert err == f"{experts / name}: {message}", err
    (experts / name).unlink()


def test_a_cpu_run_prints_only_our_line(tmp_path):
  """In a fresh process, where Warp initialises: its native no-driver notice does not come first."""
  import subprocess
  import sys

  import torch

  if torch.cuda.is_available():
    pytest.skip("a GPU machine has a CUDA driver: Warp prints no notice there")
  argv = [
    sys.executable,
    "-m",
    "diayn_warp.cli",
    "train",
    "--device",
    "cpu",
    "--disc.input",
    "indices",
    "--disc.indices",
    "999",
    "--out",
    str(tmp_path),
  ]
  proc = subprocess.run(argv, capture_output=True, text=True, timeout=300)
  assert proc.returncode == 2
  assert proc.stderr.strip() == "diayn-warp: error: --disc.indices must lie in [0, 4) for this env (got (999,))", (
    proc.stderr
  )


def test_a_command_stopped_by_a_signal_exits_128_plus_its_number(capsys, monkeypatch):
  """After it saved: so `train && best-skill RUN/library.skills` stops there; a Ctrl-C in the
  imports or the parsing is one line too, not a traceback."""
  import signal

  import diayn_warp.cli as cli
  from diayn_warp.interrupt import StopOnSignal

  def stop_by(sig):
    def dispatch(config, args):
      with StopOnSignal():
        signal.raise_signal(sig)  # the loop would finish its step and save here

    return dispatch

  for sig, code in ((signal.SIGINT, 130), (signal.SIGTERM, 143)):
    monkeypatch.setattr(cli, "_dispatch", stop_by(sig))
    assert main(["export", "run", "--out", "b.skills"]) == code
  monkeypatch.setattr(cli, "_dispatch", lambda config, args: None)
  assert main(["export", "run", "--out", "b.skills"]) == 0  # the record is cleared for each command

  def ctrl_c(*args, **kwargs):
    raise KeyboardInterrupt

  monkeypatch.setattr(cli, "parse", ctrl_c)
  capsys.readouterr()
  assert main(["export", "run", "--out", "b.skills"]) == 130
  assert capsys.readouterr().err == "diayn-warp: interrupted\n"


def test_a_sigterm_outside_a_loop_is_one_line_exits_143_and_leaves_no_temp_files(capsys, monkeypatch, tmp_path):
  """While compiling, exporting or reporting, SIGTERM used to end the process silently, leaving
  half-written temp files and export staging folders."""
  import signal

  import diayn_warp.cli as cli
  from diayn_warp.atomic import atomic_path

  def write_then_terminate(config, args):
    with atomic_path(tmp_path / "report.json") as tmp:
      tmp.write_text("{")
      signal.raise_signal(signal.SIGTERM)

  before = signal.getsignal(signal.SIGTERM)
  monkeypatch.setattr(cli, "_dispatch", write_then_terminate)
  assert main(["export", "run", "--out", "b.skills"]) == 143
  assert capsys.readouterr().err == "diayn-warp: terminated\n"
  assert list(tmp_path.iterdir()) == []
  assert signal.getsignal(signal.SIGTERM) is before  # main() leaves the caller's handler as it was


def test_train_exports_and_reports_only_a_run_that_finished(monkeypatch, tmp_path):
  """An interrupted run (a --resume continues it) gets no bundle, nor one stopped before its first
  evaluation; the report reads the bundle, so --no-export skips it too."""
  import diayn_warp.bundle
  import diayn_warp.train
  import diayn_warp.viz.report
  from diayn_warp.train.runner import RunResult

  done = []
  monkeypatch.setattr(diayn_warp.bundle, "export", lambda src, out: done.append(("export", src.name, out.name)) or out)
  monkeypatch.setattr(diayn_warp.viz.report, "report", lambda cfg: done.append(("report", cfg.run_dir, cfg.videos)))
  run = tmp_path / "r"
  for interrupted, record, flags, expected in (
    (False, {"env_steps": 800}, [], [("export", "step_1.pt", "library.skills"), ("report", str(run), False)]),
    (False, {"env_steps": 800}, ["--no-report"], [("export", "step_1.pt", "library.skills")]),
    (False, {"env_steps": 800}, ["--no-export"], []),
    (True, {"env_steps": 800}, [], []),
    (False, {}, [], []),
  ):
    done.clear()
    result = RunResult(run, record, interrupted, run / "step_1.pt")
    monkeypatch.setattr(diayn_warp.train, "train", lambda cfg, given: result)  # noqa: B023  (called in this iteration)
    assert main(["train", "--device", "cpu", *flags]) == 0
    assert done == expected, (interrupted, record, flags)


def test_a_failed_allocation_is_one_line_and_other_runtime_errors_are_not_hidden(capsys, monkeypatch):
  import diayn_warp.cli as cli

  def allocate(error):
    def dispatch(config, args):
      raise error

    return dispatch

  monkeypatch.setattr(
    cli,
    "_dispatch",
    allocate(
      RuntimeError(
        "[enforce fail at alloc_cpu.cpp:127] err == 0. "
        "DefaultCPUAllocator: can't allocate memory: you tried to "
        "allocate 8400000000000 bytes. Error code 12"
      )
    ),
  )
  assert main(["export", "run", "--out", "b.skills"]) == 2
  assert capsys.readouterr().err.strip() == (
    "diayn-warp: error: out of memory (an allocation of 8400000000000 bytes failed); use fewer --worlds, a smaller "
    "--batch-size, or the command's other size flags"
  )
  monkeypatch.setattr(
    cli, "_dispatch", allocate(RuntimeError("Failed to allocate 80016000000 bytes on device 'cpu'"))
  )  # Warp's
  assert main(["export", "run", "--out", "b.skills"]) == 2
  assert "out of memory (an allocation of 80,016,000,000 bytes failed); use fewer --worlds" in capsys.readouterr().err
  monkeypatch.setattr(cli, "_dispatch", allocate(RuntimeError("a bug")))
  with pytest.raises(RuntimeError, match="a bug"):
    main(["export", "run", "--out", "b.skills"])


@pytest.mark.parametrize(
  "argv, message",
  [
    (["best-skill", "--task", "point_nav_x", "--episodes", "100000000"], "(its 400,000,000 rollout worlds "),
    (["best-skill", "--task", "point_nav_x", "--steps", "10000000000"], "(its 16 rollout worlds "),  # their traces
    (["make-experts", "--out", "experts", "--episodes", "100000000"], "(its 400,000,000 rollout worlds "),
    (["hrl", "--task", "point_nav_goal", "--worlds", "1000000000"], "(its 1,000,000,000 rollout worlds "),
    (
      ["finetune", "--task", "point_nav_x", "--worlds", "1000000000"],
      "(its 1,000,000,000 rollout worlds ",
    ),  # before best-skill
    (
      ["finetune", "--task", "point_nav_x", "--steps", "100000000000", "--buffer-size", "100000000000"],
      "(its replay buffer ",
    ),  # also before best-skill
  ],
)
def test_rollout_worlds_that_cannot_fit_are_refused_before_any_work(
  trained, argv, message, capsys, tmp_path, monkeypatch
):
  """Against the machine's free memory: each case needs at least a few TiB."""
  _, bundle = trained
  command, *flags = argv
  err = _one_line_error(capsys, [command, str(bundle), "--device", "cpu", *flags], tmp_path, monkeypatch)
  assert (
    err.startswith("this run needs about ")
    and message in err
    and err.endswith(("--episodes (per skill) or --steps", "--worlds", "--buffer-size or --steps"))
  )


def test_the_gl_backend_is_read_in_both_spellings_before_mujoco_is_imported():
  from diayn_warp.cli import _last_value

  assert _last_value(["render", "b.skills", "--gl=egl"], "--gl") == "egl"
  assert _last_value(["render", "--gl", "osmesa", "--gl=egl"], "--gl") == "egl"  # the last counts, as in the parser
  assert _last_value(["render", "--gl=egl", "--gl", "osmesa"], "--gl") == "osmesa"
  assert _last_value(["render", "--gl", "egl", "runs/x"], "--gl") == "egl"  # not the RUN after it
  assert _last_value(["render", "--gl"], "--gl") is None and _last_value(["render", "--glx=1"], "--gl") is None


def test_a_path_the_system_refuses_is_named_with_a_fix(tmp_path):
  import errno

  from diayn_warp.cli import _os_error_line

  folder = str(tmp_path)  # as /proc answers mkstemp: a folder that exists, ENOENT
  assert _os_error_line(OSError(errno.ENOENT, "No such file or directory", folder)) == (
    f"cannot create files in {folder} (its file system refuses them): choose another folder"
  )
  assert _os_error_line(OSError(errno.EACCES, "Permission denied", "/x/a.skills")) == (
    "cannot use /x/a.skills: permission denied; choose another path, or change its permissions"
  )
  assert _os_error_line(OSError(errno.ENOSPC, "No space left on device", "a.skills", None, "b.skills")) == (
    "cannot use b.skills: no space left on device; free some space, or choose a path on another disk"
  )
  assert _os_error_line(OSError(errno.ENOENT, "No such file or directory", "/x/a.skills")) == (
    "cannot use /x/a.skills: no such file or directory; check the path"
  )
  assert _os_error_line(OSError(errno.EIO, "Input/output error", "a.pt")) == "cannot use a.pt: input/output error"
  assert _os_error_line(FileNotFoundError("no checkpoint in r/checkpoints; nothing to export")) == (
    "no checkpoint in r/checkpoints; nothing to export"
  )


def test_a_resume_refuses_a_flag_given_at_its_default_that_differs_from_the_run(trained, capsys, tmp_path):
  import json
  import shutil

  run = tmp_path / "run"
  shutil.copytree(trained[0].run_dir, run, ignore=shutil.ignore_patterns("library.skills"))
  saved = json.loads((run / "config.json").read_text())
  saved["seed"], saved["sac"]["lr"] = 5, 1e-3
  (run / "config.json").write_text(json.dumps(saved))
  before = sorted(p.name for p in run.rglob("*"))
  # --seed 0 and --sac.lr 3e-4 are the defaults: they used to pass and be dropped for the run's 5 and 1e-3.
  assert main(["train", "--resume", str(run), "--seed", "0", "--sac.lr", "3e-4", "--env", "point_nav"]) == 2
  err = capsys.readouterr().err.strip()
  assert err.startswith(
    f"diayn-warp: error: --resume continues {run} as it was configured: drop --seed, --sac.lr (a resume"
  )
  assert len(err.splitlines()) == 1 and sorted(p.name for p in run.rglob("*")) == before


def test_a_resume_keeps_the_runs_switches_unless_given_and_refuses_a_flag_in_one_line(capsys, tmp_path):
  """A run trained with a switch away from its default (--no-env-graph) and resumed without it kept
  to it; given on the resume, the flag sets it. A flag a resume does not take is refused in one line."""
  import json

  from diayn_warp.train import checkpoint

  env_graph = lambda: json.loads((tmp_path / "r" / "config.json").read_text())["env_graph"]  # noqa: E731
  quiet = ["--no-progress", "--no-export", "--no-report"]
  assert (
    main(
      [
        "train",
        "--env",
        "point_nav",
        "--device",
        "cpu",
        "--worlds",
        "4",
        "--steps",
        "40",
        "--skills",
        "2",
        "--learning-starts",
        "8",
        "--batch-size",
        "8",
        "--log-interval",
        "20",
        "--eval-steps",
        "5",
        "--eval-episodes-per-skill",
        "1",
        "--sac.hidden",
        "16",
        "--disc.hidden",
        "16",
        "--out",
        str(tmp_path),
        "--run-name",
        "r",
        "--no-env-graph",
        *quiet,
      ]
    )
    == 0
  )
  run = tmp_path / "r"
  assert env_graph() is False
  assert main(["train", "--resume", str(run), "--steps", "60", *quiet]) == 0
  assert env_graph() is False and json.loads((run / "config.json").read_text())["steps"] == 60
  assert main(["train", "--resume", str(run), "--steps", "80", "--env-graph", *quiet]) == 0
  assert env_graph() is True
  capsys.readouterr()
  assert main(["train", "--resume", str(run), "--steps", "100", "--worlds", "8", "--no-tf32"]) == 2
  err = capsys.readouterr().err
  assert (
    err.startswith(
      f"diayn-warp: error: --resume continues {run} as it was configured: drop --worlds, --no-tf32 "
      "(a resume takes only --steps, "
    )
    and err.count("\n") == 1
  ), err
  assert checkpoint.env_steps_of(checkpoint.latest(run)) == 80


def test_a_resume_from_python_keeps_the_runs_switches_and_drops_cuda_only_ones_off_cuda(tmp_path):
  """TrainConfig.resumed_by: a kept switch is the run's unless the command sets it (away from its
  default, or named in `given`); --cublaslt and --compile-autotune of a CUDA run go off on the CPU."""
  import dataclasses

  from diayn_warp.train import TrainConfig

  saved = TrainConfig(
    env="point_nav",
    device="cpu",
    worlds=4,
    steps=40,
    run_name="r",
    out=str(tmp_path),
    env_graph=False,
    compile_update=True,
    keep_checkpoints=5,
  ).resolved()
  command = TrainConfig(resume=str(tmp_path / "r"))
  resumed = saved.resumed_by(command)
  assert (resumed.env_graph, resumed.compile_update, resumed.keep_checkpoints) == (False, True, 5)
  resumed = saved.resumed_by(
    TrainConfig(resume=command.resume, keep_checkpoints=2), given={"compile_update", "keep_checkpoints"}
  )
  assert (resumed.env_graph, resumed.compile_update, resumed.keep_checkpoints) == (False, False, 2)
  on_cuda = dataclasses.replace(saved, device="cuda", cublaslt=True, compile_autotune=True)
  resumed = on_cuda.resumed_by(TrainConfig(resume=command.resume, device="cpu"))
  assert (resumed.cublaslt, resumed.compile_autotune, resumed.compile_update) == (False, False, True)


def test_a_resume_with_no_compile_update_drops_the_runs_compile_autotune(tmp_path, monkeypatch):
  """A CUDA run saved with --compile-update --compile-autotune, resumed with --no-compile-update alone:
  the autotuning of a compiled update goes with it, where the resume was refused for
  --compile-autotune without --compile-update; naming both keeps the refusal."""
  import dataclasses

  import diayn_warp.sim
  from diayn_warp.train import TrainConfig

  monkeypatch.setattr(diayn_warp.sim, "resolve_device", lambda device: device)  # no CUDA on this machine
  saved = TrainConfig(env="point_nav", device="cpu", worlds=4, steps=40, run_name="r", out=str(tmp_path)).resolved()
  saved = dataclasses.replace(saved, device="cuda", compile_update=True, compile_autotune=True)
  command = TrainConfig(resume=str(tmp_path / "r"), compile_update=False)
  resumed = saved.resumed_by(command, given={"compile_update"})
  assert (resumed.device, resumed.compile_update, resumed.compile_autotune) == ("cuda", False, False)
  assert saved.resumed_by(TrainConfig(resume=command.resume)).compile_autotune  # kept while compiled
  with pytest.raises(ValueError, match="--compile-autotune tunes the compiled update"):
    saved.resumed_by(dataclasses.replace(command, compile_autotune=True), given={"compile_update", "compile_autotune"})


def test_a_run_directory_where_a_bundle_goes_and_a_folder_inside_a_run_name_the_path_to_pass(
  trained, capsys, tmp_path, monkeypatch
):
  run = trained[0].run_dir
  cases = [
    (
      ["best-skill", str(run), "--task", "point_nav_x", "--device", "cpu"],
      f"manifest.json: missing from {run}, which holds the bundle library.skills: pass {run / 'library.skills'}",
    ),
    (
      ["train", "--resume", str(run / "checkpoints")],
      f"{run / 'checkpoints'} is inside the run directory {run}: pass --resume {run}",
    ),
    (
      ["train", "--resume", str(run / "library.skills")],
      f"{run / 'library.skills'} is inside the run directory {run}: pass --resume {run}",
    ),
  ]
  for argv, message in cases:
    assert _one_line_error(capsys, argv, tmp_path, monkeypatch) == message


def test_without_gl_a_command_line_error_comes_before_the_missing_library(capsys, tmp_path, monkeypatch):
  """On a machine without libosmesa6, `report` with no RUN said to install it, not that RUN was missing."""
  import ctypes.util

  monkeypatch.setattr(ctypes.util, "find_library", lambda name: None)
  monkeypatch.delenv("MUJOCO_GL", raising=False)
  assert _one_line_error(capsys, ["report"], tmp_path, monkeypatch) == "missing RUN (see diayn-warp report --help)"
  err = _one_line_error(capsys, ["report", "runs/x"], tmp_path, monkeypatch)
  assert err.startswith("no OSMesa library for MUJOCO_GL=osmesa: install it (Debian: apt-get install libosmesa6)"), err


def test_a_train_whose_reader_left_still_writes_its_bundle_and_report(tmp_path):
  """`diayn-warp train | head` stopped at the first print after head left (a BrokenPipeError, printed
  as an error, exit 2), before the report or even the bundle. Now the rest goes to /dev/null, the
  run finishes its files and exits 141, as a shell reports a writer whose reader went away."""
  import subprocess
  import sys

  child = f"""
import sys
from pathlib import Path
import diayn_warp.bundle, diayn_warp.train, diayn_warp.viz.report
from diayn_warp.cli import main
from diayn_warp.train.runner import RunResult

run = Path({str(tmp_path)!r})
def train(cfg, given):
  print("run:", run, flush=True)
  sys.stdin.readline()  # the reader has closed its end by now
  print("summary", flush=True)
  return RunResult(run, {{"env_steps": 800}}, False, run / "step_1.pt")
diayn_warp.train.train = train
diayn_warp.bundle.export = lambda src, out: (run / "bundle").write_text("b") and out
diayn_warp.viz.report.report = lambda cfg: (run / "report").write_text("r")
sys.exit(main(["train", "--device", "cpu"]))
"""
  proc = subprocess.Popen(
    [sys.executable, "-c", child], stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE
  )
  assert proc.stdout.readline() == f"run: {tmp_path}\n".encode()
  proc.stdout.close()  # what head does after its lines
  proc.stdin.write(b"go\n")
  proc.stdin.close()
  assert proc.wait(timeout=300) == 141
  assert proc.stderr.read().decode().strip() == ""
  assert (tmp_path / "bundle").read_text() == "b" and (tmp_path / "report").read_text() == "r"


def test_moving_the_presets_worlds_alone_warns_of_the_update_to_data_ratio(caplog, monkeypatch):
  """--preset locomotion --worlds 1024 keeps 32 updates per collected batch: one per 32 env steps
  against the measured one per 128, said in one warning naming --updates-per-iteration 8; giving
  the updates too, or leaving the worlds, warns of nothing."""
  import logging

  from diayn_warp import cli

  monkeypatch.setattr(cli, "_dispatch", lambda config, given: None)
  base = ["train", "--env", "half_cheetah", "--preset", "locomotion"]
  for extra, expected in (
    (
      ["--worlds", "1024"],
      [
        "--worlds 1024 under --preset locomotion keeps its 32 updates per collected batch: one update per 32 env "
        "steps, where the preset was measured at one per 128; --updates-per-iteration 8 keeps that ratio"
      ],
    ),
    (["--worlds", "1024", "--updates-per-iteration", "8"], []),
    ([], []),
  ):
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="diayn_warp.cli"):
      assert main([*base, *extra]) == 0
    assert [r.getMessage() for r in caplog.records if r.name == "diayn_warp.cli"] == expected


def test_the_locomotion_preset_is_what_the_other_flags_are_read_over(capsys, monkeypatch):
  """--preset locomotion starts half_cheetah and ant from the study's settings; a flag given wins, a switch
  turned off at its plain default included; where the preset was not measured, or off CUDA, the
  command is one line naming the fix."""
  from diayn_warp import cli
  from diayn_warp.train.config import LOCOMOTION, TrainConfig

  seen = []
  monkeypatch.setattr(cli, "_dispatch", lambda config, given: seen.append(config))
  assert main(["train", "--env", "half_cheetah", "--preset", "locomotion"]) == 0
  cfg = seen[-1]
  settings = LOCOMOTION["half_cheetah"]
  assert (cfg.worlds, cfg.updates_per_iteration, cfg.batch_size, cfg.buffer_size) == (4096, 32, 8192, 4_000_000)
  assert (cfg.compile_update, cfg.bf16, cfg.cublaslt, cfg.sac.autotune_alpha, cfg.sac.critic_layer_norm) == (True,) * 5
  assert (cfg.disc.input, cfg.disc.indices) == (settings["disc.input"], settings["disc.indices"]) == ("indices", (8,))
  assert (cfg.disc.noise, cfg.disc.noise_decay, cfg.disc.noise_final) == (0.6, (10_000_000, 16_000_000), 0.15)
  assert (
    main(["train", "--env", "half_cheetah", "--preset", "locomotion", "--worlds", "1024", "--no-compile-update"]) == 0
  )
  assert (seen[-1].worlds, seen[-1].compile_update, seen[-1].bf16) == (1024, False, True)
  # Another discriminator input drops the preset's indices and its channel (they are in the x-velocity's
  # units); a noise given beside it stays.
  assert main(["train", "--env", "half_cheetah", "--preset", "locomotion", "--disc.input", "obs"]) == 0
  dropped = (seen[-1].disc.input, seen[-1].disc.indices, seen[-1].disc.noise, seen[-1].disc.noise_decay)
  assert dropped == ("obs", (), 0.0, None) and seen[-1].disc.noise_final == 0.0
  assert seen[-1].sac.critic_layer_norm and seen[-1].worlds == 4096  # the rest of the preset stays
  argv = ["train", "--env", "half_cheetah", "--preset", "locomotion", "--disc.input", "xy", "--disc.noise", "2.5"]
  assert main(argv) == 0
  assert (seen[-1].disc.input, seen[-1].disc.indices, seen[-1].disc.noise, seen[-1].disc.noise_decay) == (
    "xy",
    (),
    2.5,
    None,
  )
  # Dropping the decay drops the floor it ended at: the channel is then the fixed --disc.noise.
  argv = ["train", "--env", "half_cheetah", "--preset", "locomotion", "--disc.noise-decay", "None"]
  assert main([*argv, "--disc.noise", "0"]) == 0
  assert (seen[-1].disc.noise, seen[-1].disc.noise_decay, seen[-1].disc.noise_final) == (0.0, None, 0.0)
  assert main(argv) == 0 and (seen[-1].disc.noise, seen[-1].disc.noise_final) == (0.6, 0.0)
  assert main(["train", "--env", "ant", "--preset", "locomotion", "--disc.indices", "13"]) == 0
  assert (seen[-1].disc.indices, seen[-1].disc.noise, seen[-1].disc.noise_decay) == (
    (13,),
    0.2,
    (25_000_000, 40_000_000),
  )
  assert main(["train", "--env", "half_cheetah"]) == 0
  assert (seen[-1].preset, seen[-1].worlds, seen[-1].compile_update, seen[-1].disc.input) == (
    "none",
    None,
    False,
    "obs",
  )
  capsys.readouterr()
  assert main(["train", "--env", "ant", "--preset", "locomotion"]) == 0
  assert (seen[-1].skills, seen[-1].worlds, seen[-1].disc.indices, seen[-1].sac.critic_layer_norm) == (
    20,
    4096,
    (13, 14),
    True,
  )
  assert (seen[-1].disc.noise, seen[-1].checkpoint_interval) == (0.2, 20_000_000)
  assert main(["train", "--env", "ant", "--preset", "locomotion", "--skills", "10"]) == 0 and seen[-1].skills == 10
  capsys.readouterr()
  assert main(["train", "--env", "hopper", "--preset", "locomotion"]) == 2
  assert capsys.readouterr().err.strip() == (
    "diayn-warp: error: --preset locomotion is measured on half_cheetah, ant only (not hopper): drop it"
  )
  with pytest.raises(ValueError, match="--preset locomotion is for a CUDA device"):
    TrainConfig(env="half_cheetah", preset="locomotion", device="cpu").preset_start().resolved()
