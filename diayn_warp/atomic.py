"""Atomic file writes: write a temp file beside the target, fsync, then rename over it."""

from __future__ import annotations

import contextlib
import errno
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


NAME_MAX = 255  # bytes in one file name, on Linux's and macOS's file systems


def hidden_name(path: pathlib.Path, tail: str, reserve: int = 0) -> str:
  """`.NAME` + tail for a file beside `path`, NAME cut so that it and `reserve` more bytes fit in one
  file name: a target whose name is near the limit can still be written."""
  name, room = path.name, NAME_MAX - len(os.fsencode("." + tail)) - reserve
  while name and len(os.fsencode(name)) > room:
    name = name[:-1]
  return f".{name}{tail}"


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike):
  """Yield a temp path in the target's folder; on success it replaces `path` in one rename."""
  path = pathlib.Path(path)
  if len(os.fsencode(path.name)) > NAME_MAX:
    raise OSError(errno.ENAMETOOLONG, os.strerror(errno.ENAMETOOLONG), str(path))
  with writable_folder(path.parent):
    path.parent.mkdir(parents=True, exist_ok=True)
    # The temp name keeps the target suffix: writers such as ffmpeg pick the format from it.
    suffix = f".tmp{path.suffix}"  # after mkstemp's 8 random characters
    fd, tmp = tempfile.mkstemp(
      prefix=hidden_name(path, ".", 8 + len(os.fsencode(suffix))), suffix=suffix, dir=path.parent
    )
  os.close(fd)
  try:
    yield pathlib.Path(tmp)
    with open(tmp, "rb+") as f:
      os.fsync(f.fileno())
    os.chmod(tmp, FILE_MODE)
    os.replace(tmp, path)
  except OSError as exc:
    with contextlib.suppress(FileNotFoundError):
      os.unlink(tmp)
    # A write on a full disk names no file, and the temp file is not one the user knows: name the target.
    if exc.errno is not None and (exc.filename is None or os.fspath(exc.filename) == tmp):
      raise OSError(exc.errno, exc.strerror or os.strerror(exc.errno), str(path)) from None
    raise
  except BaseException:
    with contextlib.suppress(FileNotFoundError):
      os.unlink(tmp)
    raise


def write_text(path: str | os.PathLike, text: str) -> None:
  with atomic_path(path) as tmp:
    tmp.write_text(text)
