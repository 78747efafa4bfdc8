"""The tree passes `ruff format --check` and `ruff check` (pyproject.toml's settings), so the test command lints too."""

import pathlib
import shutil
import subprocess

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("command", [["format", "--check"], ["check"]], ids=["format", "check"])
def test_the_tree_is_ruff_clean(command):
  ruff = shutil.which("ruff") or pytest.fail("ruff is not installed: pip install -e '.[test]' installs it")
  done = subprocess.run([ruff, *command, "."], cwd=ROOT, capture_output=True, text=True, check=False)
  assert done.returncode == 0, f"ruff {' '.join(command)} .:\n{done.stdout}{done.stderr}"
