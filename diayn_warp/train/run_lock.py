"""One training process per run directory: a second `train` (or `--resume`) into a run that another
is writing is refused, rather than both interleaving their metrics and checkpoints."""

from __future__ import annotations

import os
import pathlib

try:
  import fcntl
except ImportError:  # Windows: no advisory locks here; runs go unguarded
  fcntl = None

LOCK_NAME = ".train.lock"


class RunInUse(ValueError):
  pass


class RunLock:
  """An advisory lock on RUN/.train.lock, held while the object lives (the OS drops it when the
  process ends, however it ends, so a killed run never leaves a stale lock)."""

  def __init__(self, run_dir: pathlib.Path, resume: bool = False):
    """`resume`: the lock is taken to continue the run (its refusal says to wait, not to rename)."""
    self.path = pathlib.Path(run_dir) / LOCK_NAME
    self._file = None
    if fcntl is None:
      return
    run_dir.mkdir(parents=True, exist_ok=True)
    before = os.stat(self.path) if self.path.exists() else None
    f = open(self.path, "a+")
    try:
      fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
      f.seek(0)
      holder = f.read().strip() or "another process"
      f.close()
      fix = "wait for it to finish, then resume it" if resume else "wait for it to finish, or pass another --run-name"
      raise RunInUse(f"{run_dir} is being written by {holder}; {fix}") from None
    f.seek(0)
    self._before = (before, f.read())  # what release(undo=True) puts back
    f.seek(0)
    f.truncate()
    f.write(f"diayn-warp train (pid {os.getpid()})")
    f.flush()
    self._file = f

  def __enter__(self) -> RunLock:
    return self

  def __exit__(self, *exc) -> None:
    self.release()

  def release(self, undo: bool = False) -> None:
    """Drop the lock; `undo`: and leave the lock file as it was before (a refused run changes nothing)."""
    if self._file is None:
      return
    before, text = self._before
    if undo and before is None:
      self.path.unlink(missing_ok=True)
    elif undo:
      self._file.seek(0)
      self._file.truncate()
      self._file.write(text)
      self._file.flush()
      os.utime(self.path, ns=(before.st_atime_ns, before.st_mtime_ns))
    self._file.close()  # closing drops the lock
    self._file = None
