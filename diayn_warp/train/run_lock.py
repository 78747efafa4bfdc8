"""One training process per run directory: a second `train` (or `--resume`) into a run that another
is writing is refused, rather than both interleaving their metrics and checkpoints."""

from __future__ import annotations

import contextlib
import os
import pathlib

import filelock

LOCK_NAME = ".train.lock"


class RunInUse(ValueError):
  pass


class RunLock:
  """An OS lock (filelock's) on RUN/.train.lock, held while the object lives (the OS drops it when
  the process ends, however it ends, so a killed run never leaves a stale lock). The file names its
  holder; one refused the lock leaves the file as it was."""

  def __init__(self, run_dir: pathlib.Path, resume: bool = False):
    """`resume`: the lock is taken to continue the run (its refusal says to wait, not to rename)."""
    self.path = pathlib.Path(run_dir) / LOCK_NAME
    run_dir.mkdir(parents=True, exist_ok=True)
    before = os.stat(self.path) if self.path.exists() else None
    self._before = (before, self._text() if before else "")  # what release(undo=True) puts back
    self._lock = filelock.FileLock(
      self.path, timeout=0, thread_local=False, preserve_lock_file=True, on_acquired=_name_the_holder
    )
    try:
      self._lock.acquire()
    except filelock.Timeout:
      holder = self._text().strip() or "another process"
      fix = "wait for it to finish, then resume it" if resume else "wait for it to finish, or pass another --run-name"
      raise RunInUse(f"{run_dir} is being written by {holder}; {fix}") from None

  def _text(self) -> str:
    with contextlib.suppress(OSError, UnicodeDecodeError):
      return self.path.read_text()
    return ""

  def __enter__(self) -> RunLock:
    return self

  def __exit__(self, *exc) -> None:
    self.release()

  def release(self, undo: bool = False) -> None:
    """Drop the lock; `undo`: and leave the lock file as it was before (a refused run changes nothing)."""
    if not self._lock.is_locked:
      return
    before, text = self._before
    try:
      if undo and before is None:
        self.path.unlink(missing_ok=True)  # while still held: no other process locks the file being removed
      elif undo:
        self.path.write_text(text)
        os.utime(self.path, ns=(before.st_atime_ns, before.st_mtime_ns))
    finally:
      self._lock.release()


def _name_the_holder(fd: int) -> None:
  """The lock file's text while a run holds it (what a refused second run quotes)."""
  os.ftruncate(fd, 0)
  os.lseek(fd, 0, os.SEEK_SET)
  os.write(fd, f"diayn-warp train (pid {os.getpid()})".encode())
