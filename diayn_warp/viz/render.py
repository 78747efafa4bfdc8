"""Per-skill videos: batched rollouts on the training device, frames from MuJoCo's offscreen renderer.

Rollouts record qpos/qvel per step; frames are then drawn by C MuJoCo's `mujoco.Renderer` from
those states, so rendering needs no GPU physics and works the same on CUDA and CPU runs.
"""

from __future__ import annotations

import pathlib

import numpy as np
import torch
import tqdm

from diayn_warp import outputs
from diayn_warp.atomic import atomic_path
from diayn_warp.cli_configs import RenderConfig  # noqa: F401  (the command's config, importable without torch)
from diayn_warp.sim import resolve_device
from diayn_warp.uses.frozen import FrozenSkills
from diayn_warp.uses.rollout import make_env
from diayn_warp.viz.gl import choose_backend


def resolve_bundle(source: str | pathlib.Path) -> pathlib.Path:
  source = pathlib.Path(source)
  if source.is_dir() and not (source / "manifest.json").exists():
    bundle = source / "library.skills"
    if not bundle.exists():
      raise FileNotFoundError(f"{source} holds neither a bundle nor library.skills; run diayn-warp export first")
    return bundle
  return source


@torch.no_grad()
def record_states(
  frozen: FrozenSkills, skills: list[int], steps: int, device: str, seed: int, episodes: int = 1, progress: bool = False
):
  """qpos, qvel [T, n, *] and com_xy [T, n, 2] of deterministic rollouts; world w runs skills[w % len]."""
  env = make_env(
    frozen,
    len(skills) * episodes,
    device,
    seed=seed,
    max_episode_steps=steps,
    sized_by="--steps, or fewer skills or episodes",
  )
  z = torch.tensor(skills * episodes, device=env.torch_device)
  qpos, qvel, xy = [], [], []
  ended = torch.zeros(env.num_worlds, dtype=torch.bool, device=env.torch_device)
  for _ in tqdm.trange(steps, desc="rolling out", unit="step", leave=False, disable=not progress):
    env.step(frozen.act(env.obs, z))
    # A world holds its last pose once its first episode ends (the env reset it in that step), and
    # its trace its terminal point: a video or trace shows one episode, not the next ones spliced on.
    hold = (ended | env.done)[:, None]
    qpos.append(torch.where(hold, qpos[-1] if qpos else env.qpos, env.qpos).clone())
    qvel.append(torch.where(hold, qvel[-1] if qvel else env.qvel, env.qvel).clone())
    held = (ended | env.unstable)[:, None]  # a diverged world's final x-y is a placeholder (0, 0)
    xy.append(torch.where(held, xy[-1] if xy else env.final_com_xy, env.final_com_xy).clone())
    ended |= env.done
  stack = lambda xs: torch.stack(xs).cpu().numpy()  # noqa: E731
  return env, stack(qpos), stack(qvel), stack(xy)


def _camera(mujoco, model, name: str | None):
  if name is not None:
    if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, name) < 0:
      raise ValueError(f"no camera {name!r} in this model")
    return name
  if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "top") >= 0:
    return "top"
  cam = mujoco.MjvCamera()
  cam.type = mujoco.mjtCamera.mjCAMERA_TRACKING
  cam.trackbodyid = 1  # the torso / root body
  cam.distance = 3.5 * _robot_radius(mujoco, model)
  cam.elevation = -20.0
  cam.azimuth = 90.0
  return cam


def _fixed_camera(mujoco, model, camera) -> bool:
  """Whether the camera stands still (a model's camera in mode "fixed"; not one that tracks)."""
  if not isinstance(camera, str):
    return False
  return int(model.cam_mode[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)]) == int(
    mujoco.mjtCamLight.mjCAMLIGHT_FIXED
  )


def _robot_radius(mujoco, model) -> float:
  """Radius of the robot around its centre of mass at qpos0, floor excluded.

  model.stat.extent counts the floor plane (8 m for half_cheetah's), which puts a camera framed on
  it so far away that the robot is a speck.
  """
  data = mujoco.MjData(model)
  mujoco.mj_forward(model, data)
  robot = np.flatnonzero(model.geom_bodyid > 0)
  if robot.size == 0:
    return 1.0
  centre = data.subtree_com[1]
  reach = np.linalg.norm(data.geom_xpos[robot] - centre, axis=1) + model.geom_rbound[robot]
  return max(float(reach.max()), 0.25)


def _renderer(mujoco, model, width: int, height: int):
  if width > model.vis.global_.offwidth or height > model.vis.global_.offheight:
    model.vis.global_.offwidth, model.vis.global_.offheight = max(width, 640), max(height, 480)
  try:
    return mujoco.Renderer(model, height=height, width=width)
  except mujoco.FatalError as exc:  # the GL backend's framebuffer size limit
    raise ValueError(
      f"--width {width} --height {height}: no offscreen framebuffer of that size ({exc}); render smaller frames"
    ) from None


def even_light(model) -> None:
  """Lighting for a top view of a flat arena (point_nav's): without specular highlights, the light
  straight above the floor washed its centre out to white, and softer diffuse light. Visual
  properties only: the physics does not read them."""
  model.mat_specular[:] = 0.0
  model.light_specular[:] = 0.0
  model.light_diffuse[:] = 0.5
  model.vis.headlight.diffuse[:] = 0.3
  model.vis.headlight.ambient[:] = 0.3


def trail(frames: np.ndarray, marks: int = 16) -> np.ndarray:
  """One image [H, W, 3] of frames [T, H, W, 3] filmed by a fixed camera: the last frame with what
  moved drawn in at `marks` earlier times, fainter the earlier (a contact sheet of the last frame
  alone showed only where each skill ended). What moved: pixels far from the per-pixel median over
  time, which is the still background."""
  steps = len(frames)
  if steps < 2:
    return frames[-1].copy()
  background = np.median(frames[:: max(1, steps // 64)], axis=0)
  out = frames[-1].astype(np.float32)
  times = np.unique(np.linspace(0, steps - 1, marks + 1).astype(int))[:-1]
  for i, t in enumerate(times):
    moved = np.abs(frames[t].astype(np.float32) - background).sum(-1) > 48
    alpha = 0.3 + 0.6 * (i + 1) / len(times)
    out[moved] = (1 - alpha) * out[moved] + alpha * frames[t][moved]
  return out.round().astype(np.uint8)


def render_frames(
  model, qpos: np.ndarray, qvel: np.ndarray, width: int, height: int, camera, desc: str, progress: bool = True
) -> np.ndarray:
  """Frames [T, H, W, 3] of one world's states; the renderer is closed before returning."""
  import mujoco

  data = mujoco.MjData(model)
  renderer = _renderer(mujoco, model, width, height)
  try:
    cam = _camera(mujoco, model, camera)
    frames = np.empty((len(qpos), height, width, 3), dtype=np.uint8)
    for t in tqdm.trange(len(qpos), desc=desc, leave=False, unit="frame", disable=not progress):
      data.qpos[:], data.qvel[:] = qpos[t], qvel[t]
      mujoco.mj_forward(model, data)
      renderer.update_scene(data, camera=cam)
      frames[t] = renderer.render()
  finally:
    renderer.close()
  return frames


def write_video(path: pathlib.Path, frames: np.ndarray, fps: int) -> None:
  import imageio.v2 as imageio

  with atomic_path(path) as tmp:
    # macro_block_size=1: no resizing to multiples of 16; yuv420p (even sizes, checked) plays in every browser.
    with imageio.get_writer(
      tmp,
      format="FFMPEG",
      mode="I",
      fps=fps,
      codec="libx264",
      macro_block_size=1,
      pixelformat="yuv420p",
      output_params=["-movflags", "+faststart"],
    ) as writer:
      for frame in frames:
        writer.append_data(frame)
    if tmp.stat().st_size == 0:  # imageio does not raise when ffmpeg fails; nothing empty is put in place
      raise ValueError(
        f"{path.name}: ffmpeg wrote no video (its messages are above); check --width, --height and --fps"
      )


def stamp(frames: np.ndarray, text: str) -> np.ndarray:
  """The frames [T, H, W, 3] with `text` written into their top-left corner (white on a dark box)."""
  from PIL import Image, ImageDraw

  mask = Image.new("L", (8 * len(text) + 6, 14))
  ImageDraw.Draw(mask).text((3, 1), text, fill=255)
  m = np.asarray(mask)[: frames.shape[1], : frames.shape[2]] > 0
  out = frames.copy()
  box = out[:, : m.shape[0], : m.shape[1]]
  box[:] = box // 3  # darken the box so the label reads on any background
  box[:, m] = 255
  return out


GRID_MAX_WIDTH = 1920  # px: with many skills the grid's tiles shrink, so it stays a playable video that fits in memory


class Grid:
  """One video tiling equally long videos [T, H, W, 3], filled a skill at a time: the frames of
  each skill need not all be held at once (50 skills x 1000 steps at 320 x 240 are 11.5 GB)."""

  def __init__(self, n: int, steps: int, height: int, width: int):
    self.cols = int(np.ceil(np.sqrt(n)))
    rows = int(np.ceil(n / self.cols))
    self.stride = max(1, int(np.ceil(self.cols * width / GRID_MAX_WIDTH)))  # every stride-th pixel of a tile
    self.h, self.w = -(-height // self.stride), -(-width // self.stride)
    even = lambda x: x + x % 2  # noqa: E731  (H.264 in yuv420p)
    self.frames = np.zeros((steps, even(rows * self.h), even(self.cols * self.w), 3), dtype=np.uint8)
    self._next = 0

  def add(self, frames: np.ndarray, label: str) -> None:
    r, c = divmod(self._next, self.cols)
    tile = stamp(np.ascontiguousarray(frames[:, :: self.stride, :: self.stride]), label)
    self.frames[:, r * self.h : (r + 1) * self.h, c * self.w : (c + 1) * self.w] = tile
    self._next += 1


def render(cfg: RenderConfig, folder: pathlib.Path | None = None) -> dict[str, pathlib.Path]:
  """The videos and contact sheet into `folder` (report's own), or by default a fresh folder under
  --out: OUT/render-RUN-DATE-TIME, never the run's or the bundle's folder."""
  cfg.validate()
  choose_backend(cfg.gl)  # before mujoco makes a GL context
  import imageio.v2 as imageio
  import mujoco

  source = pathlib.Path(cfg.source)
  if folder is None:
    named = source.resolve().name if source.is_dir() and not (source / "manifest.json").exists() else source.name
    folder = outputs.run_dir(cfg.out, cfg.run_name, f"render-{outputs.safe_stem(named)}", cfg.overwrite)
  bundle = resolve_bundle(cfg.source)
  device = resolve_device(cfg.device)
  frozen = FrozenSkills.load(bundle, device)
  skills = list(dict.fromkeys(cfg.skills)) or list(range(frozen.num_skills))  # one video per skill, in the order given
  bad = [z for z in skills if not 0 <= z < frozen.num_skills]
  if bad:
    raise ValueError(f"--skills must lie in [0, {frozen.num_skills}) (got {bad})")
  env, qpos, qvel, _ = record_states(
    frozen,
    skills,
    cfg.steps or min(frozen.env_kwargs()["max_episode_steps"], 200),
    device,
    cfg.seed,
    progress=cfg.progress,
  )
  # An unknown camera or a size the GL backend refuses fails before any frame, not under a progress bar.
  fixed = _fixed_camera(mujoco, env.mj_model, _camera(mujoco, env.mj_model, cfg.camera))
  if _camera(mujoco, env.mj_model, None) == "top":  # a flat arena seen from above
    even_light(env.mj_model)
  _renderer(mujoco, env.mj_model, cfg.width, cfg.height).close()
  out = folder
  print(f"render: {len(skills)} skill videos, writing to {out}", flush=True)
  out.mkdir(parents=True, exist_ok=True)
  fps = cfg.fps or max(1, round(1.0 / env.dt))
  written, tiles = {}, Grid(len(skills), len(qpos), cfg.height, cfg.width)
  for w, z in enumerate(tqdm.tqdm(skills, desc="rendering skills", unit="skill", disable=not cfg.progress)):
    frames = render_frames(
      env.mj_model, qpos[:, w], qvel[:, w], cfg.width, cfg.height, cfg.camera, f"skill {z}", cfg.progress
    )
    write_video(out / f"skill_{z:02d}.mp4", frames, fps)
    written[f"skill_{z:02d}"] = out / f"skill_{z:02d}.mp4"
    tiles.add(frames, f"skill {z}")
    del frames
  write_video(out / "grid.mp4", tiles.frames, fps)
  with atomic_path(out / "contact_sheet.png") as tmp:
    # From a fixed camera, the paths the skills took; a tracking camera's frames keep no common background.
    imageio.imwrite(tmp, trail(tiles.frames) if fixed else tiles.frames[-1], format="png")
  written.update(grid=out / "grid.mp4", contact_sheet=out / "contact_sheet.png")
  print(f"wrote {len(skills)} skill videos, grid.mp4 and contact_sheet.png to {out}")
  return written
