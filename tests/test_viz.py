"""Seeing skills: videos (OSMesa on CPU), trace plots and the HTML report."""

import json
import re

import numpy as np
import pytest
import torch

from diayn_warp.bundle import write_bundle
from diayn_warp.diayn import DIAYNAgent, DiscriminatorConfig, FeatureSpec, SACConfig
from diayn_warp.sim import BatchedEnv
from diayn_warp.train import TrainConfig
from tests.conftest import GL_BACKEND

needs_gl = pytest.mark.skipif(GL_BACKEND is None, reason="no offscreen GL (Debian: apt-get install libosmesa6)")


@pytest.fixture(scope="module")
def two_skills(tmp_path_factory):
  """A 2-skill point_nav bundle whose (untrained) skills drive the point apart, in a run dir."""
  torch.manual_seed(3)
  run = tmp_path_factory.mktemp("viz") / "run"
  env = BatchedEnv(name="point_nav", num_worlds=1, device="cpu")
  info = env.describe()
  cfg = TrainConfig(
    env="point_nav", skills=2, sac=SACConfig(hidden=(32, 32)), disc=DiscriminatorConfig(hidden=(32, 32))
  )
  agent = DIAYNAgent(
    env.obs_dim,
    env.act_dim,
    2,
    FeatureSpec.resolve(cfg.disc, info["obs_names"]),
    env.action_low,
    env.action_high,
    cfg.sac,
    cfg.disc,
    "cpu",
  )
  with torch.no_grad():  # make the two skills head in opposite directions
    agent.actor.mean.bias.copy_(torch.tensor([3.0, 0.0]))
    agent.actor.trunk[0].weight[:, env.obs_dim :] = 0
    agent.actor.mean.weight.zero_()
  record = {
    "env_steps": 100,
    "updates": 10,
    "eval/accuracy_normalized": 0.5,
    "eval/mi_bound_nats": 0.3,
    "eval/mi_bound_fraction": 0.4,
    "eval/effective_skills": 2.0,
    "eval/per_skill_accuracy": [0.7, 0.8],
    "eval/per_skill_x_velocity": [0.1, -0.1],
    "eval/per_skill_end_xy": [[1, 0], [-1, 0]],
    "alpha": 0.1,
    "eval/per_skill_end_distance": [1.0, 2.5],
    "eval/moving_skills": 1,
    "eval/x_velocity_min": -0.1,
    "eval/x_velocity_max": 0.1,
    "eval/far_skills": 0,
    "eval/far_skill_octants": 0,
    "eval/coverage_cells": 3,
    "loss/critic": 1.0,
    "loss/actor": 0.5,
    "loss/discriminator": 0.6,
    "perf/env_steps_per_s": 100.0,
  }
  run.mkdir(parents=True)
  (run / "metrics.jsonl").write_text(json.dumps(record) + "\n" + json.dumps({**record, "env_steps": 200}) + "\n")
  write_bundle(agent, info, cfg, record, run / "library.skills")
  return run


@needs_gl
def test_videos_differ_between_skills_and_decode_back(two_skills, tmp_path):
  import imageio.v2 as imageio

  from diayn_warp.viz.render import RenderConfig, render

  written = render(RenderConfig(str(two_skills), steps=12, width=64, height=48, device="cpu", out=str(tmp_path)))
  # A fresh folder under --out named after the run, not the run's own folder.
  (folder,) = tmp_path.iterdir()
  assert (
    folder.name.startswith("render-run-") and written["grid"].parent == folder and not (two_skills / "render").exists()
  )
  frames = {}
  for z in (0, 1):
    with imageio.get_reader(written[f"skill_{z:02d}"], format="FFMPEG") as reader:
      frames[z] = np.stack([f for f in reader])
    assert frames[z].shape == (12, 48, 64, 3)
  apart = np.abs(frames[0][-1].astype(int) - frames[1][-1].astype(int))
  assert apart.mean() > 0.2 and apart.max() > 50  # the points end in other places (a few pixels each at 64 x 48)
  assert np.abs(frames[0][0].astype(int) - frames[0][-1].astype(int)).mean() > 0.1  # the point moved
  sheet = imageio.imread(written["contact_sheet"])
  assert sheet.shape[2] == 3 and sheet.shape[0] >= 48 and sheet.shape[1] >= 128
  again = render(
    RenderConfig(str(two_skills), skills=(1, 1), steps=2, width=64, height=48, device="cpu", out=str(tmp_path))
  )
  assert sorted(key for key in again if key.startswith("skill_")) == ["skill_01"]  # a repeat is one video
  assert again["grid"].parent != folder and len(list(tmp_path.iterdir())) == 2  # never over the earlier videos
  named = dict(skills=(1,), steps=2, width=64, height=48, device="cpu", out=str(tmp_path), run_name=folder.name)
  with pytest.raises(
    ValueError, match=f"{folder} already holds an earlier result; pass another --run-name, or --overwrite"
  ):
    render(RenderConfig(str(two_skills), **named))
  assert render(RenderConfig(str(two_skills), overwrite=True, **named))["grid"].parent == folder


def test_the_grid_is_filled_a_skill_at_a_time_and_shrinks_its_tiles_past_1920_px():
  """All frames and the grid were held at once: 50 skills x 1000 steps at 320 x 240 would be 20 GB."""
  from diayn_warp.viz.render import Grid

  rng = np.random.default_rng(0)
  small = Grid(2, steps=3, height=48, width=64)
  assert small.stride == 1 and small.frames.shape == (3, 48, 128, 3)  # full-size tiles, side by side
  video = rng.integers(0, 256, (3, 48, 64, 3), dtype=np.uint8)
  small.add(video, "skill 0")
  assert np.array_equal(small.frames[:, 20:, :64], video[:, 20:])  # below the label, the frames as they are
  many = Grid(50, steps=2, height=240, width=320)  # 8 columns of 320 px: 2560 > 1920
  assert many.stride == 2 and many.frames.shape == (2, 840, 1280, 3)
  for z in range(50):
    many.add(np.full((2, 240, 320, 3), z, dtype=np.uint8), f"skill {z}")
  assert many.frames[0, 120 * 6 + 60, 160 * 1 + 80, 0] == 49  # skill 49: row 6, column 1, every other pixel
  assert many.frames[0, 60, 160 * 7 + 80, 0] == 7
  odd = Grid(49, steps=1, height=240, width=322)  # 7 tiles of 161 px: 1127, one more for H.264
  assert odd.stride == 2 and odd.frames.shape == (1, 840, 1128, 3)


def test_a_world_whose_episode_ends_holds_its_last_pose_and_terminal_point(monkeypatch):
  """A hopper that falls at step 8 used to snap back to its start pose in the video and the trace
  to draw a line back to the start, every episode spliced on."""
  import types

  import diayn_warp.viz.render as render_module

  class Falls:
    """Two worlds walking +1 per step; world 0's episode ends at step 3 (reset to 0 in that step),
    world 1's physics diverges at step 5 (its final x-y the placeholder (0, 0))."""

    num_worlds, torch_device = 2, torch.device("cpu")

    def __init__(self):
      self.t, self.qpos = 0, torch.zeros(2, 1)
      self.obs = torch.zeros(2, 1)

    def step(self, action):
      self.t += 1
      walked = self.qpos + 1
      self.unstable = torch.tensor([False, self.t == 5])
      self.done = torch.tensor([self.t == 3, self.t == 5])
      self.final_com_xy = torch.cat([walked, torch.zeros(2, 1)], 1)  # the terminal point before the reset
      self.final_com_xy[self.unstable] = 0.0
      self.qpos = torch.where(self.done[:, None], torch.zeros(2, 1), walked)
      self.qvel = self.qpos.clone()

  monkeypatch.setattr(render_module, "make_env", lambda *args, **kwargs: Falls())
  frozen = types.SimpleNamespace(act=lambda obs, z: torch.zeros(2, 1))
  _, qpos, _, xy = render_module.record_states(frozen, [0, 1], steps=6, device="cpu", seed=0)
  assert qpos[:, 0, 0].tolist() == [1, 2, 2, 2, 2, 2]  # the pose before the reset, held
  assert xy[:, 0, 0].tolist() == [1, 2, 3, 3, 3, 3]  # the terminal point, held
  assert qpos[:, 1, 0].tolist() == xy[:, 1, 0].tolist() == [1, 2, 3, 4, 4, 4]  # the last real pose and point, held


@needs_gl
def test_an_unknown_camera_or_an_oversized_frame_fails_before_any_output(two_skills, tmp_path):
  from diayn_warp.viz.render import RenderConfig, render

  for changes, message in (
    ({"camera": "nope"}, "no camera 'nope' in this model$"),
    ({"skills": (1, -1)}, r"^--skills must lie in \[0, 2\) \(got \[-1\]\)$"),
    ({"skills": (2,)}, r"^--skills must lie in \[0, 2\) \(got \[2\]\)$"),
    ({"width": 100_000}, "--width 100000 --height 48: no offscreen framebuffer of that size"),
  ):
    settings = dict(steps=2, width=64, height=48, device="cpu", out=str(tmp_path / "out"))
    with pytest.raises(ValueError, match=message):
      render(RenderConfig(str(two_skills), **{**settings, **changes}))
    assert not (tmp_path / "out").exists()


@needs_gl
def test_a_render_defaults_to_one_episode_in_real_time(two_skills, tmp_path, monkeypatch):
  """point_nav: episodes of 100 steps (under the cap of 200 frames) of 0.1 s, so 10 frames a second."""
  import diayn_warp.viz.render as render_module

  seen, record = {"fps": set()}, render_module.record_states

  def two_steps(frozen, skills, steps, device, seed, progress=False):
    seen["steps"] = steps
    return record(frozen, skills, 2, device, seed)

  monkeypatch.setattr(render_module, "record_states", two_steps)
  monkeypatch.setattr(render_module, "write_video", lambda path, frames, fps: seen["fps"].add(fps))
  cfg = render_module.RenderConfig(str(two_skills), width=64, height=48, device="cpu", out=str(tmp_path))
  render_module.render(cfg)
  assert seen == {"steps": 100, "fps": {10}}


def test_point_nav_is_filmed_from_its_top_camera_and_a_robot_by_a_tracking_one():
  import mujoco

  from diayn_warp.sim.assets import compile_model, gymnasium_xml, point_nav_xml
  from diayn_warp.viz.render import _camera

  assert _camera(mujoco, mujoco.MjModel.from_xml_string(point_nav_xml()), None) == "top"  # its only camera, id 0
  tracking = _camera(mujoco, compile_model(gymnasium_xml("half_cheetah.xml")), None)
  assert tracking.type == mujoco.mjtCamera.mjCAMERA_TRACKING


def test_trace_plot_is_a_png_with_one_line_per_skill(tmp_path):
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  from diayn_warp.viz.plots import draw_traces, trace_plot

  t = np.linspace(0, 1, 20)[:, None]
  xy = np.stack([np.concatenate([t * np.cos(a), t * np.sin(a)], 1) for a in (0.0, 2.0, 4.0)], axis=1)
  path = trace_plot(xy, np.array([0, 1, 2]), 3, tmp_path / "trace.png", "three skills")
  raw = path.read_bytes()
  assert raw[:8] == b"\x89PNG\r\n\x1a\n" and len(raw) > 2000
  fig, ax = plt.subplots()
  draw_traces(ax, xy, np.array([0, 1, 2]), 3)
  paths = [line for line in ax.get_lines() if line.get_linestyle() == "-"]
  assert len(paths) == 3 and len({line.get_color() for line in paths}) == 3
  plt.close(fig)


def test_report_references_files_that_exist(two_skills):
  from diayn_warp.viz.report import ReportConfig, report

  path = report(
    ReportConfig(str(two_skills), videos=GL_BACKEND is not None, steps=12, width=64, height=48, device="cpu")
  )
  page = path.read_text()
  refs = re.findall(r'(?:src|href)="([^"]+)"', page)
  assert any(r.endswith("trace_xy.png") for r in refs) and any(r.endswith("training_curves.png") for r in refs)
  assert all((two_skills / r).is_file() for r in refs), refs
  assert "http" not in page  # viewable offline
  if GL_BACKEND is not None:
    assert sum(r.endswith(".mp4") for r in refs) == 3  # two skills and the grid
    # The report's own videos, at its size: not over the ones `diayn-warp render` made (RUN/render once).
    assert (
      all(r.startswith("figures/videos/") for r in refs if r.endswith(".mp4")) and not (two_skills / "render").exists()
    )
  # metrics.jsonl runs to 200 env steps, the bundle is from 100 (a resume stopped before it exported):
  # the summary and table are the bundle's evaluation, which the plots and videos show, and say so.
  assert "<p>100 env steps, 10 updates; normalized accuracy 0.500" in page
  # the movement panel, with point_nav's rule, and each skill's end distance and whether it moved by it
  for row in (
    ("moving skills", "1 of 2 (end distance &gt;= 2 m)"),
    ("mean x-velocity span", "-0.10 .. 0.10 m/s"),
    ("skills ending &ge; 5 m from the start", "0, in 0 of 8 compass octants"),
    ("x-y coverage", "3 cells of 1 m &times; 1 m visited"),
  ):
    assert f'<tr><th style="text-align:left">{row[0]}</th><td>{row[1]}</td></tr>' in page
  assert re.search(
    r"<tr><td>0</td><td>0.700</td><td>0.100</td><td>\(1.000, 0.000\)</td><td>1.000</td><td>no</td>", page
  )
  assert (
    f"<strong>Note:</strong> {two_skills / 'library.skills'} is from 100 env steps and metrics.jsonl runs to 200: "
    "the summary, table, plots and videos show the bundle&#x27;s policy; export the run again"
  ) in page


def test_a_report_whose_metrics_lack_the_bundles_evaluation_shows_the_manifests(two_skills, tmp_path, monkeypatch):
  """metrics.jsonl holds only a later evaluation (200 env steps) than the bundle's (100): the summary and table come
  from the bundle's manifest, as its plots do; rollouts default to min(episode length, 200) steps (point_nav: 100)."""
  import shutil

  import diayn_warp.viz.report as report_module

  run = tmp_path / "run"
  shutil.copytree(two_skills, run)
  (run / "metrics.jsonl").write_text((run / "metrics.jsonl").read_text().splitlines()[1] + "\n")
  record_states, lengths = report_module.record_states, []

  def recorded(frozen, skills, steps, *args, **kwargs):
    lengths.append(steps)
    return record_states(frozen, skills, steps, *args, **kwargs)

  monkeypatch.setattr(report_module, "record_states", recorded)
  page = report_module.report(report_module.ReportConfig(str(run), videos=False, episodes=1, device="cpu")).read_text()
  assert lengths == [100]
  assert "<p>100 env steps, 10 updates; normalized accuracy 0.500" in page and "metrics.jsonl runs to 200" in page
  assert "<tr><td>1</td><td>0.800</td><td>-0.100</td><td>(-1.000, 0.000)</td><td>2.500</td><td>yes</td></tr>" in page


def test_a_record_from_before_movement_was_measured_shows_no_movement_panel_and_dashes():
  from diayn_warp.sim.types import MovingMeasure, MovingRule
  from diayn_warp.viz.report import _movement, _moves

  runs, roams = MovingRule(MovingMeasure.X_VELOCITY, 1.0), MovingRule(MovingMeasure.END_DISTANCE, 2.0)
  assert _movement({"eval/accuracy": 0.5}, 4, runs) == ""
  assert _moves(-1.5, None, runs) == "yes" and _moves(0.99, 9.0, runs) == "no" and _moves(None, 9.0, runs) == "-"
  assert _moves(9.0, None, roams) == "-" and _moves(0.0, 2.0, roams) == "yes" and _moves(9.0, 1.9, roams) == "no"


def test_report_refuses_lines_that_are_not_metrics_records(two_skills, tmp_path):
  """Valid JSON that no run writes was a TypeError or KeyError traceback."""
  import shutil

  from diayn_warp.viz.report import ReportConfig, report

  run = tmp_path / "run"
  shutil.copytree(two_skills, run)
  for text, missing in (("[1, 2]", "env_steps"), ('{"env_steps": 5}', "updates")):
    (run / "metrics.jsonl").write_text((run / "metrics.jsonl").read_text().splitlines()[0] + "\n" + text + "\n")
    with pytest.raises(
      ValueError, match=rf"metrics.jsonl: line 2 is not a metrics record \(no number '{missing}'\); pass"
    ):
      report(ReportConfig(str(run), videos=False, device="cpu"))


@needs_gl
def test_tracking_camera_frames_the_robot_not_the_floor():
  from diayn_warp.sim.assets import compile_model, gymnasium_xml
  from diayn_warp.viz.render import render_frames

  model = compile_model(gymnasium_xml("half_cheetah.xml"))
  qpos, qvel = model.qpos0[None].copy(), np.zeros((1, model.nv))
  with_robot = render_frames(model, qpos, qvel, 96, 72, None, "robot")[0]
  model.geom_rgba[model.geom_bodyid > 0, 3] = 0.0  # hide the robot, keep the floor
  without = render_frames(model, qpos, qvel, 96, 72, None, "floor")[0]
  covered = (np.abs(with_robot.astype(int) - without.astype(int)).sum(-1) > 30).mean()
  assert covered > 0.03, f"the robot covers {covered:.2%} of the frame"


def test_the_alpha_panel_of_a_run_with_a_fixed_alpha_says_so():
  """A fixed alpha drew a flat line; a tuned one keeps its curve."""
  from diayn_warp.viz.plots import curve_figure

  records = [{"env_steps": s, "alpha": 0.1, "eval/accuracy_normalized": 0.5} for s in (100, 200)]

  def alpha_panel(figure):
    return next(ax for ax in figure.axes if ax.get_title() == "alpha")

  fixed = alpha_panel(curve_figure(records, alpha_fixed=0.1))
  assert not fixed.lines and [t.get_text() for t in fixed.texts] == ["fixed at 0.1"]
  tuned = alpha_panel(curve_figure(records))
  assert len(tuned.lines) == 1 and not tuned.texts


def test_a_trail_draws_what_moved_over_the_last_frame():
  from diayn_warp.viz.render import trail

  frames = np.full((20, 10, 40, 3), 200, dtype=np.uint8)
  for t in range(20):
    frames[t, 4:6, 2 * t : 2 * t + 2] = (200, 30, 30)  # a red dot moving right
  image = trail(frames, marks=5)
  red = lambda img: (img[..., 0].astype(int) - img[..., 1] > 60).sum()  # noqa: E731
  assert red(frames[-1]) == 4 and red(image) >= 4 * 5  # the last dot and five earlier ones
  assert (image[:4] == 200).all() and (image[6:] == 200).all()  # the background stays as it was


@needs_gl
def test_point_navs_contact_sheet_shows_each_skills_path_in_even_light(two_skills, tmp_path):
  """It was the last frame alone (one dot per skill), its centre washed to white by a highlight."""
  import imageio.v2 as imageio

  from diayn_warp.viz.render import RenderConfig, render

  written = render(
    RenderConfig(str(two_skills), steps=30, width=160, height=120, device="cpu", out=str(tmp_path), progress=False)
  )
  sheet = imageio.imread(written["contact_sheet"]).astype(int)
  with imageio.get_reader(written["grid"], format="FFMPEG") as reader:
    last = np.stack([frame for frame in reader])[-1].astype(int)  # list(reader) asks its length: inf
  red = lambda img: ((img[..., 0] > img[..., 1] + 40) & (img[..., 0] > img[..., 2] + 40)).sum()  # noqa: E731
  assert red(sheet) > 3 * red(last) > 0
  assert (sheet.min(-1) >= 245).mean() < 0.03  # 12% of a sheet was washed-out white
