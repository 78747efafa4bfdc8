"""Where a training run starts from, rank 0's work before anything is built: a new run's config
and directory, or a --resume's saved config, checkpoint and state, read and checked first (a
refused command changes nothing on disk)."""

from __future__ import annotations

import logging
import pathlib
from collections.abc import Collection

from diayn_warp.train import checkpoint
from diayn_warp.train.config import TrainConfig
from diayn_warp.train.distributed import Ranks
from diayn_warp.train.run_lock import RunInUse

log = logging.getLogger(__name__)


def configured(
  config: TrainConfig, given: Collection[str], ranks: Ranks
) -> tuple[TrainConfig, pathlib.Path, pathlib.Path | None, dict | None]:
  """The run's config, its directory, and the checkpoint a resume continues from with its state
  (rank 0's work)."""
  ranks.check_device(config.device)
  if config.resume is not None:
    return resumed(config, given, ranks.size)
  cfg = config.resolved()
  run_dir = pathlib.Path(cfg.out) / cfg.run_name
  if checkpoint.checkpoints(run_dir):
    raise ValueError(f"{run_dir} already holds a run; pass --resume {run_dir} to continue it, or another --run-name")
  return cfg, run_dir, None, None


def same_world_size(path: pathlib.Path, saved: int, size: int) -> None:
  """A run resumes with as many processes as it was trained with: each has its worlds, replay and streams."""
  if saved != size:
    how = "diayn-warp train --resume (one process)" if saved == 1 else f"torchrun and {saved} processes in all"
    raise ValueError(
      f"{path} was written by a run of {saved} process{'es' if saved > 1 else ''}, and this one has {size}: "
      f"resume it with {how}"
    )


def rank_states(state: dict) -> list[dict]:
  """A checkpoint's state of each rank, in rank order: the shared part and that rank's own."""
  others = state.pop("ranks", [])
  shared = {key: value for key, value in state.items() if key not in checkpoint.RANK_KEYS}
  return [state, *({**shared, **own} for own in others)]


def resumed(
  command: TrainConfig, given: Collection[str], size: int = 1
) -> tuple[TrainConfig, pathlib.Path, pathlib.Path, dict]:
  """The config a --resume command continues its run with, the run directory, the checkpoint to
  restore and its state, all read and checked before anything is built or rewritten."""
  if not command.resume.strip():  # an unset shell variable: never start a new run instead
    raise ValueError("--resume '': pass the directory of the run to continue (OUT/RUN_NAME)")
  run_dir = pathlib.Path(command.resume)
  saved, filled = TrainConfig.load(run_dir)
  resume_from = checkpoint.latest(run_dir)
  done = checkpoint.env_steps_of(resume_from)
  # Checked against --steps as given: a run's own total may be a few steps short of its last checkpoint.
  if command.steps is not None and command.steps < done:
    raise ValueError(
      f"--steps {command.steps} is fewer than the {done:,} env steps {run_dir} has run: pass more to continue "
      f"it, or export it as it is (diayn-warp export {run_dir} --out NAME.skills)"
    )
  resumed = saved.resumed_by(command, given)  # a refused command gets its error alone
  older = checkpoint.checkpoints(run_dir)[:-1]
  fix = (
    f"move it out of {resume_from.parent} to resume from {older[-1].name}, the one before it"
    if older
    else "no older checkpoint is left to resume from: start a new run"
  )
  # Read now, before the build: a truncated or empty checkpoint is refused before config.json is
  # rewritten or a TensorBoard events file started. On the host: every entry is copied into what the
  # run allocates (a saved replay loaded onto the GPU would sit beside the buffer it fills).
  state = checkpoint.load(resume_from, "cpu", checkpoint.RESUME_KEYS, fix)
  same_world_size(resume_from, int(state.get("world_size", 1)), size)  # its per-rank parts: rank_states
  if filled:  # the run may have used other values for them
    log.warning(
      "%s lacks %s (saved by an older diayn-warp): the run continues with this version's defaults",
      run_dir / "config.json",
      ", ".join(filled),
    )
  return resumed, run_dir, resume_from, state


def check_unchanged_while_building(run_dir: pathlib.Path, resume_from: pathlib.Path | None) -> None:
  """Building takes a while (kernels compile): another process may have written the run meanwhile."""
  latest = checkpoint.checkpoints(run_dir)
  if resume_from is None and latest:
    raise RunInUse(
      f"{run_dir} got a checkpoint from another process while this run was starting; pass another --run-name"
    )
  if resume_from is not None and latest and latest[-1] != resume_from:
    raise RunInUse(f"{run_dir} moved on to {latest[-1].name} while this resume was starting; resume it again")
