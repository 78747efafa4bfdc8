"""The benchmark tools' own logic (their GPU measurements run on the GPU machine, not here)."""

import sys
from pathlib import Path
from types import SimpleNamespace

import pytest
from torch.autograd import DeviceType

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
from profile_update import gpu_kernel_totals, inductor_settings  # noqa: E402


def test_profile_counts_triton_kernels_and_leaves_out_annotated_ranges():
  """Inductor wraps each Triton launch in a CPU range named like the kernel, and a record_function
  range (Optimizer.step) also shows on the GPU timeline: the first is busy time, the second not."""
  triton = "triton_red_fused_add_mul_sum_0"

  def event(key, device, us, annotation=False):
    return SimpleNamespace(
      key=key, device_type=device, count=2, self_device_time_total=us, is_user_annotation=annotation
    )

  events = [
    event(triton, DeviceType.CPU, 0.0),  # the launch's CPU range
    event(triton, DeviceType.CUDA, 120.0),  # the kernel itself
    event("Optimizer.step#FlatAdam.step", DeviceType.CPU, 0.0),
    event("Optimizer.step#FlatAdam.step", DeviceType.CUDA, 300.0, annotation=True),
    event("nvjet_sm90_tst_128x128_64x6", DeviceType.CUDA, 40.0),
    event("aten::mm", DeviceType.CPU, 40.0),
  ]
  assert gpu_kernel_totals(events) == {triton: [2, 120.0], "nvjet_sm90_tst_128x128_64x6": [2, 40.0]}


def test_profile_without_annotation_marks_matches_ranges_by_name_but_keeps_triton():
  """Torch builds whose events carry no is_user_annotation: a GPU event named like a CPU range is a
  range, except inductor's Triton kernels."""
  triton = "triton_poi_fused_relu_3"

  def event(key, device, us):
    return SimpleNamespace(key=key, device_type=device, count=1, self_device_time_total=us)

  events = [
    event(triton, DeviceType.CPU, 0.0),
    event(triton, DeviceType.CUDA, 9.0),
    event("Optimizer.step#FlatAdam.step", DeviceType.CPU, 0.0),
    event("Optimizer.step#FlatAdam.step", DeviceType.CUDA, 300.0),
  ]
  assert gpu_kernel_totals(events) == {triton: [1, 9.0]}


def test_inductor_settings_take_literals_of_each_settings_type_and_name_the_wrong_ones():
  import pytest

  assert inductor_settings(["combo_kernels=True", "max_autotune_gemm=False", "inductor_default_autotune_rep=50"]) == {
    "combo_kernels": True,
    "max_autotune_gemm": False,
    "inductor_default_autotune_rep": 50,
  }
  for pair, message in (
    ("no_such_setting=1", "a torch._inductor.config setting"),
    ("combo_kernels", "KEY=VALUE"),
    ("combo_kernels=yes", "combo_kernels takes a bool"),
    ("combo_kernels=1", "takes a bool"),
  ):
    with pytest.raises(ValueError, match=message):
      inductor_settings([pair])


def test_update_timeline_pairs_each_parts_marks_on_its_stream_and_names_the_streams():
  """Marks come in (start, end) pairs per part and stream; the table gives median microseconds from
  the update's first mark, sorted by start, with the capturing stream called main and the others numbered as they first appear."""
  from update_timeline import UpdateTimeline

  timeline = UpdateTimeline.__new__(UpdateTimeline)
  main, disc, actor = 11, 22, 33
  timeline._main = main
  timeline.marks = [
    ("update", main),
    ("disc", disc),
    ("critic_q", main),
    ("disc", disc),
    ("reward kernel", disc),
    ("critic_q", main),
    ("reward kernel", disc),
    ("actor", actor),
    ("actor", actor),
    ("update", main),
  ]
  # Two replays in nanoseconds from an arbitrary clock origin; the second 2 us slower throughout.
  first = [1_000, 2_000, 2_500, 9_000, 9_500, 12_000, 13_000, 3_000, 20_000, 30_000]
  second = [50_000 + t + (2_000 if i else 0) for i, t in enumerate(first)]
  third = [90_000 + t for t in first]
  rows = timeline.table([first, second, third])
  as_tuples = [(r["name"], r["stream"], r["start_us"], r["end_us"]) for r in rows]
  assert as_tuples == [
    ("update", "main", 0.0, 29.0),
    ("disc", "side 1", 1.0, 8.0),
    ("critic_q", "main", 1.5, 11.0),
    ("actor", "side 2", 2.0, 19.0),
    ("reward kernel", "side 1", 8.5, 12.0),
  ]


def test_stream_priorities_name_a_stream_of_the_update_and_an_int():
  import pytest
  from profile_update import stream_priorities

  assert stream_priorities(["main=-1", "actor=-2", "main=0"]) == {"main": 0, "actor": -2}
  for pair in ("critic=-1", "main", "main=high", "=1"):
    with pytest.raises(ValueError, match="expected STREAM=INT with STREAM one of main, actor, disc, target"):
      stream_priorities([pair])


def test_growth_per_world_cancels_fixed_costs_and_the_replay():
  from bench_train import growth_per_world

  fixed, per_world = 900 * 2**20, 46 * 1024  # bytes
  records = [
    {"worlds": n, "replay_bytes": 400 * n, "live_bytes": fixed + per_world * n + 400 * n} for n in (16384, 4096)
  ]
  records.append({"worlds": 64})  # a CPU record: no live bytes, left out
  assert growth_per_world(records) == [(4096, 16384, per_world)]
  assert growth_per_world(records[:1]) == []


def test_tool_errors_are_one_line_naming_the_help(capsys):
  import pytest
  from tool_args import ArgumentParser

  parser = ArgumentParser(prog="bench_train.py")
  parser.add_argument("--worlds", type=int)
  for argv, message in (
    (["--worlds", "x"], "argument --worlds: invalid int value: 'x'"),
    (["--wrolds", "3"], "unrecognized arguments: --wrolds 3"),
    (["--world", "3"], "unrecognized arguments: --world 3"),
  ):  # no abbreviations
    with pytest.raises(SystemExit) as exited:
      parser.parse_args(argv)
    assert exited.value.code == 2
    assert capsys.readouterr().err.splitlines() == [f"bench_train.py: error: {message} (see bench_train.py --help)"]


def test_tool_errors_point_to_the_help_as_the_script_was_run(capsys, monkeypatch):
  import pytest
  from tool_args import ArgumentParser

  monkeypatch.setattr(sys, "argv", ["tools/bench_train.py", "--worlds", "x"])
  parser = ArgumentParser()
  parser.add_argument("--worlds", type=int)
  with pytest.raises(SystemExit):
    parser.parse_args()
  assert capsys.readouterr().err.splitlines() == [
    "bench_train.py: error: argument --worlds: invalid int value: 'x' (see python tools/bench_train.py --help)"
  ]


def test_the_tools_refuse_a_bad_out_path_and_hidden_width_before_measuring(tmp_path, capsys):
  import pytest
  import tool_args
  from bench_train import check_train_config

  (tmp_path / "afile").write_text("")
  parser = tool_args.ArgumentParser(prog="bench_train.py")
  base = dict(
    env="point_nav", skills=4, batch=64, hidden=[16], update_order="simultaneous", cublaslt=False, device="cpu"
  )
  for changes, message in (
    (
      {"out": str(tmp_path / "afile" / "x.jsonl")},
      f"--out {tmp_path / 'afile' / 'x.jsonl'}: {tmp_path / 'afile'} is a file",
    ),
    ({"out": None, "hidden": [16, 0]}, "--hidden needs positive widths (got 16 0)"),
    ({"out": None, "batch": 0}, "--batch must be >= 1 (got 0)"),  # its own flag, not the config's --batch-size
  ):
    with pytest.raises(SystemExit) as exit_:
      check_train_config(parser, SimpleNamespace(**{**base, **changes}), [4])
    assert exit_.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"bench_train.py: error: {message}") and len(err.splitlines()) == 1, err
  check_train_config(parser, SimpleNamespace(**base, out=str(tmp_path / "ok.jsonl")), [4])  # passes


def test_an_out_file_is_probed_before_measuring_and_its_folder_made(tmp_path, capsys):
  import pathlib

  import pytest
  import tool_args
  from bench_train import check_train_config

  parser = tool_args.ArgumentParser(prog="bench_train.py")
  base = dict(
    env="point_nav", skills=4, batch=64, hidden=[16], update_order="simultaneous", cublaslt=False, device="cpu"
  )
  new = tmp_path / "new" / "x.jsonl"  # its folder did not exist: results were lost after the measurements
  check_train_config(parser, SimpleNamespace(**base, out=str(new)), [4])
  assert new.parent.is_dir() and not new.exists()  # the probe leaves no file behind
  if pathlib.Path("/proc/self").is_dir():  # Linux: /proc takes no new files, not even root's
    with pytest.raises(SystemExit) as exit_:
      check_train_config(parser, SimpleNamespace(**base, out="/proc/x.jsonl"), [4])
    assert exit_.value.code == 2
    assert capsys.readouterr().err.startswith("bench_train.py: error: --out /proc/x.jsonl: cannot write it (")


def test_parity_differences_count_a_nan_as_the_largest():
  """max() skipped NaN: a check whose runs both produced NaN observations passed."""
  import torch
  from tool_args import largest_difference

  a = torch.tensor([1.0, 2.0, 3.0])
  assert largest_difference(a, a + 0.5) == 0.5
  assert largest_difference(a, torch.tensor([1.0, float("nan"), 3.0])) == float("inf")
  assert largest_difference(torch.tensor([float("nan")]), torch.tensor([float("nan")])) == float("inf")
  assert max(0.0, largest_difference(a, torch.tensor([float("nan"), 2.0, 3.0]))) == float("inf")


def test_bench_fills_the_replay_to_a_batch_before_timing_training(tmp_path):
  """With fewer rows than one batch, Runner.update does nothing: "end-to-end training" timed collection alone."""
  from bench_train import fill_replay, make_runner

  args = SimpleNamespace(
    env="point_nav", skills=4, batch=100, hidden=[16], update_order="simultaneous", cublaslt=False, device="cpu"
  )
  runner = make_runner(args, 8, str(tmp_path))
  fill_replay(runner, args.batch)
  assert runner.replay.size >= 100
  before = runner.updates
  runner.collect()
  runner.update()
  assert runner.updates > before


def test_collection_kernels_are_split_by_the_first_stage_that_launches_them():
  """Bare physics' kernel names are the physics in every stage, the env step's others its own
  kernels, the collection's others its own; per env step, over the profiled steps."""
  from profile_collection import split_by_stage

  totals = {
    "bare physics": {"solver": [40, 3000.0], "collision": [20, 1000.0]},
    "env step": {"solver": [40, 3100.0], "collision": [20, 1000.0], "observe": [40, 320.0]},
    "collection": {"solver": [44, 3200.0], "collision": [20, 1000.0], "observe": [40, 300.0], "gemm": [60, 1200.0],
                   "tanh": [40, 40.0]},
  }  # fmt: skip
  parts = split_by_stage(totals, steps=20)
  assert list(parts["bare physics"]) == ["physics"]
  assert parts["env step"]["env kernels"]["kernels"] == 2.0 and parts["env step"]["env kernels"]["busy_us"] == 16.0
  own = parts["collection"]["collection's own"]
  assert own["kernels"] == 5.0 and own["busy_us"] == 62.0
  assert [row["name"] for row in own["rows"]] == ["gemm", "tanh"]  # the longest first
  assert parts["collection"]["physics"]["kernels"] == 3.2 and parts["collection"]["physics"]["busy_us"] == 210.0


def test_collection_profile_runs_each_stage_on_the_cpu():
  """On the CPU the three stages run eagerly (aten ops profiled, no graph timings); the collection's own
  ops are the actor's products, among others."""
  from profile_collection import profile_collection

  args = SimpleNamespace(
    env="point_nav",
    skills=4,
    batch=1,
    hidden=[16],
    update_order="simultaneous",
    cublaslt=False,
    device="cpu",
    worlds=4,
    steps=2,
    warmup=1,
  )
  r = profile_collection(args)
  own = r["kernels"]["collection"]["collection's own"]
  assert "aten::addmm" in {row["name"] for row in own["rows"]}
  assert own["kernels"] > 10 and "us_per_step" not in r


@pytest.mark.parametrize("n_step", [1, 3])
def test_check_update_passes_the_update_and_catches_metric_sums_that_read_too_early(monkeypatch, n_step):
  """check_update's comparison on the CPU (eager, one stream): the update as trained matches the
  single-stream recomputation, with n-step targets too; sums that add the previous update's critic
  loss (what a read racing ahead of its writer returns) fail it."""
  from types import SimpleNamespace as Args

  import check_update
  import torch

  from diayn_warp.diayn.update import UpdateSchedule

  args = Args(
    device="cpu",
    updates=3,
    batch=64,
    skills=4,
    obs_dim=5,
    act_dim=2,
    hidden=[16],
    seed=0,
    normalize_obs=False,
    critic_layer_norm=False,
    n_step=n_step,
  )
  batches = check_update.make_batches(args, args.updates)
  assert ("later_valid" in batches[0]) == (n_step > 1)
  mode = check_update.Mode.parse("fp32-eager-cublas-simultaneous")
  assert check_update.check_mode(args, mode, batches)
  run = UpdateSchedule.run
  previous = {}

  def stale_critic_loss(self, agent, batch, update_discriminator=True, sums=None):
    metrics = run(self, agent, batch, update_discriminator, None)
    if sums is not None:
      stale = {**metrics, "loss/critic": previous.get("loss/critic", torch.zeros(()))}
      sums.add_(torch.stack([stale[key].float() for key in agent.METRICS]))
    previous.update(metrics)
    return metrics

  monkeypatch.setattr(UpdateSchedule, "run", stale_critic_loss)
  assert not check_update.check_mode(args, mode, batches)


def test_the_node_example_has_a_readme_whose_install_npm_does_not_warn_about():
  """examples/node had only a header comment, and its `npm install --onnxruntime-node-install=skip`
  made npm 11 warn about an unknown config; the variable ONNXRUNTIME_NODE_INSTALL=skip does the same."""
  node = Path(__file__).resolve().parents[1] / "examples" / "node"
  readme = (node / "README.md").read_text()
  assert (
    "    ONNXRUNTIME_NODE_INSTALL=skip npm install\n" in readme
    and "node run_skill.js BUNDLE.skills SKILL OBS.json" in readme
  )
  for text in (readme, (node / "run_skill.js").read_text()):
    assert "--onnxruntime-node-install" not in text
