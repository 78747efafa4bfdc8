"""Checkpoints: networks, optimizers, RNG states, sim state and (optionally) the replay buffer.

Everything is stored as tensors and plain containers so `torch.load(weights_only=True)` reads it.
"""

from __future__ import annotations

import logging
import pathlib
import pickle
import re
import threading

import numpy as np
import torch

from diayn_warp.atomic import atomic_path
from diayn_warp.checks import one_line

log = logging.getLogger(__name__)
_NAME = re.compile(r"step_(\d+)\.pt$")


def numpy_rng_state() -> dict:
  name, keys, pos, has_gauss, cached = np.random.get_state()
  return {
    "name": name,
    "keys": torch.from_numpy(keys.astype(np.int64)),
    "pos": pos,
    "has_gauss": has_gauss,
    "cached": cached,
  }


def set_numpy_rng_state(state: dict) -> None:
  keys = state["keys"].cpu().numpy().astype(np.uint32)
  np.random.set_state((state["name"], keys, state["pos"], state["has_gauss"], state["cached"]))


def torch_rng_state() -> dict:
  state = {"cpu": torch.get_rng_state()}
  if torch.cuda.is_available():
    state["cuda"] = torch.cuda.get_rng_state_all()
  return state


def set_torch_rng_state(state: dict) -> None:
  # A checkpoint loaded with map_location="cuda" moves these byte tensors to the GPU; the setters
  # take CPU tensors only.
  torch.set_rng_state(state["cpu"].cpu())
  if "cuda" in state and torch.cuda.is_available():
    # One state per GPU the saving process saw; a machine with fewer takes the first ones.
    torch.cuda.set_rng_state_all([s.cpu() for s in state["cuda"][: torch.cuda.device_count()]])


def path_of(run_dir: pathlib.Path, env_steps: int) -> pathlib.Path:
  return pathlib.Path(run_dir) / "checkpoints" / f"step_{env_steps:012d}.pt"


class _WriteErrors:
  """A file torch.save writes through, keeping the OSError of a failed write: torch reports one (a full
  disk) as a RuntimeError about stream positions, naming neither the file nor the cause."""

  def __init__(self, f):
    self.f, self.error = f, None

  def write(self, data) -> int:
    try:
      return self.f.write(data)
    except OSError as exc:
      self.error = exc
      raise

  def flush(self) -> None:
    self.f.flush()


def save(run_dir: pathlib.Path, env_steps: int, state: dict, keep: int) -> pathlib.Path:
  path = path_of(run_dir, env_steps)
  with atomic_path(path) as tmp, open(tmp, "wb") as f:
    out = _WriteErrors(f)
    try:
      torch.save(state, out)
    except RuntimeError:
      if out.error is None:
        raise
      raise out.error from None  # atomic_path names the checkpoint
  for old in checkpoints(run_dir)[:-keep]:
    old.unlink(missing_ok=True)
  return path


def host_copy(state):
  """`state` with every tensor copied to the host: a snapshot the run may go on changing beside."""
  if isinstance(state, torch.Tensor):
    return state.detach().to("cpu", copy=True)
  if isinstance(state, dict):
    return {key: host_copy(value) for key, value in state.items()}
  if isinstance(state, (list, tuple)):
    return type(state)(host_copy(value) for value in state)
  return state


class BackgroundSaver:
  """Writes checkpoints on a thread, one at a time, so the training loop goes on meanwhile (a
  replay of 1M rows took ~3 s to write on the GPU machine). The states it gets must be host copies
  (host_copy). A save waits for the one before it; a failed one raises at the next save or wait.
  The thread is not a daemon: a process that ends mid-write still finishes the file."""

  def __init__(self):
    self._thread: threading.Thread | None = None
    self._error: BaseException | None = None

  def submit(self, run_dir: pathlib.Path, env_steps: int, state: dict, keep: int) -> pathlib.Path:
    self.wait()

    def write():
      try:
        save(run_dir, env_steps, state, keep)
      except BaseException as exc:  # noqa: BLE001 - handed to the training thread by wait()
        self._error = exc

    self._thread = threading.Thread(target=write, name=f"checkpoint {env_steps}")
    self._thread.start()
    return path_of(run_dir, env_steps)

  def wait(self, reraise: bool = True) -> None:
    """Return once the last checkpoint submitted is on disk; raise what stopped it from being written
    (with reraise False, log it: an error already on its way out stays the one raised)."""
    if self._thread is not None:
      self._thread.join()
      self._thread = None
    error, self._error = self._error, None
    if error is not None and reraise:
      raise error
    if error is not None:
      log.warning("a checkpoint could not be written: %s", one_line(error))


def remove_unfinished(run_dir: pathlib.Path) -> list[pathlib.Path]:
  """Delete the temp files of saves a killed run left half-written (atomic_path's hidden
  .step_*.tmp.pt; with --save-buffer each can be the size of the replay). Call it holding the run's
  lock, so that no other process is saving into the folder."""
  unfinished = sorted((pathlib.Path(run_dir) / "checkpoints").glob(".step_*.tmp.pt"))
  for path in unfinished:
    path.unlink(missing_ok=True)
  return unfinished


def checkpoints(run_dir: pathlib.Path) -> list[pathlib.Path]:
  folder = pathlib.Path(run_dir) / "checkpoints"
  found = [p for p in folder.glob("step_*.pt") if _NAME.search(p.name)]
  return sorted(found, key=env_steps_of)


def latest(run_dir: pathlib.Path, purpose: str = "resume") -> pathlib.Path:
  found = checkpoints(run_dir)
  if not found:
    raise FileNotFoundError(f"no checkpoint in {pathlib.Path(run_dir) / 'checkpoints'}; nothing to {purpose}")
  return found[-1]


# What an export reads from a checkpoint, and what a resume reads besides (Runner.state_dict writes all).
EXPORT_KEYS = ("config", "env_info", "agent", "env_steps", "updates")
RESUME_KEYS = (*EXPORT_KEYS, "optimizers", "rng", "env", "skills", "metric_sums", "random_until", "updates_from")
# What each process of a distributed run has of its own: rank 0's at the top level, as a
# single-process run's, and the other ranks' in the list under "ranks" (world_size: how many).
RANK_KEYS = ("rng", "env", "skills", "acting", "metric_sums", "replay")


def env_steps_of(path: pathlib.Path) -> int:
  """The env steps a checkpoint holds, from its name (save writes step_{env_steps}.pt)."""
  return int(_NAME.search(pathlib.Path(path).name).group(1))


def load(
  path: pathlib.Path,
  device,
  needs: tuple[str, ...] = EXPORT_KEYS,
  fix: str = "pass a step_*.pt file written by diayn-warp train",
) -> dict:
  """A checkpoint written by diayn-warp train, with the entries `needs` names; `fix` ends the error
  an unreadable one gets."""
  try:
    state = torch.load(path, map_location=device, weights_only=True)
  except Exception as exc:  # corrupted or foreign file
    raise ValueError(f"cannot read checkpoint {path} ({_unreadable(exc)}); {fix}") from None
  missing = [key for key in needs if not isinstance(state, dict) or key not in state]
  if missing:
    raise ValueError(f"{path} is not a diayn-warp training checkpoint (no {', '.join(missing)}); {fix}")
  return state


def _unreadable(exc: Exception) -> str:
  if isinstance(exc, pickle.UnpicklingError):  # torch's text is advice on weights_only, which never applies here
    return "not a torch checkpoint of tensors and plain containers"
  if isinstance(exc, EOFError):
    return "the file is empty or cut short"
  return f"{type(exc).__name__}: {one_line(exc, 200)}"
