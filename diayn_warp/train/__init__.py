"""Training: config, runner (the loop), evaluation, logging and checkpoints."""

from diayn_warp.train.config import TrainConfig
from diayn_warp.train.runner import Runner, RunResult, train

__all__ = ["RunResult", "Runner", "TrainConfig", "train"]
