"""torch's CPU threads beside Warp's single-threaded CPU kernels: 1 unless told otherwise."""

import pytest
import torch

from diayn_warp import cpu_threads
from tests.cli_errors import one_line_error


def test_a_cpu_run_uses_one_torch_thread_unless_told_otherwise(monkeypatch):
  monkeypatch.delenv(cpu_threads.ENV_VAR, raising=False)
  assert cpu_threads.torch_threads() == 1
  assert cpu_threads.torch_threads(3) == 3
  monkeypatch.setenv(cpu_threads.ENV_VAR, "2")
  assert cpu_threads.torch_threads() == 2
  assert cpu_threads.torch_threads(1) == 1  # the flag wins over the environment
  before = torch.get_num_threads()
  try:
    assert cpu_threads.use_for("cuda:0") is None and torch.get_num_threads() == before  # GPU runs keep torch's
    assert cpu_threads.use_for("cpu") == 2 and torch.get_num_threads() == 2
    monkeypatch.delenv(cpu_threads.ENV_VAR)
    assert cpu_threads.use_for("cpu") == 1 and torch.get_num_threads() == 1
  finally:
    torch.set_num_threads(before)


def test_the_test_session_runs_with_the_commands_thread_count():
  assert torch.get_num_threads() == cpu_threads.torch_threads()


@pytest.mark.parametrize("value", ["0", "two", "-1"])
def test_a_bad_thread_count_in_the_environment_is_one_line(value, capsys, tmp_path, monkeypatch):
  monkeypatch.setenv(cpu_threads.ENV_VAR, value)
  before = torch.get_num_threads()
  err = one_line_error(
    capsys, ["best-skill", "--device", "cpu", "--task", "point_nav_x", "none.skills"], tmp_path, monkeypatch
  )
  assert err == f"{cpu_threads.ENV_VAR}={value!r}: set it to an integer >= 1 (torch's CPU threads), or unset it for 1"
  assert torch.get_num_threads() == before


def test_a_bad_torch_threads_flag_is_one_line(capsys, tmp_path, monkeypatch):
  err = one_line_error(capsys, ["train", "--device", "cpu", "--torch-threads", "0"], tmp_path, monkeypatch)
  assert err == "--torch-threads must be >= 1 (got 0)"


def test_a_cpu_training_run_sets_its_torch_threads(tmp_path):
  from diayn_warp.train.runner import Runner
  from tests.run_configs import small_run_config, tiny_disc, tiny_sac

  before = torch.get_num_threads()
  try:
    runner = Runner(
      small_run_config(tmp_path, run_name="t2", skills=2, steps=64, torch_threads=2, sac=tiny_sac(), disc=tiny_disc())
    )
    assert torch.get_num_threads() == 2 and runner.cfg.torch_threads == 2
    runner._lock.release()
  finally:
    torch.set_num_threads(before)
