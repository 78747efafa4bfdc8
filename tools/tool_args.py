"""The tools' argument parser (argparse, with its usage-and-error pair as one line naming the help),
and the difference the parity checks compare.

Plain argparse and torch, nothing of ours. The tools themselves import diayn_warp (checks, sim,
train) and run against their own tree's package: a baseline tree is timed with its own tools."""

import argparse
import os
import sys


class ArgumentParser(argparse.ArgumentParser):
  def __init__(self, *args, **kwargs):
    super().__init__(*args, allow_abbrev=False, **kwargs)  # as diayn-warp's CLI: no `--upd` for `--updates`

  def error(self, message: str):
    print(f"{self.prog}: error: {message} (see {self._help_command()})", file=sys.stderr)
    sys.exit(2)

  def _help_command(self) -> str:
    """The help as the user can run it: `python tools/bench_train.py --help`, the path they ran."""
    script = sys.argv[0] if sys.argv else ""
    if script.endswith(".py") and os.path.basename(script) == self.prog:
      return f"python {script} --help"
    return f"{self.prog} --help"


def largest_magnitude(t) -> float:
  """max |t| over a tensor; inf where it holds a NaN or inf (max() would skip a NaN, and a check
  would pass on a broken run)."""
  import torch

  magnitude = t.detach().float().abs()  # a parameter: float() of one that requires grad warns
  return float(torch.nan_to_num(magnitude, nan=float("inf")).max()) if magnitude.numel() else 0.0


def largest_difference(a, b) -> float:
  """max |a - b| over two tensors, NaN and inf counted as inf (largest_magnitude)."""
  return largest_magnitude(a.float() - b.float())
