"""The configs of the commands besides train and export, importable without torch, warp or mujoco:
the CLI parses a command line (and answers --help or a usage error) before it imports what the
command needs. Each command's module re-exports its config (diayn_warp.uses.hrl.HRLConfig, ...)."""

from __future__ import annotations

import dataclasses
from typing import Annotated

import tyro

from diayn_warp.checks import (
  SEED_LIMIT,
  Limit,
  appendable_file,
  at_least,
  batch_fits_buffer,
  check_limits,
  even,
  output_folder,
)


@dataclasses.dataclass
class BestSkillConfig:
  """Rank a bundle's skills by the return they get on a task reward they never saw."""

  bundle: tyro.conf.Positional[Annotated[str, tyro.conf.arg(metavar="BUNDLE")]]
  """Skill bundle (NAME.skills or NAME.skills.zip)."""
  task: str
  """Task: <env>_v5 (the reward of the env's Gymnasium v5 twin; point_nav has none), point_nav_x, point_nav_goal, cheetah_hurdle, ant_navigation."""
  episodes: Annotated[int, Limit(low=1)] = 4
  """Episodes per skill (parallel worlds, different reset noise)."""
  steps: Annotated[int, Limit(low=1)] | None = None
  """Episode length; default: the bundle's."""
  device: str | None = None
  """'cpu', 'cuda' or 'cuda:N'; default: cuda if available, else cpu."""
  seed: Annotated[int, SEED_LIMIT] = 0
  """Seed of the reset noise."""
  out: str = "runs"
  """Folder that holds the result folders."""
  run_name: str | None = None
  """Result folder under --out; default: best-skill-TASK-DATE-TIME (it holds best_skill.json)."""
  overwrite: bool = False
  """Write into an existing --run-name that holds an earlier result (otherwise refused)."""
  progress: bool = True
  """Show a progress bar."""

  def validate(self) -> None:
    check_limits(self)
    _output(self)


@dataclasses.dataclass
class FinetuneConfig:
  """Fine-tune a skill on a task reward (or, with --from-scratch, train SAC from random weights)."""

  bundle: tyro.conf.Positional[Annotated[str, tyro.conf.arg(metavar="BUNDLE")]]
  """Skill bundle (NAME.skills or NAME.skills.zip)."""
  task: str
  """Task (see best-skill)."""
  skill: int | None = None
  """Skill to start from; default: the best one on the task (ranked first)."""
  from_scratch: bool = False
  """Random initial weights instead of the skill's (same budget and schedule otherwise)."""
  fresh_critics: bool = False
  """Start the critics from random weights instead of the bundle's (only the actor is the skill's)."""
  steps: Annotated[int, Limit(low=1)] | None = None
  """Env steps over all worlds; default: 8000 on CPU, 20M on CUDA."""
  worlds: Annotated[int, Limit(low=1)] | None = None
  """Parallel worlds; default: 16 on CPU, 4096 on CUDA."""
  eval_interval: Annotated[int, Limit(low=1)] | None = None
  """Env steps between evaluations; default: steps / 8."""
  eval_episodes: Annotated[int, Limit(low=1)] = 4
  """Fresh episodes per evaluation."""
  batch_size: Annotated[int, Limit(low=1)] = 256
  """Replayed rows per gradient update."""
  updates_per_iteration: Annotated[int, Limit(low=0)] = 2
  """Gradient updates per collected batch (one env step of every world)."""
  learning_starts: Annotated[int, Limit(low=0)] = 1000
  """Transitions before updates (from scratch: collected with random actions)."""
  buffer_size: Annotated[int, Limit(low=1)] = 2_000_000
  """Replay capacity in transitions (at most the step budget)."""
  device: str | None = None
  """'cpu', 'cuda' or 'cuda:N'; default: cuda if available, else cpu."""
  seed: Annotated[int, SEED_LIMIT] = 0
  """Seed of torch, the envs' reset noise and the best-skill search."""
  out: str = "runs"
  """Folder that holds the result folders."""
  run_name: str | None = None
  """Result folder under --out; default: finetune-TASK-DATE-TIME (scratch-TASK-... with --from-scratch), holding the curve (finetune.jsonl / scratch.jsonl), the weights (.safetensors) and the policy (_policy.onnx)."""
  overwrite: bool = False
  """Write into an existing --run-name that holds an earlier result (otherwise refused)."""
  progress: bool = True
  """Show a progress bar."""

  def validate(self) -> None:
    check_limits(self)
    batch_fits_buffer(self.batch_size, self.buffer_size)
    _output(self)


@dataclasses.dataclass
class HRLConfig:
  """Train a meta-controller over a bundle's frozen skills on a task reward."""

  bundle: tyro.conf.Positional[Annotated[str, tyro.conf.arg(metavar="BUNDLE")]]
  """Skill bundle (NAME.skills or NAME.skills.zip)."""
  task: str
  """Task (see best-skill)."""
  k: Annotated[int, Limit(low=1)] = 10
  """Env steps each chosen skill runs before the next choice."""
  worlds: Annotated[int, Limit(low=1)] | None = None
  """Parallel worlds; default: 2048 on CUDA, 16 on CPU."""
  iterations: Annotated[int, Limit(low=1)] = 150
  """PPO iterations (each collects one meta-episode per world); on cheetah_hurdle at k = 10 over leg 12's skills (the preset with its channel closing, PRESET in docs/results.md), 30 cleared 0.2 hurdles per episode and 150 cleared 5.6-6.8; over the current preset's (FLOOR) 150 cleared 0-0.25."""
  hidden: tuple[int, ...] = (64, 64)
  """Meta-controller hidden widths."""
  lr: Annotated[float, Limit(low=0, low_open=True)] = 3e-3
  """Adam learning rate of the meta-controller."""
  gamma: Annotated[float, Limit(low=0.0, high=1.0, interval=True)] = 0.99
  """Discount per decision (one every k env steps)."""
  gae_lambda: Annotated[float, Limit(low=0.0, high=1.0, interval=True)] = 0.95
  """GAE's lambda: 0 is one-step TD advantages, 1 Monte Carlo returns."""
  clip: Annotated[float, Limit(low=0, low_open=True)] = 0.2
  """PPO's clip range of the probability ratio."""
  epochs: Annotated[int, Limit(low=1)] = 4
  """Gradient steps on each collected batch (the whole batch each time)."""
  entropy: Annotated[float, Limit(low=0)] = 0.01
  """Entropy bonus coefficient."""
  device: str | None = None
  """'cpu', 'cuda' or 'cuda:N'; default: cuda if available, else cpu."""
  seed: Annotated[int, SEED_LIMIT] = 0
  """Seed of torch, the env's reset noise and the random chooser."""
  out: str = "runs"
  """Folder that holds the result folders."""
  run_name: str | None = None
  """Result folder under --out; default: hrl-TASK-DATE-TIME, holding meta_controller.onnx, hrl.json and curve.jsonl."""
  overwrite: bool = False
  """Write into an existing --run-name that holds an earlier result (otherwise refused)."""
  progress: bool = True
  """Show a progress bar."""

  def validate(self) -> None:
    check_limits(self)
    if not self.hidden or min(self.hidden) < 1:
      raise ValueError(f"--hidden needs one or more positive widths (got {self.hidden})")
    _output(self)


@dataclasses.dataclass
class ImitateConfig:
  """Infer which skill an expert's states came from, report the posterior, and imitate it."""

  bundle: tyro.conf.Positional[Annotated[str, tyro.conf.arg(metavar="BUNDLE")]]
  """Skill bundle (NAME.skills or NAME.skills.zip)."""
  expert: str
  """Expert trajectory .npz with obs [T, obs_dim] and com_xy [T, 2], or a folder of them."""
  device: str | None = None
  """'cpu', 'cuda' or 'cuda:N'; default: cuda if available, else cpu."""
  seed: Annotated[int, SEED_LIMIT] = 0
  """Seed of the imitation rollout's reset noise."""
  out: str = "runs"
  """Folder that holds the result folders."""
  run_name: str | None = None
  """Result folder under --out; default: imitate-BUNDLE-DATE-TIME (it holds imitation.json)."""
  overwrite: bool = False
  """Write into an existing --run-name that holds an earlier result (otherwise refused)."""
  progress: bool = True
  """Show a progress bar."""

  def validate(self) -> None:
    check_limits(self)
    _output(self)


@dataclasses.dataclass
class MakeExpertsConfig:
  """Write scripted expert trajectories: noisy rollouts of every skill of a bundle."""

  bundle: tyro.conf.Positional[Annotated[str, tyro.conf.arg(metavar="BUNDLE")]]
  """Skill bundle."""
  out: str
  """Folder for expert_SKILL_EPISODE.npz files."""
  episodes: Annotated[int, Limit(low=1)] = 3
  """Trajectories per skill."""
  noise: Annotated[float, Limit(low=0)] = 0.3
  """Std of the Gaussian action noise (in action units)."""
  steps: Annotated[int, Limit(low=1)] | None = None
  """Trajectory length; default: the bundle's episode length."""
  device: str | None = None
  """'cpu', 'cuda' or 'cuda:N'; default: cuda if available, else cpu."""
  seed: Annotated[int, SEED_LIMIT] = 1000
  """Seed (use one the evaluation did not, so the experts are held out)."""
  overwrite: bool = False
  """Write into an --out folder that already holds expert files (otherwise refused)."""
  progress: bool = True
  """Show a progress bar."""

  def validate(self) -> None:
    check_limits(self)
    output_folder("out", self.out)


@dataclasses.dataclass
class RenderConfig:
  """Render skills of a bundle (or of a run directory's library.skills) to mp4 videos."""

  source: tyro.conf.Positional[Annotated[str, tyro.conf.arg(metavar="BUNDLE|RUN")]]
  """A bundle or a run directory (its library.skills is used)."""
  skills: tuple[int, ...] = ()
  """Skills to render; default: all."""
  steps: Annotated[int, Limit(low=1)] | None = None
  """Frames per video (env steps); default: min(episode length, 200)."""
  width: Annotated[int, Limit(low=2)] = 320
  """Video width in pixels (even, for H.264)."""
  height: Annotated[int, Limit(low=2)] = 240
  """Video height in pixels (even, for H.264)."""
  camera: str | None = None
  """MJCF camera name; default: tracking the torso (point_nav: the fixed top view)."""
  fps: Annotated[int, Limit(low=1)] | None = None
  """Video frame rate; default: real time (1 / control dt)."""
  gl: str | None = None
  """Offscreen GL backend, egl or osmesa; default: egl with an NVIDIA GPU, else osmesa."""
  device: str | None = None
  """'cpu', 'cuda' or 'cuda:N'; default: cuda if available, else cpu."""
  seed: Annotated[int, SEED_LIMIT] = 0
  """Seed of the env's reset noise."""
  out: str = "runs"
  """Folder that holds the result folders."""
  run_name: str | None = None
  """Result folder under --out; default: render-RUN-DATE-TIME (render-BUNDLE-... for a bundle), holding one mp4 per skill, grid.mp4 and contact_sheet.png."""
  overwrite: bool = False
  """Write into an existing --run-name that holds an earlier result (otherwise refused)."""
  progress: bool = True
  """Show a progress bar."""

  def validate(self) -> None:
    check_limits(self)
    even(width=self.width, height=self.height)
    _output(self)


@dataclasses.dataclass
class ReportConfig:
  """Write RUN_DIR/report.html (training curves, per-skill table, trace plot, videos)."""

  run_dir: tyro.conf.Positional[Annotated[str, tyro.conf.arg(metavar="RUN")]]
  """A run directory written by diayn-warp train."""
  videos: bool = True
  """Render per-skill videos (needs an offscreen GL backend) and embed them."""
  episodes: Annotated[int, Limit(low=1)] = 3
  """Rollouts per skill in the trace plot."""
  steps: Annotated[int, Limit(low=1)] | None = None
  """Rollout length; default: min(episode length, 200)."""
  width: Annotated[int, Limit(low=2)] = 240
  """Video width in pixels (even, for H.264)."""
  height: Annotated[int, Limit(low=2)] = 180
  """Video height in pixels (even, for H.264)."""
  gl: str | None = None
  """Offscreen GL backend for the videos, egl or osmesa; default: egl with an NVIDIA GPU, else osmesa."""
  device: str | None = None
  """'cpu', 'cuda' or 'cuda:N'; default: cuda if available, else cpu."""
  progress: bool = True
  """Show a progress bar."""

  def validate(self) -> None:
    check_limits(self)
    if self.videos:
      even(width=self.width, height=self.height)


@dataclasses.dataclass
class BenchEnvConfig:
  """Measure env steps/s and physics steps/s for a list of world counts."""

  envs: tuple[str, ...] = ("point_nav",)
  """Registered env names."""
  worlds: tuple[int, ...] = (16,)
  """World counts to measure."""
  device: str | None = None
  """'cpu', 'cuda' or 'cuda:N'; default: cuda if available, else cpu."""
  steps: int = 20
  """Env steps per timed round."""
  rounds: int = 5
  """Alternating rounds (bare physics, full env step) per measurement."""
  warmup: int = 10
  """Untimed env steps before measuring (compiles kernels, leaves the initial pose)."""
  out: str | None = None
  """Write the results as JSON lines to this file."""

  def validate(self) -> None:
    if not self.envs or not self.worlds:
      raise ValueError("--envs and --worlds need one or more values each")
    at_least(worlds=(min(self.worlds), 1), steps=(self.steps, 1), rounds=(self.rounds, 1), warmup=(self.warmup, 0))
    from diayn_warp.sim.registry import get_spec

    for name in self.envs:  # every name before the first measurement
      get_spec(name)
    appendable_file("out", self.out)


def _output(cfg) -> None:
  """--out (a folder) and --run-name (one folder name under it), checked before any work."""
  from diayn_warp.outputs import check_run_name

  output_folder("out", cfg.out)
  if cfg.out.endswith(".json"):
    raise ValueError(
      f"--out {cfg.out}: --out is the folder that holds result folders (default runs); "
      "name the result folder with --run-name"
    )
  check_run_name(cfg.run_name)
