"""Training: config, runner (the loop), evaluation, logging and checkpoints.

The names are imported when first used: `diayn_warp.train.config` (what the CLI parses with)
loads without torch or warp."""

import importlib

_WHERE = {
  "TrainConfig": "diayn_warp.train.config",
  "Runner": "diayn_warp.train.runner",
  "RunResult": "diayn_warp.train.runner",
  "train": "diayn_warp.train.runner",
}

__all__ = ["RunResult", "Runner", "TrainConfig", "train"]


def __getattr__(name: str):
  if name in _WHERE:
    return getattr(importlib.import_module(_WHERE[name]), name)
  raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
