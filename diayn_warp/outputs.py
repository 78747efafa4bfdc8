"""Where a command writes: a fresh run directory under --out (OUT/NAME, as train's runs), never an
input's folder, and never over an earlier result unless --overwrite asks for it."""

from __future__ import annotations

import pathlib
import time


def check_run_name(run_name: str | None) -> None:
  """A --run-name is one folder name under --out."""
  if run_name is not None and (not run_name or run_name in (".", "..") or "/" in run_name or "\\" in run_name):
    raise ValueError(
      f"--run-name {run_name!r}: a run name is one folder name under --out (no '/' or '\\', not '.' or '..')"
    )


def run_dir(out: str, run_name: str | None, stem: str, overwrite: bool = False) -> pathlib.Path:
  """OUT/RUN_NAME, or with no run name OUT/STEM-DATE-TIME (-2, -3... where that is taken); a folder
  that already holds files is refused unless `overwrite`. Nothing is created here."""
  check_run_name(run_name)
  folder = pathlib.Path(out)
  if run_name is None:
    base = f"{stem}-{time.strftime('%Y%m%d-%H%M%S')}"
    run_name, n = base, 1
    while (folder / run_name).exists():
      n += 1
      run_name = f"{base}-{n}"
  path = folder / run_name
  if path.exists() and not path.is_dir():
    raise ValueError(f"--run-name {run_name}: {path} is a file; choose another run name")
  if path.is_dir() and any(path.iterdir()) and not overwrite:
    raise ValueError(f"{path} already holds an earlier result; pass another --run-name, or --overwrite to replace it")
  return path


def safe_stem(name: str) -> str:
  """A bundle's or run's name as part of a folder name."""
  for suffix in (".zip", ".skills"):
    name = name.removesuffix(suffix)
  return "".join(c if c.isalnum() or c in "-_." else "_" for c in name) or "bundle"
