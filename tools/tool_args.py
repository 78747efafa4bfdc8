"""The tools' argument parser: argparse, with its usage-and-error pair as one line naming the help.

Plain argparse and nothing of ours, so that the tools still run against an older tree's package
(the GPU baselines put one on PYTHONPATH)."""

import argparse
import sys


class ArgumentParser(argparse.ArgumentParser):
  def __init__(self, *args, **kwargs):
    super().__init__(*args, allow_abbrev=False, **kwargs)  # as diayn-warp's CLI: no `--upd` for `--updates`

  def error(self, message: str):
    print(f"{self.prog}: error: {message} (see {self.prog} --help)", file=sys.stderr)
    sys.exit(2)
