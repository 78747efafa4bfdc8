"""Checks of config fields (ranges, output paths), worded as the command-line flags a user passes."""

from __future__ import annotations

import dataclasses
import math
import os
import pathlib
import typing


def flag(name: str, value=None) -> str:
  """The command-line spelling of a config field: --batch-size, --sac.lr; a switch set to False is
  tyro's off form, --no-progress, --sac.no-autotune-alpha."""
  group, _, leaf = name.replace("_", "-").rpartition(".")
  return "--" + (f"{group}." if group else "") + ("no-" if value is False else "") + leaf


@dataclasses.dataclass(frozen=True)
class Limit:
  """A config field's range, declared beside the field: `steps: Annotated[int | None, Limit(low=1)]`.
  check_limits reads it; None (not given: a default applies) passes. An open end excludes its
  bound; `finite` also refuses inf."""

  low: float | None = None
  high: float | None = None
  low_open: bool = False
  high_open: bool = False
  finite: bool = False
  interval: bool = False  # a closed range worded as one interval too: "must lie in [0.0, 1.0]"

  def check(self, name: str, value) -> None:
    if value is None:
      return
    low, high = self.low, self.high
    if low is not None and high is not None and (self.low_open or self.high_open or self.interval):
      if not ((low < value if self.low_open else low <= value) and (value < high if self.high_open else value <= high)):
        interval = f"{'(' if self.low_open else '['}{low}, {high}{')' if self.high_open else ']'}"
        raise ValueError(f"{flag(name)} must {'lie' if self.interval else 'be'} in {interval} (got {value})")
      return
    if low is not None and self.low_open and not (low < value and (not self.finite or math.isfinite(value))):
      raise ValueError(f"{flag(name)} must be {'a finite number ' if self.finite else ''}> {low:g} (got {value})")
    if low is not None and not self.low_open:
      if self.finite and not math.isfinite(value):
        raise ValueError(f"{flag(name)} must be a finite number >= {low:g} (got {value})")
      at_least(**{name: (value, low)})
    if high is not None:
      at_most(**{name: (value, high)})


# --seed as the envs' noise streams (sim.inputs.SEED_LIMIT) and numpy take it: 32 bits.
SEED_LIMIT = Limit(low=0, high=2**32 - 1)


def check_limits(config, prefix: str = "") -> None:
  """Check every field of a dataclass config against the Limit declared beside it, its flag named
  with `prefix` ("sac." for --sac.lr); raise a ValueError naming the first one out of range."""
  hints = typing.get_type_hints(type(config), include_extras=True)
  for field in dataclasses.fields(config):
    hint = hints[field.name]
    # `Annotated[int, Limit(...)] | None`: the limit sits inside the union (tyro shows it as INT).
    for part in (hint, *typing.get_args(hint)):
      for mark in getattr(part, "__metadata__", ()):
        if isinstance(mark, Limit):
          mark.check(prefix + field.name, getattr(config, field.name))


def check_integers(config, prefix: str = "", error: type[Exception] = TypeError) -> None:
  """The command line parses integer fields as integers; a config built in Python may hold 1.5 or
  "4": raise `error` naming the first integer field of a dataclass config that holds another type."""
  hints = typing.get_type_hints(type(config))  # Annotated's limits stripped
  for field in dataclasses.fields(config):
    value = getattr(config, field.name)
    if (
      hints[field.name] in (int, int | None)
      and value is not None
      and (isinstance(value, bool) or not isinstance(value, int))
    ):
      raise error(f"{flag(prefix + field.name)} must be an integer (got {type(value).__name__} {value!r})")


def at_least(**fields: tuple[float | None, float]) -> None:
  """Raise a ValueError naming the first field below its lowest value; None (not given: a default
  applies) passes. Usage: at_least(steps=(cfg.steps, 1), noise=(cfg.noise, 0))."""
  for name, (value, lowest) in fields.items():
    if value is not None and not value >= lowest:  # NaN too
      raise ValueError(f"{flag(name)} must be >= {lowest} (got {value})")


def at_most(**fields: tuple[float | None, float]) -> None:
  """Raise a ValueError naming the first field above its highest value (None passes)."""
  for name, (value, highest) in fields.items():
    if value is not None and not value <= highest:
      raise ValueError(f"{flag(name)} must be <= {highest} (got {value})")


def even(**fields: int) -> None:
  """Video frame sizes: H.264 in yuv420p (what browsers play) stores colour per 2 x 2 pixels."""
  for name, value in fields.items():
    if value % 2:
      raise ValueError(f"{flag(name)} must be even for an H.264 video (got {value}); pass {value - 1} or {value + 1}")


def batch_fits_buffer(batch_size: int, buffer_size: int) -> None:
  """A replay buffer smaller than one batch never holds a batch: no gradient update would run."""
  if batch_size > buffer_size:
    raise ValueError(f"--batch-size ({batch_size}) must not exceed --buffer-size ({buffer_size}): no update could run")


def one_line(exc: BaseException, limit: int = 300) -> str:
  """An exception's message on one line, at most `limit` characters (its class name when it has none)."""
  text = " ".join(str(exc).split())
  return (text[: limit - 3] + "...") if len(text) > limit else (text or type(exc).__name__)


def _check_parents(flag: str, path: pathlib.Path) -> None:
  for parent in path.parents:
    if parent.exists():
      if not parent.is_dir():
        raise ValueError(f"{flag} {path}: {parent} is a file, not a folder; choose another path")
      return


def output_file(name: str, path: str | os.PathLike | None) -> None:
  """A file a command will write (None: not given): not a folder, and not under a file. Checked
  before the work, so a bad path does not cost a rollout."""
  if path is None:
    return
  _not_empty(name, path, "the path of a file to write")
  path = pathlib.Path(path)
  if path.is_dir():
    raise ValueError(f"{flag(name)} {path}: is a folder; pass the path of a file to write")
  _check_parents(flag(name), path)


def appendable_file(name: str, path: str | os.PathLike | None) -> None:
  """A file results are appended to as they come (None: not given): its folder is made, and a probe
  append shows now, not after the work, that it can be written (a file the probe made is removed)."""
  output_file(name, path)
  if path is None:
    return
  path = pathlib.Path(path)
  existed = path.exists()
  try:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a"):
      pass
  except OSError as exc:
    raise ValueError(
      f"{flag(name)} {path}: cannot write it ({(exc.strerror or str(exc)).lower()}); choose another path"
    ) from None
  if not existed:
    path.unlink()


def output_folder(name: str, path: str | os.PathLike | None) -> None:
  """A folder a command will write into (None: not given): not a file, and not under one."""
  if path is None:
    return
  _not_empty(name, path, "a folder")
  path = pathlib.Path(path)
  if path.exists() and not path.is_dir():
    raise ValueError(f"{flag(name)} {path}: is a file; pass a folder")
  _check_parents(flag(name), path)


def _not_empty(name: str, path: str | os.PathLike, wanted: str) -> None:
  # '' is what a quoted unset shell variable gives; pathlib would read it as the current folder.
  if not os.fspath(path).strip():
    raise ValueError(f"{flag(name)} {os.fspath(path)!r}: pass {wanted} (an unset shell variable?)")
