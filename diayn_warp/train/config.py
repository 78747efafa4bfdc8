"""Training configuration: one typed dataclass; its field docstrings are the `--help` text."""

from __future__ import annotations

import dataclasses
import json
import pathlib
import time
import types
import typing
from collections.abc import Callable, Collection
from typing import Annotated, Literal, get_args

from diayn_warp.checks import SEED_LIMIT, Limit, batch_fits_buffer, check_integers, check_limits, flag, output_folder
from diayn_warp.diayn.config import DiscriminatorConfig, SACConfig

# Small CPU defaults that learn point_nav in a couple of minutes on 2 cores; GPU defaults for
# thousands of worlds. Every value can be overridden on the command line.
_PRESETS = {
  "cpu": dict(worlds=16, batch_size=256, updates_per_iteration=2, learning_starts=2_000, buffer_size=200_000),
  "cuda": dict(worlds=4096, batch_size=4096, updates_per_iteration=1, learning_starts=100_000, buffer_size=1_000_000),
}
_POINT_NAV = dict(skills=6, steps=20_000, log_interval=4_000)
# --preset locomotion: the locomotion study's settings whose skills moved most (docs/results.md, "Skills
# that move": hc-vx-ln-z0.6-d-f0.15 and ant-vxy-ln-z0.2-d through the noisy channel, at 4096 worlds x 32 updates,
# the same update-to-data ratio as 1024 x 8 and about 1.5x the updates/s). Top-level fields, then
# "sac." / "disc." ones.
_FAST_LN = {
  "worlds": 4096,
  "updates_per_iteration": 32,
  "batch_size": 8192,
  "buffer_size": 4_000_000,  # ~1000 steps of each world, as 1M rows at 1024 (the worlds' episodes run in step)
  "compile_update": True,
  "bf16": True,
  "cublaslt": True,
  "sac.autotune_alpha": True,
  "sac.critic_layer_norm": True,
}
LOCOMOTION = {
  # qvel[0], the root's x-velocity, through a 0.6 m/s noisy channel that narrows to 0.15 m/s between
  # 10 M and 16 M env steps (held open, it spreads the skills' speeds to a ladder past +6 m/s)
  "half_cheetah": {**_FAST_LN, "disc.input": "indices", "disc.indices": (8,),
                   "disc.noise": 0.6, "disc.noise_decay": (10_000_000, 16_000_000), "disc.noise_final": 0.15},
  # qvel[0:2], the x-y velocity, through 0.2 m/s closing between 25 M and 40 M; 20 skills, where 10
  # left half of them at the start (legs 16 and 19); checkpoints of its 3.6 GB buffer every 20 M env steps
  "ant": {**_FAST_LN, "skills": 20, "disc.input": "indices", "disc.indices": (13, 14),
          "disc.noise": 0.2, "disc.noise_decay": (25_000_000, 40_000_000), "checkpoint_interval": 20_000_000},
}  # fmt: skip
# A preset's discriminator settings that are in its input's units: another --disc.input drops them.
_PRESET_INPUT_SETTINGS = ("indices", "noise", "noise_decay", "noise_final")
Preset = Literal["none", "locomotion"]
PRESETS: tuple[str, ...] = get_args(Preset)


@dataclasses.dataclass
class TrainConfig:
  """Train a set of DIAYN skills on a batched MuJoCo-Warp env."""

  env: str = "point_nav"
  """Registered env: point_nav, half_cheetah, hopper, walker2d, ant, humanoid, cheetah_hurdle (half_cheetah on the hurdle track of the cheetah_hurdle task)."""
  skills: Annotated[int, Limit(low=2)] | None = None
  """Number of skills K, p(z) uniform; default: 50 (paper), 6 on point_nav."""
  worlds: Annotated[int, Limit(low=1)] | None = None
  """Parallel worlds; default: 4096 on CUDA, 16 on CPU."""
  steps: Annotated[int, Limit(low=1)] | None = None
  """Total env steps (transitions over all worlds); default: 20k on point_nav, 50M elsewhere (on --resume: the run's, and a new value moves its end)."""
  device: str | None = None
  """'cpu', 'cuda' or 'cuda:N'; default: cuda if available, else cpu."""
  seed: Annotated[int, SEED_LIMIT] = 0
  """Seed of torch, the env's reset noise and the skill draws."""
  out: str = "runs"
  """Folder that holds run directories."""
  run_name: str | None = None
  """Run directory name under --out; default: ENV-seedSEED-DATE-TIME."""
  time_limit: float | None = None
  """Stop after this many seconds of wall time from the run's start (kernel compilation and graph capture included): the step in flight finishes, the skills are evaluated once more, a checkpoint is written and the bundle exported (leave a margin for that and for imports); --resume continues. For jobs with a time slot."""
  resume: str | None = None
  """Continue the run in this directory from its latest checkpoint, with the config it saved: a flag not given keeps the run's value, except --time-limit, --progress, --export, --report and --torch-threads (their defaults apply). A resume takes only --steps, --time-limit, --device, --progress, --export, --report, --keep-checkpoints, --save-buffer, --torch-threads and the --cuda-graphs / --env-graph / --compile-update / --compile-autotune / --cublaslt switches; other flags are refused."""
  max_episode_steps: Annotated[int, Limit(low=1, high=2**31 - 1)] | None = None  # Warp counts steps in int32
  """Episode time limit in env steps; default: the env's (v5: 1000; point_nav: 100)."""
  include_xy: bool | None = None
  """Keep x-y positions in the observation; default: the env's (v5 excludes them)."""
  terminate_when_unhealthy: bool | None = None
  """End an episode when the body leaves the env's healthy range (Gymnasium v5's rule), in training and evaluation; default: the env's (on for hopper, walker2d, ant, humanoid). Off (--terminate-when-unhealthy False), an episode always runs to its time limit: a skill can't end its episode to escape a low reward."""
  batch_size: Annotated[int, Limit(low=1)] | None = None
  """Replayed rows per gradient update; default: 4096 on CUDA, 256 on CPU."""
  updates_per_iteration: Annotated[int, Limit(low=0)] | None = None
  """Gradient updates per collected batch (one env step of every world); default: 1 on CUDA, 2 on CPU."""
  learning_starts: Annotated[int, Limit(low=0)] | None = None
  """Transitions collected with random actions before updates begin; default: 100,000 on CUDA, 2,000 on CPU."""
  buffer_size: Annotated[int, Limit(low=1)] | None = None
  """Replay capacity in transitions; default: 1,000,000 on CUDA, 200,000 on CPU."""
  log_interval: Annotated[int, Limit(low=1)] | None = None
  """Env steps between evaluations / log lines; default: 4,000 on point_nav, else max(steps / 10, worlds)."""
  checkpoint_interval: Annotated[int, Limit(low=1)] | None = None
  """Env steps between checkpoints; default: the log interval. The loop pauses only to copy the state to the host; the file is written on a thread."""
  keep_checkpoints: Annotated[int, Limit(low=1)] = 2
  """Checkpoints kept in RUN_DIR/checkpoints (older ones are removed)."""
  save_buffer: bool = True
  """Put the replay buffer into checkpoints (off for very large runs; a resume then refills it)."""
  eval_episodes_per_skill: Annotated[int, Limit(low=1)] = 2
  """Fresh rollouts per skill at every evaluation (deterministic actions)."""
  eval_steps: Annotated[int, Limit(low=1)] | None = None
  """Env steps per evaluation rollout at most (each world scores its first episode only); default: the episode length."""
  progress: bool = True
  """Show a progress bar."""
  export: bool = True
  """Write the skill bundle RUN_DIR/library.skills at the end of the run (the diayn-warp train command does; from Python, call diayn_warp.bundle.export(result.checkpoint, path) after train)."""
  report: bool = True
  """Write RUN_DIR/report.html (curves, per-skill table, trace plot) after the export (the command does; from Python: diayn_warp.viz.report.report)."""
  cuda_graphs: bool = True
  """On CUDA, capture one collection step and one update as CUDA graphs (off: eager, same math)."""
  env_graph: bool = True
  """Record the env step once and replay it (a CUDA graph, or Warp's CPU replay); off: launch its kernels every step (same results, slower)."""
  tf32: bool = True
  """Allow TF32 tensor-core matmuls on CUDA (float32 storage, 10-bit mantissa products)."""
  bf16: bool = False
  """Run the networks' forward passes in the update under bfloat16 autocast (CUDA only)."""
  compile_update: bool = False
  """torch.compile the update's inputs and its critic, actor and discriminator losses (fewer, fused kernels; compiling takes a minute or more at the first update)."""
  compile_autotune: bool = False
  """With --compile-update on CUDA: benchmark Triton matrix-product templates with fused epilogues against cuBLAS while compiling (inductor's max_autotune_gemm; a few minutes more compile; on an H100 the update is slower with it than without: docs/benchmarks.md)."""
  cublaslt: bool = False
  """On CUDA, prefer cuBLASLt to cuBLAS for matrix products (torch.backends.cuda.preferred_blas_library; for the whole process)."""
  torch_threads: Annotated[int, Limit(low=1)] | None = None
  """torch's CPU threads on a CPU run (for the whole process); default: $DIAYN_WARP_TORCH_THREADS, else 1, beside Warp's single-threaded CPU kernels (docs/benchmarks.md). GPU runs keep torch's default."""
  preset: Preset = "none"
  """Settings the other flags are read over: locomotion (half_cheetah or ant on CUDA: skills that move; 4096 worlds x 32 updates per collected batch, batch 8192, a 4M-row buffer, the compiled bf16 update, alpha tuned, LayerNorm critics, and the discriminator on the root's velocity through a noisy channel: half_cheetah the x-velocity, --disc.noise 0.6 --disc.noise-decay 10000000 16000000 --disc.noise-final 0.15 (it narrows); ant (20 skills) the x-y velocity, --disc.noise 0.2 --disc.noise-decay 25000000 40000000 (it closes); another --disc.input drops these; docs/results.md) or none. From Python: TrainConfig(env=..., preset=...).preset_start()."""
  sac: SACConfig = dataclasses.field(default_factory=SACConfig)
  disc: DiscriminatorConfig = dataclasses.field(default_factory=DiscriminatorConfig)

  def preset_start(self) -> TrainConfig | None:
    """The config a command line with --preset is read over: the defaults with the preset's settings
    for this env (and this config's env, device and preset); None for --preset none."""
    if self.preset not in PRESETS:
      raise ValueError(f"--preset must be one of {', '.join(PRESETS)} (got {self.preset!r})")
    if self.preset == "none":
      return None
    if self.env not in LOCOMOTION:
      raise ValueError(f"--preset {self.preset} is measured on {', '.join(LOCOMOTION)} only (not {self.env}): drop it")
    cfg = TrainConfig(env=self.env, device=self.device, preset=self.preset)
    for key, value in LOCOMOTION[self.env].items():
      group, _, name = key.rpartition(".")
      setattr(getattr(cfg, group) if group else cfg, name, value)
    return cfg

  def over_preset(self, start: TrainConfig) -> TrainConfig:
    """This command line's config, read over `start` (preset_start's): where it picks another
    --disc.input than the preset's, the preset's settings for its own input (indices, noise and its
    decay, all in that input's units) give way to the defaults unless the command line sets them too;
    one that drops the decay (--disc.noise-decay None) drops the preset's floor, where the decay ended."""
    given = self.differences(start)
    if "disc.input" not in given:
      if "disc.noise_decay" in given and self.disc.noise_decay is None and "disc.noise_final" not in given:
        return dataclasses.replace(self, disc=dataclasses.replace(self.disc, noise_final=0.0))
      return self
    plain = DiscriminatorConfig()
    kept = {name: getattr(self.disc, name) for name in _PRESET_INPUT_SETTINGS if f"disc.{name}" in given}
    defaults = {name: getattr(plain, name) for name in _PRESET_INPUT_SETTINGS}
    return dataclasses.replace(self, disc=dataclasses.replace(self.disc, **{**defaults, **kept}))

  def preset_warnings(self, start: TrainConfig) -> list[str]:
    """Lines to warn with for this command line read over `start` (preset_start's): --worlds moved
    without --updates-per-iteration changes the update-to-data ratio the preset was measured at."""
    given = self.differences(start)
    if "worlds" not in given or "updates_per_iteration" in given or not self.updates_per_iteration:
      return []
    measured = start.worlds / start.updates_per_iteration  # env steps per update
    now = self.worlds / self.updates_per_iteration
    keep = max(1, round(self.worlds / measured))
    return [
      f"--worlds {self.worlds} under --preset {self.preset} keeps its {self.updates_per_iteration} updates per "
      f"collected batch: one update per {now:g} env steps, where the preset was measured at one per {measured:g}; "
      f"--updates-per-iteration {keep} keeps that ratio"
    ]

  def episode_options(self) -> dict:
    """The BatchedEnv settings that shape an episode, shared by the training and evaluation envs."""
    return dict(
      max_episode_steps=self.max_episode_steps,
      include_xy=self.include_xy,
      terminate_when_unhealthy=self.terminate_when_unhealthy,
    )

  def resolved(self) -> TrainConfig:
    """A copy with every default filled in for this env and device, validated."""
    from diayn_warp.sim import get_spec, resolve_device  # here: the CLI parses with this module before importing warp

    spec = get_spec(self.env)  # raises UnknownEnvError naming the choices
    check_integers(self)  # before the defaults' arithmetic
    device = resolve_device(self.device)
    output_folder("out", self.out)
    # Explicit values are checked before defaults fill the rest: a 0 must not read as "the default".
    check_limits(self)
    if self.run_name is not None and (
      not self.run_name or self.run_name in (".", "..") or "/" in self.run_name or "\\" in self.run_name
    ):
      raise ValueError(
        f"--run-name {self.run_name!r}: a run name is one folder name under --out (no '/' or '\\', not '.' or '..')"
      )
    preset = dict(_PRESETS["cuda" if device.startswith("cuda") else "cpu"])
    preset.update(skills=50, steps=50_000_000)
    if self.env == "point_nav":
      preset.update(_POINT_NAV)
    cfg = dataclasses.replace(self, device=device)
    for key, value in preset.items():
      if getattr(cfg, key, None) is None:
        setattr(cfg, key, value)
    if cfg.max_episode_steps is None:
      cfg.max_episode_steps = spec.max_episode_steps
    if cfg.log_interval is None:
      cfg.log_interval = max(cfg.steps // 10, cfg.worlds)
    if cfg.checkpoint_interval is None:
      cfg.checkpoint_interval = cfg.log_interval
    if cfg.eval_steps is None:
      cfg.eval_steps = cfg.max_episode_steps
    if cfg.run_name is None:
      cfg.run_name = f"{cfg.env}-seed{cfg.seed}-{time.strftime('%Y%m%d-%H%M%S')}"
    # Settings that would do nothing, refused for a new run only (a saved one may continue on a CPU).
    if cfg.preset != "none" and not device.startswith("cuda"):
      raise ValueError(
        f"--preset {cfg.preset} is for a CUDA device (its update is compiled bf16): use --device cuda, or drop it"
      )
    if cfg.bf16 and not device.startswith("cuda"):
      raise ValueError(
        f"--bf16 is bfloat16 autocast on CUDA and does nothing on {device}: drop it, or use --device cuda"
      )
    if cfg.sac.target_entropy is not None and not cfg.sac.autotune_alpha:
      raise ValueError("--sac.target-entropy is what --sac.autotune-alpha tunes alpha towards: pass both, or drop it")
    if (pathlib.Path(cfg.out) / cfg.run_name).is_file():
      raise ValueError(
        f"--run-name {cfg.run_name}: {pathlib.Path(cfg.out) / cfg.run_name} is a file; choose another run name"
      )
    cfg.validate()
    return cfg

  def validate(self) -> None:
    check_integers(self)
    check_limits(self)  # the ranges declared beside the fields
    if self.compile_autotune and not self.compile_update:
      raise ValueError("--compile-autotune tunes the compiled update: pass --compile-update too")
    if self.compile_autotune and not self.device.startswith("cuda"):
      raise ValueError("--compile-autotune tunes CUDA matrix products: use it with --device cuda")
    if self.cublaslt and not self.device.startswith("cuda"):
      raise ValueError("--cublaslt chooses the CUDA matrix-product library: use it with --device cuda, or drop it")
    if self.time_limit is not None and not self.time_limit > 0:
      raise ValueError(f"--time-limit must be a positive number of seconds (got {self.time_limit})")
    batch_fits_buffer(self.batch_size, self.buffer_size)
    if self.buffer_size < self.worlds:
      raise ValueError(f"--buffer-size ({self.buffer_size}) must hold one step of every world ({self.worlds})")
    self.sac.validate()
    waiting = (self.sac.n_step - 1) * self.worlds  # the newest rows, whose n - 1 next steps are not in yet
    if waiting and self.buffer_size < self.batch_size + waiting:
      raise ValueError(
        f"--buffer-size ({self.buffer_size}) must hold --batch-size ({self.batch_size}) rows beside the newest "
        f"{waiting}, which wait for their next steps under --sac.n-step {self.sac.n_step}: no update could run"
      )
    self.disc.validate()

  # What a --resume command may set: how and where the run continues. The rest is the saved run's.
  RESUME_SETTINGS = (
    "steps",
    "time_limit",
    "device",
    "progress",
    "export",
    "report",
    "keep_checkpoints",
    "save_buffer",
    "cuda_graphs",
    "env_graph",
    "compile_update",
    "compile_autotune",
    "cublaslt",
    "torch_threads",
  )
  # Of those, the ones a resume keeps from the run unless its command sets them (the others are the command's own).
  _RESUME_KEPT = (
    "keep_checkpoints",
    "save_buffer",
    "cuda_graphs",
    "env_graph",
    "compile_update",
    "compile_autotune",
    "cublaslt",
  )
  _CUDA_ONLY = ("compile_autotune", "cublaslt")  # validate() refuses them on another device

  def resume_command(self, run_dir: str) -> TrainConfig:
    """The config a --resume of this saved run starts from before its command line is read (the
    CLI parses with it as the default): the run's, except the settings each resume takes from its own
    command (RESUME_SETTINGS less the kept ones), which are at their defaults."""
    default = TrainConfig()
    own = {name: getattr(default, name) for name in self.RESUME_SETTINGS if name not in self._RESUME_KEPT}
    return dataclasses.replace(self, resume=str(run_dir), **own)

  def differences(self, other: TrainConfig) -> set[str]:
    """The fields whose values differ between this config and `other`, dotted for the groups ("sac.lr")."""
    names = set()
    for field in dataclasses.fields(self):
      mine, theirs = getattr(self, field.name), getattr(other, field.name)
      if dataclasses.is_dataclass(mine):
        names |= {
          f"{field.name}.{f.name}" for f in dataclasses.fields(mine) if getattr(mine, f.name) != getattr(theirs, f.name)
        }
      elif mine != theirs:
        names.add(field.name)
    return names

  def resumed_by(self, command: TrainConfig, given: Collection[str] = ()) -> TrainConfig:
    """This saved run's config as a --resume `command` continues it: the run's science stays; how
    and where it executes comes from the command (RESUME_SETTINGS). A flag that would change the
    science is refused; `given` names the fields set on the command line (see resume_conflicts).
    The switches and housekeeping in _RESUME_KEPT are the command's where it sets them (given, or
    away from their defaults), else the run's: a run compiled with --compile-update stays compiled."""
    conflicts = command.resume_conflicts(self, given)
    if conflicts:
      raise ValueError(
        f"--resume continues {command.resume} as it was configured: drop {', '.join(conflicts)} "
        f"(a resume takes only {', '.join(map(flag, self.RESUME_SETTINGS))}), or start a new run"
      )
    from diayn_warp.sim import resolve_device

    if command.device is not None:
      device = resolve_device(command.device)
    else:
      try:
        device = resolve_device(self.device)
      except ValueError as exc:
        raise ValueError(
          f"{command.resume} was trained on {self.device}, which this machine cannot run ({exc.args[0]}); "
          "pass --device to continue it on another"
        ) from None
    default = TrainConfig()
    sets = lambda name: name in given or getattr(command, name) != getattr(default, name)  # noqa: E731
    kept = {name: getattr(command if sets(name) else self, name) for name in self._RESUME_KEPT}
    if not device.startswith("cuda"):  # a CUDA run continued elsewhere: its CUDA-only switches do nothing there
      kept.update({name: False for name in self._CUDA_ONLY if not sets(name)})
    if not kept["compile_update"] and not sets("compile_autotune"):
      kept["compile_autotune"] = False  # it tunes the compiled update, which --no-compile-update turned off
    own = {
      name: getattr(command, name)
      for name in self.RESUME_SETTINGS
      if name not in ("steps", "device", *self._RESUME_KEPT)
    }
    steps = self.steps if command.steps is None else command.steps  # a new total moves the run's end
    cfg = dataclasses.replace(self, steps=steps, resume=command.resume, device=device, **kept, **own)
    cfg.validate()
    return cfg

  def resume_conflicts(self, saved: TrainConfig, given: Collection[str] = ()) -> list[str]:
    """The flags of this --resume command that would change the saved run: set to something other
    than the saved value, either away from their default or named in `given` (the fields the
    command line set, "seed", "sac.lr": `--seed 0` on a run saved with seed 5 is refused too)."""
    default, conflicts = TrainConfig(), []
    for field in dataclasses.fields(self):
      name = field.name
      if name in self.RESUME_SETTINGS or name == "resume":
        continue
      mine, base, kept = getattr(self, name), getattr(default, name), getattr(saved, name)
      if dataclasses.is_dataclass(mine):  # sac. / disc.: flag by flag
        conflicts += [
          flag(f"{name}.{f.name}", getattr(mine, f.name))
          for f in dataclasses.fields(mine)
          if (getattr(mine, f.name) != getattr(base, f.name) or f"{name}.{f.name}" in given)
          and getattr(mine, f.name) != getattr(kept, f.name)
        ]
      elif (mine != base or name in given) and mine != kept:
        conflicts.append(flag(name, mine))
    return conflicts

  def to_json(self) -> dict:
    return dataclasses.asdict(self)

  @classmethod
  def from_json(cls, data: dict, source: str = "the config") -> TrainConfig:
    """A config saved by to_json; `source` (a path, a checkpoint) names it in the error a foreign
    or damaged one gets."""
    try:
      data = _known_fields(cls, data, "")
      sac, disc = (
        kind(**_known_fields(kind, data.pop(name), f"{name}."))
        for name, kind in (("sac", SACConfig), ("disc", DiscriminatorConfig))
      )
      config = cls(**data, sac=sac, disc=disc)
    except KeyError as exc:
      raise ValueError(f"{source}: not a diayn-warp train config (no field {exc})") from None
    except TypeError as exc:
      raise ValueError(f"{source}: not a diayn-warp train config ({exc})") from None
    # Here, not later: validate() would name a command-line flag for a value that came from the file.
    for prefix, group in (("", config), ("sac.", config.sac), ("disc.", config.disc)):
      problem = _type_problem(group)
      if problem:
        name, want, value = problem
        raise ValueError(f"{source}: field {prefix}{name} must be {want} (got {type(value).__name__} {value!r})")
    return config

  def filled_in(self, data: dict) -> list[str]:
    """This config's fields (`name = value`) that `data`, the JSON it was read from, lacks: ones
    added since the run was saved, at this version's defaults."""
    return [
      f"{prefix}{f.name} = {getattr(group, f.name)!r}"
      for prefix, group, saved in (
        ("", self, data),
        ("sac.", self.sac, data["sac"]),
        ("disc.", self.disc, data["disc"]),
      )
      for f in dataclasses.fields(group)
      if f.name not in saved
    ]

  @classmethod
  def load(cls, run_dir: str | pathlib.Path) -> tuple[TrainConfig, list[str]]:
    """A run directory's config, and the fields its config.json lacks (see filled_in)."""
    path = pathlib.Path(run_dir) / "config.json"
    if not path.is_file():
      run = pathlib.Path(run_dir).parent
      if (run / "config.json").is_file():  # RUN/checkpoints or RUN/library.skills
        raise FileNotFoundError(f"{run_dir} is inside the run directory {run}: pass --resume {run}")
      raise FileNotFoundError(f"{path} not found: --resume needs a run directory written by diayn-warp train")
    try:
      data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
      raise ValueError(
        f"{path}: not valid JSON ({exc}); restore it from a checkpoint's config or start a new run"
      ) from None
    config = cls.from_json(data, source=str(path))
    return config, config.filled_in(data)


def _known_fields(kind, data, prefix: str) -> dict:
  """`data`'s fields for the dataclass `kind` (lists as tuples), refusing fields it does not have."""
  if not isinstance(data, dict):
    raise TypeError(f"{prefix.rstrip('.') or 'it'} is a JSON {type(data).__name__}, not an object")
  unknown = sorted(set(data) - {field.name for field in dataclasses.fields(kind)})
  if unknown:
    raise TypeError(
      f"unknown field {', '.join(prefix + name for name in unknown)}: saved by another diayn-warp version?"
    )
  return {key: tuple(value) if isinstance(value, list) else value for key, value in data.items()}


def _wanted(hint) -> tuple[str, Callable[[object], bool]]:
  """What a value of a config field's type annotation must be, in words, and its test (JSON's types)."""
  origin, args = typing.get_origin(hint), typing.get_args(hint)
  if hint is type(None):
    return "null", lambda v: v is None
  if hint is bool:
    return "a boolean (true or false)", lambda v: isinstance(v, bool)
  if hint is int:
    return "an integer", lambda v: isinstance(v, int) and not isinstance(v, bool)
  if hint is float:
    return "a number", lambda v: isinstance(v, (int, float)) and not isinstance(v, bool)
  if hint is str:
    return "a string", lambda v: isinstance(v, str)
  if origin is typing.Literal:
    return "one of " + ", ".join(map(repr, args)), lambda v: isinstance(v, str) and v in args
  if origin is tuple:
    each, ok = _wanted(args[0])
    items = each.removeprefix("an ").removeprefix("a ") + "s"
    return f"a list of {items}", lambda v: isinstance(v, tuple) and all(map(ok, v))
  if origin in (typing.Union, types.UnionType):
    parts = [_wanted(a) for a in args]
    return " or ".join(w for w, _ in parts), lambda v: any(ok(v) for _, ok in parts)
  return str(hint), lambda v: True  # a nested config: checked field by field


def _type_problem(config) -> tuple[str, str, object] | None:
  """The first field of a config dataclass whose value is not of its declared type: (name, wanted, value)."""
  hints = typing.get_type_hints(type(config))
  for field in dataclasses.fields(config):
    value = getattr(config, field.name)
    if dataclasses.is_dataclass(value):
      continue
    want, ok = _wanted(hints[field.name])
    if not ok(value):
      return field.name, want, value
  return None
