"""Range checks of config fields, worded as the command-line flags a user passes."""

from __future__ import annotations


def _flag(name: str) -> str:
  return "--" + name.replace("_", "-")


def at_least(**fields: tuple[float | None, float]) -> None:
  """Raise a ValueError naming the first field below its lowest value; None (not given: a default
  applies) passes. Usage: at_least(steps=(cfg.steps, 1), noise=(cfg.noise, 0))."""
  for name, (value, lowest) in fields.items():
    if value is not None and value < lowest:
      raise ValueError(f"{_flag(name)} must be >= {lowest} (got {value})")


def positive(**fields: float | None) -> None:
  """Raise a ValueError naming the first field that is not > 0 (None passes)."""
  for name, value in fields.items():
    if value is not None and not value > 0:
      raise ValueError(f"{_flag(name)} must be > 0 (got {value})")


def within(name: str, value: float, low: float, high: float) -> None:
  """Raise a ValueError unless low <= value <= high."""
  if not low <= value <= high:
    raise ValueError(f"{_flag(name)} must lie in [{low}, {high}] (got {value})")
