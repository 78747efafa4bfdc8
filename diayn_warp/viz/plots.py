"""Matplotlib figures (PNG): skill x-y traces, x-position over time, training curves."""

from __future__ import annotations

import pathlib

import numpy as np

from diayn_warp.atomic import atomic_path


def _pyplot():
  import matplotlib

  matplotlib.use("Agg")  # files only, never a window
  import matplotlib.pyplot as plt

  return plt


def skill_colors(k: int):
  plt = _pyplot()
  cmap = plt.get_cmap("tab10" if k <= 10 else "tab20" if k <= 20 else "turbo")
  return [cmap(i if k <= 20 else i / max(k - 1, 1)) for i in range(k)]


def _save(fig, path: pathlib.Path) -> pathlib.Path:
  plt = _pyplot()
  with atomic_path(path) as tmp:
    fig.savefig(tmp, format="png", dpi=110, bbox_inches="tight")
  plt.close(fig)
  return path


def _legend_labels(world_skill: np.ndarray) -> list[str | None]:
  """'skill z' on the first world of each skill, None on the others (one legend entry per skill)."""
  seen: set[int] = set()
  labels = []
  for z in (int(v) for v in world_skill):
    labels.append(None if z in seen else f"skill {z}")
    seen.add(z)
  return labels


def draw_traces(ax, xy: np.ndarray, world_skill: np.ndarray, k: int) -> None:
  """One path per world (xy [T, n, 2]) coloured by its skill, with a dot where it ends."""
  colors = skill_colors(k)
  for w, label in enumerate(_legend_labels(world_skill)):
    z = int(world_skill[w])
    ax.plot(xy[:, w, 0], xy[:, w, 1], color=colors[z], lw=1.2, label=label)
    ax.plot(xy[-1, w, 0], xy[-1, w, 1], "o", color=colors[z], ms=3)
  ax.set_xlabel("x (m)"), ax.set_ylabel("y (m)"), ax.set_aspect("equal", adjustable="datalim")
  if k <= 12:
    ax.legend(fontsize=7, loc="best")


def trace_plot(xy: np.ndarray, world_skill: np.ndarray, k: int, path: pathlib.Path, title: str) -> pathlib.Path:
  """Centre-of-mass paths of every rollout, one colour per skill, as a PNG."""
  plt = _pyplot()
  fig, ax = plt.subplots(figsize=(6, 6))
  draw_traces(ax, xy, world_skill, k)
  ax.set_title(title)
  return _save(fig, path)


def x_over_time(
  xy: np.ndarray, world_skill: np.ndarray, k: int, dt: float, path: pathlib.Path, title: str
) -> pathlib.Path:
  """x-position over time per world (forward and backward runners separate)."""
  plt = _pyplot()
  colors = skill_colors(k)
  fig, ax = plt.subplots(figsize=(7, 4))
  t = np.arange(1, xy.shape[0] + 1) * dt
  for w, label in enumerate(_legend_labels(world_skill)):
    ax.plot(t, xy[:, w, 0], color=colors[int(world_skill[w])], lw=1.0, label=label)
  ax.set_xlabel("time (s)"), ax.set_ylabel("x (m)"), ax.set_title(title)
  if k <= 12:
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.0, 0.5))
  return _save(fig, path)


CURVES = [
  ("eval/accuracy_normalized", "normalized discriminator accuracy"),
  ("eval/mi_bound_nats", "I(S;Z) lower bound (nats)"),
  ("eval/moving_skills", "moving skills"),
  ("eval/coverage_cells", "x-y cells visited (1 m)"),
  ("alpha", "alpha"),
  ("loss/critic", "critic loss"),
  ("loss/actor", "actor loss"),
  ("loss/discriminator", "discriminator loss"),
  ("perf/env_steps_per_s", "env steps / s"),
]


COUNTS = {"eval/moving_skills", "eval/coverage_cells"}  # whole numbers: no 4.2 skills on the axis


def training_curves(records: list[dict], path: pathlib.Path, alpha_fixed: float | None = None) -> pathlib.Path:
  """The curves of a run's records as a PNG; `alpha_fixed`: the alpha of a run that did not tune
  it, written in its panel instead of a flat line."""
  return _save(curve_figure(records, alpha_fixed), path)


def curve_figure(records: list[dict], alpha_fixed: float | None = None):
  plt = _pyplot()
  from matplotlib.ticker import MaxNLocator

  fig, axes = plt.subplots(3, 3, figsize=(12, 9))
  steps = [r["env_steps"] for r in records]
  for ax, (key, label) in zip(axes.flat, CURVES):
    ax.set_title(label, fontsize=9)
    if key == "alpha" and alpha_fixed is not None:
      ax.text(0.5, 0.5, f"fixed at {alpha_fixed:g}", ha="center", va="center", fontsize=12, transform=ax.transAxes)
      ax.set_xticks([]), ax.set_yticks([])
      continue
    values = [r.get(key, np.nan) for r in records]  # a record without it (no update yet, an older run): a gap
    ax.plot(steps, values, marker="o", ms=3)
    ax.set_xlabel("env steps", fontsize=8), ax.tick_params(labelsize=7)
    if key in COUNTS:
      ax.yaxis.set_major_locator(MaxNLocator(integer=True))
  fig.tight_layout()
  return fig
