"""Staging folders of bundle exports (`.export-*`, beside the bundle): locked while in use, so that a
later export or resume can tell one a killed process left behind from one still being written, and
remove it."""

from __future__ import annotations

import contextlib
import logging
import os
import pathlib
import re
import shutil
import tempfile
import time

from diayn_warp.atomic import writable_folder

try:
  import fcntl
except ImportError:  # Windows: no advisory locks; staging folders are left for the user
  fcntl = None

log = logging.getLogger(__name__)

PREFIX = ".export-"
LOCK = ".lock"
# A folder with no lock file is one whose process died between making it and locking it (the same
# instant), or one from a version without locks: stale once it is this old.
UNLOCKED_GRACE_S = 60.0
_NAME = re.compile(re.escape(PREFIX) + r"[A-Za-z0-9_]{8}")  # tempfile.mkdtemp's 8 random characters


@contextlib.contextmanager
def staging_folder(parent: pathlib.Path):
  """A fresh `.export-XXXXXXXX` folder in `parent`, locked while the block runs, then removed."""
  with writable_folder(parent):  # a refusal names the folder, not the temp name
    path = pathlib.Path(tempfile.mkdtemp(prefix=PREFIX, dir=parent))
  lock = None
  try:
    if fcntl is not None:
      # Locked under another name, then renamed (the lock stays with the file): a cleaner never finds
      # the lock file unlocked while this export runs.
      lock = open(path / (LOCK + ".new"), "w")
      fcntl.flock(lock, fcntl.LOCK_EX)
      os.rename(path / (LOCK + ".new"), path / LOCK)
    yield path
  finally:
    shutil.rmtree(path, ignore_errors=True)
    if lock is not None:
      lock.close()


def _in_use(folder: pathlib.Path) -> bool:
  try:
    lock = open(folder / LOCK)
  except FileNotFoundError:
    return time.time() - folder.stat().st_mtime < UNLOCKED_GRACE_S
  with lock:
    try:
      fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
      return True
    return False  # the lock is dropped when the file closes


def remove_stale(parent: pathlib.Path, known: tuple[str, ...]) -> list[pathlib.Path]:
  """Remove the staging folders in `parent` that no live export holds; returns them. Only folders of
  exactly the staging layout (a lock file and a `bundle` folder of `known` files) are removed: a
  user's folder that happens to match the name is left alone."""
  if fcntl is None or not parent.is_dir():
    return []
  removed = []
  for folder in sorted(parent.glob(PREFIX + "*")):
    if not _NAME.fullmatch(folder.name) or folder.is_symlink() or not folder.is_dir():
      continue
    bundle = folder / "bundle"
    if not set(os.listdir(folder)) <= {LOCK, "bundle"}:
      continue
    if bundle.exists() and (bundle.is_symlink() or not set(os.listdir(bundle)) <= set(known)):
      continue
    try:
      if _in_use(folder):
        continue
    except OSError:  # removed meanwhile, or unreadable: not ours to judge
      continue
    shutil.rmtree(folder, ignore_errors=True)
    removed.append(folder)
    log.info("removed %s, the staging folder of an export that did not finish", folder)
  return removed
