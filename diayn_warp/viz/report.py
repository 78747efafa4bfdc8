"""RUN_DIR/report.html: curves, the per-skill table, trace plots and videos; no network needed."""

from __future__ import annotations

import html
import json
import logging
import os
import pathlib

import numpy as np

from diayn_warp.atomic import write_text
from diayn_warp.cli_configs import ReportConfig  # noqa: F401  (the command's config, importable without torch)
from diayn_warp.sim import get_spec, resolve_device
from diayn_warp.sim.types import MovingMeasure, MovingRule
from diayn_warp.train.evaluate import FAR_DISTANCE
from diayn_warp.uses.frozen import FrozenSkills, training_config
from diayn_warp.viz import plots
from diayn_warp.viz.render import RenderConfig, record_states, render, resolve_bundle

log = logging.getLogger(__name__)

# What the page's summary line reads from a record; every record a run logs has them.
SUMMARY_KEYS = (
  "env_steps",
  "updates",
  "eval/accuracy_normalized",
  "eval/mi_bound_nats",
  "eval/mi_bound_fraction",
  "eval/effective_skills",
)


def report(cfg: ReportConfig) -> pathlib.Path:
  cfg.validate()
  run = pathlib.Path(cfg.run_dir)
  metrics = run / "metrics.jsonl"
  if not metrics.is_file():
    raise FileNotFoundError(f"{metrics} not found: pass a run directory written by diayn-warp train")
  records = []
  for number, line in enumerate(metrics.read_text().splitlines(), 1):
    if not line.strip():
      continue
    try:
      record = json.loads(line)
    except json.JSONDecodeError as exc:
      raise ValueError(
        f"{metrics}: line {number} is not a JSON record ({exc.msg}); a run writes one per line"
      ) from None
    missing = [
      key for key in SUMMARY_KEYS if not isinstance(record, dict) or not isinstance(record.get(key), (int, float))
    ]
    if missing:
      raise ValueError(
        f"{metrics}: line {number} is not a metrics record (no number {missing[0]!r}); pass a run "
        "directory written by diayn-warp train"
      )
    records.append(record)
  if not records:
    raise ValueError(f"{metrics} holds no evaluation yet; train longer than one log interval")
  bundle = resolve_bundle(run)
  device = resolve_device(cfg.device)
  frozen = FrozenSkills.load(bundle, device)
  k = frozen.num_skills
  steps = cfg.steps or min(frozen.env_kwargs()["max_episode_steps"], 200)
  print(f"report: writing {run / 'report.html'}" + (" and its videos" if cfg.videos else ""), flush=True)
  env, _, _, xy = record_states(
    frozen, list(range(k)), steps, device, seed=1, episodes=cfg.episodes, progress=cfg.progress
  )
  world_skill = np.arange(k * cfg.episodes) % k
  figures = run / "figures"
  sac = training_config(frozen.library).sac
  images = {
    "curves": plots.training_curves(
      records, figures / "training_curves.png", None if sac.autotune_alpha else sac.alpha
    ),
    "trace": plots.trace_plot(
      xy, world_skill, k, figures / "trace_xy.png", f"{frozen.env_name}: centre of mass per skill"
    ),
  }
  if frozen.env_name in ("half_cheetah", "cheetah_hurdle") or np.ptp(xy[..., 1]) < 1e-6:  # planar robots: y never moves
    images["x_time"] = plots.x_over_time(
      xy, world_skill, k, env.dt, figures / "x_over_time.png", "x-position over time"
    )
  videos = {}
  if cfg.videos:
    # The report's own videos (at its size), not over those `diayn-warp render` made.
    videos = render(
      RenderConfig(
        str(bundle), steps=steps, width=cfg.width, height=cfg.height, gl=cfg.gl, device=device, progress=cfg.progress
      ),
      folder=figures / "videos",
    )
  shown, note = _bundle_record(records, frozen, bundle)
  if note:
    log.warning("report: %s", note)
  path = run / "report.html"
  write_text(path, _html(run, shown, images, videos, frozen, note))
  print(f"report: {path}")
  return path


def _bundle_record(records: list[dict], frozen: FrozenSkills, bundle: pathlib.Path) -> tuple[dict, str]:
  """The evaluation the bundle was exported with, which its plots and videos show, and a note when
  metrics.jsonl runs past it (a resume stopped before it exported): the table must not describe
  one policy beside pictures of another."""
  last, steps = records[-1], frozen.library.manifest.get("metrics", {}).get("summary", {}).get("env_steps")
  if not isinstance(steps, int) or steps == last["env_steps"]:
    return last, ""
  at_bundle = [r for r in records if r["env_steps"] == steps]
  note = (
    f"{bundle} is from {steps:,} env steps and metrics.jsonl runs to {last['env_steps']:,}: the summary, table, "
    f"plots and videos show the bundle's policy; export the run again to report its latest"
  )
  return (at_bundle[-1] if at_bundle else _as_record(frozen.library.manifest["metrics"])), note


def _as_record(metrics: dict) -> dict:
  """A manifest's metrics in the shape of a metrics.jsonl record."""
  rows = metrics.get("per_skill", [])
  return {
    **metrics["summary"],
    "eval/per_skill_accuracy": [r.get("accuracy") for r in rows],
    "eval/per_skill_x_velocity": [r.get("x_velocity") for r in rows],
    "eval/per_skill_end_xy": [r.get("end_xy") or [None, None] for r in rows],
    "eval/per_skill_end_distance": [r.get("end_distance") for r in rows],
  }


def _rel(run: pathlib.Path, p: pathlib.Path) -> str:
  return html.escape(os.path.relpath(p, run))


def _moves(velocity: float | None, distance: float | None, moving: MovingRule) -> str:
  """'yes' or 'no' by the env's rule; '-' where the record lacks its measure."""
  value = velocity if moving.measure is MovingMeasure.X_VELOCITY else distance
  return "-" if value is None else ("yes" if abs(value) >= moving.threshold else "no")


def _movement(last: dict, k: int, moving: MovingRule) -> str:
  """The movement panel: what moved in the evaluation, each row where the record has its numbers."""
  rows = []
  if isinstance(last.get("eval/moving_skills"), int):
    rows.append(("moving skills", f"{last['eval/moving_skills']} of {k} ({html.escape(moving.describe())})"))
  low, high = last.get("eval/x_velocity_min"), last.get("eval/x_velocity_max")
  if isinstance(low, (int, float)) and isinstance(high, (int, float)):
    rows.append(("mean x-velocity span", f"{low:.2f} .. {high:.2f} m/s"))
  far, octants = last.get("eval/far_skills"), last.get("eval/far_skill_octants")
  if isinstance(far, int) and isinstance(octants, int):
    rows.append((f"skills ending &ge; {FAR_DISTANCE:g} m from the start", f"{far}, in {octants} of 8 compass octants"))
  if isinstance(last.get("eval/coverage_cells"), int):
    rows.append(("x-y coverage", f"{last['eval/coverage_cells']} cells of 1 m &times; 1 m visited"))
  if not rows:
    return ""
  body = "\n".join(f'<tr><th style="text-align:left">{name}</th><td>{value}</td></tr>' for name, value in rows)
  return f"<h2>Movement</h2><table>\n{body}</table>"


def _html(run, last: dict, images: dict, videos: dict, frozen: FrozenSkills, note: str = "") -> str:
  k = frozen.num_skills
  moving = get_spec(frozen.env_name).moving
  acc = last.get("eval/per_skill_accuracy", [None] * k)
  vel = last.get("eval/per_skill_x_velocity", [None] * k)
  end = last.get("eval/per_skill_end_xy", [[None, None]] * k)
  distance = last.get("eval/per_skill_end_distance") or [None] * k
  fmt = lambda v: "-" if v is None else f"{v:.3f}"  # noqa: E731
  rows = "\n".join(
    f"<tr><td>{z}</td><td>{fmt(acc[z])}</td><td>{fmt(vel[z])}</td><td>({fmt(end[z][0])}, {fmt(end[z][1])})</td>"
    f"<td>{fmt(distance[z])}</td><td>{_moves(vel[z], distance[z], moving)}</td>"
    + (
      f'<td><video src="{_rel(run, videos[f"skill_{z:02d}"])}" width="160" muted loop controls></video></td>'
      if f"skill_{z:02d}" in videos
      else ""
    )
    + "</tr>"
    for z in range(k)
  )
  summary = (
    f"{last['env_steps']:,} env steps, {last['updates']:,} updates; normalized accuracy "
    f"{last['eval/accuracy_normalized']:.3f}, I(S;Z) &ge; {last['eval/mi_bound_nats']:.3f} nats "
    f"({last['eval/mi_bound_fraction']:.0%} of log K), effective skills {last['eval/effective_skills']:.1f}"
  )
  figs = "\n".join(
    f'<figure><img src="{_rel(run, p)}" alt="{name}"><figcaption>{name}</figcaption></figure>'
    for name, p in images.items()
  )
  grid = (
    f'<h2>All skills</h2><video src="{_rel(run, videos["grid"])}" controls muted loop></video>'
    if "grid" in videos
    else ""
  )
  video_head = "<th>video</th>" if videos else ""
  note_html = f"<p><strong>Note:</strong> {html.escape(note)}</p>" if note else ""
  return f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>diayn-warp report: {html.escape(run.name)}</title>
<style>body{{font-family:sans-serif;max-width:1100px;margin:2em auto}} img,video{{max-width:100%}}
table{{border-collapse:collapse}} td,th{{border:1px solid #ccc;padding:2px 8px;text-align:right}}</style></head>
<body><h1>{html.escape(run.name)}: {k} skills on {html.escape(frozen.env_name)}</h1>
<p>{summary}</p>{note_html}
{_movement(last, k, moving)}
<h2>Training</h2>{figs}
{grid}
<h2>Skills</h2><table><tr><th>skill</th><th>accuracy</th><th>mean x-velocity</th><th>end x-y</th><th>end distance</th>
<th>moving</th>{video_head}</tr>
{rows}</table>
</body></html>
"""
