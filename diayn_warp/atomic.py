"""Atomic file writes: write a temp file beside the target, fsync, then rename over it."""

from __future__ import annotations

import contextlib
import os
import pathlib
import tempfile

# mkstemp creates 0600 files; a finished file gets the mode a plain open() would have given it.
_UMASK = os.umask(0)
os.umask(_UMASK)
FILE_MODE = 0o666 & ~_UMASK


@contextlib.contextmanager
def writable_folder(folder: pathlib.Path):
  """Errors of making `folder` or a temp file in it name the folder the user chose, not the temp file."""
  try:
    yield
  except OSError as exc:
    raise OSError(exc.errno, exc.strerror, str(folder)) from None


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike):
  """Yield a temp path in the target's folder; on success it replaces `path` in one rename."""
  path = pathlib.Path(path)
  with writable_folder(path.parent):
    path.parent.mkdir(parents=True, exist_ok=True)
    # The temp name keeps the target suffix: writers such as ffmpeg pick the format from it.
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=f".tmp{path.suffix}", dir=path.parent)
  os.close(fd)
  try:
    yield pathlib.Path(tmp)
    with open(tmp, "rb+") as f:
      os.fsync(f.fileno())
    os.chmod(tmp, FILE_MODE)
    os.replace(tmp, path)
  except BaseException:
    with contextlib.suppress(FileNotFoundError):
      os.unlink(tmp)
    raise


def write_text(path: str | os.PathLike, text: str) -> None:
  with atomic_path(path) as tmp:
    tmp.write_text(text)
