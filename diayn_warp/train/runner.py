"""The DIAYN training loop: collect one step of every world, update, evaluate, checkpoint.

The Runner's checkpoint is run_state.py's; its records, its stopping and the command that
continues it are run_progress.py's.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import pathlib
import time
from collections.abc import Callable, Collection

import numpy as np
import torch
import tqdm

from diayn_warp import cpu_threads, staging
from diayn_warp.atomic import write_text
from diayn_warp.checks import one_line
from diayn_warp.diayn.acting import ActionSampler
from diayn_warp.diayn.agent import DIAYNAgent
from diayn_warp.diayn.features import FeatureSpec
from diayn_warp.diayn.replay import ReplayBuffer
from diayn_warp.diayn.skills import SkillSampler
from diayn_warp.interrupt import StopOnSignal
from diayn_warp.sim import BatchedEnv
from diayn_warp.sim.inputs import offset_seed
from diayn_warp.train import checkpoint, run_start
from diayn_warp.train.config import TrainConfig
from diayn_warp.train.distributed import PeerFailed, join
from diayn_warp.train.evaluate import Evaluator
from diayn_warp.train.graphs import CapturedStep
from diayn_warp.train.logger import RunLogger, summary
from diayn_warp.train.memory import check_fits, free_bytes, planned_bytes
from diayn_warp.train.run_lock import RunLock
from diayn_warp.train.run_progress import RunProgress
from diayn_warp.train.run_state import RunCheckpoints
from skill_library.bundle import BUNDLE_FILES

log = logging.getLogger(__name__)


@dataclasses.dataclass
class RunResult:
  run_dir: pathlib.Path
  last_record: dict
  interrupted: bool
  checkpoint: pathlib.Path
  main: bool = True  # this process wrote the run's files: the only one, or rank 0 of a distributed run


class Runner(RunCheckpoints, RunProgress):
  def __init__(
    self, config: TrainConfig, callback: Callable[[Runner], None] | None = None, given: Collection[str] = ()
  ):
    """`given`: the config fields the command line set (the CLI's), which a --resume refuses even
    at their default values where they differ from the saved run's.

    Under torchrun (WORLD_SIZE > 1) this process is one rank of a distributed run (distributed.py):
    rank 0 resolves the config, reads a resume's checkpoint, locks the run directory and owns it;
    every rank builds its own worlds and replay on its own device and restores its own part."""
    self._created = time.perf_counter()  # wall time includes kernel compilation and graph capture
    # Seconds of the run's earlier invocations (a resume continues its clocks) and this loop's start.
    self._loop_s_before, self._wall_s_before, self._loop_start = 0.0, 0.0, None
    self.ranks = ranks = join()
    self._lock, self._made = None, []  # rank 0's: the run's lock and the folders made for it
    states = []  # rank 0's: each rank's part of the checkpoint a resume continues from
    try:
      cfg, run_dir, resume_from = ranks.from_main(lambda: self._configure(config, given, states))
      state = ranks.from_main(lambda: states or [None] * ranks.size, scatter=True)  # this rank's part
      states.clear()  # rank 0 keeps only its own part
      with ranks.together():  # a process that cannot build its part (its GPU, its memory, its state) stops them all
        cfg = dataclasses.replace(cfg, device=ranks.device(cfg.device))
        self._build(cfg, run_dir, callback)
        if state is not None:
          self._resume(state, resume_from)
      del state
      ranks.share_weights(self.agent)  # the weights of rank 0's seed everywhere
      ranks.average_updates(self.agent)
      with ranks.together():
        if ranks.main:
          self._claim(resume_from)
    except BaseException:
      self._unclaim()
      raise
    if ranks.main:
      print(f"{'resuming' if cfg.resume else 'training'} {cfg.env} in {run_dir}", flush=True)

  def _configure(self, config: TrainConfig, given: Collection[str], states: list) -> tuple:
    """Rank 0's: the run's config, its directory and the checkpoint a resume continues from, with
    that checkpoint's state read and checked into `states` (one per rank) and the run locked, all
    before anything is built: a second train into the run is refused at once, not after its
    kernels compiled, and a refused resume changes nothing on disk."""
    cfg, run_dir, resume_from, state = run_start.configured(config, given, self.ranks)
    if state is not None:
      states.extend(run_start.rank_states(state))
    self._made = [folder for folder in (run_dir, *run_dir.parents) if not folder.exists()]
    self._lock = RunLock(run_dir, resume=cfg.resume is not None)
    return cfg, run_dir, resume_from

  def _unclaim(self) -> None:
    """A run that failed to start leaves its directory as it found it: the lock file put back, and
    a new run's folders made for the lock removed (only folders that nothing else was written into)."""
    if self._lock is None:
      return
    self._lock.release(undo=True)
    with contextlib.suppress(OSError):
      for folder in self._made:
        folder.rmdir()

  def _build(self, cfg: TrainConfig, run_dir: pathlib.Path, callback) -> None:
    """The run's parts on this process's device: env, agent, samplers, replay (and on rank 0 the evaluation)."""
    self.cfg, self.run_dir, self.callback = cfg, run_dir, callback
    ranks = self.ranks
    if cfg.device.startswith("cuda"):
      torch.backends.cuda.matmul.allow_tf32 = cfg.tf32
      torch.backends.cudnn.allow_tf32 = cfg.tf32
      if cfg.cublaslt:
        torch.backends.cuda.preferred_blas_library("cublaslt")
    cpu_threads.use_for(cfg.device, cfg.torch_threads)  # beside Warp's single-threaded CPU kernels
    torch.manual_seed(ranks.seed(cfg.seed))  # each rank its own replay draws and update noise
    np.random.seed(ranks.seed(cfg.seed))
    if ranks.spread and cfg.sac.normalize_obs:  # each process would follow the statistics of its own worlds
      raise ValueError("--sac.normalize-obs keeps its statistics in one process: drop it under torchrun")
    env_kwargs = dict(name=cfg.env, device=cfg.device, seed=cfg.seed, **cfg.episode_options())
    first_world = ranks.first_world(cfg.worlds)  # this rank's worlds' streams among the run's
    # A one-world env sizes a world and the features: the run's parts are checked against the free
    # memory before thousands of worlds are allocated (or the out-of-memory killer ends the run).
    probe = BatchedEnv(num_worlds=1, use_graph=False, **env_kwargs)
    self.features = FeatureSpec.resolve(cfg.disc, probe.obs_names)
    check_fits(planned_bytes(cfg, probe, self.features.dim), cfg.device, free_bytes(cfg.device))
    del probe
    self.env = BatchedEnv(num_worlds=cfg.worlds, use_graph=cfg.env_graph, first_world=first_world, **env_kwargs)
    env = self.env
    self.agent = DIAYNAgent(
      env.obs_dim,
      env.act_dim,
      cfg.skills,
      self.features,
      env.action_low,
      env.action_high,
      cfg.sac,
      cfg.disc,
      env.torch_device,
      bf16=cfg.bf16,
    )
    if cfg.compile_update:
      self.agent.stages = self.agent.compiled_stages(autotune=cfg.compile_autotune)
    self.skills = SkillSampler(env, cfg.skills, cfg.seed)
    self.acting = ActionSampler(self.agent.actor, env.num_worlds, env.torch_device, cfg.seed, first_world)
    feat, store_reward = self.features.dim, cfg.disc.reward_at_collection
    self.replay = ReplayBuffer(  # n-step stride: a world's next row is num_worlds rows on (collect_launches)
      cfg.buffer_size, env.obs_dim, feat, env.act_dim, env.torch_device, store_reward, cfg.sac.n_step, env.num_worlds
    )
    self.evaluator = None  # rank 0 evaluates for the run
    if ranks.main:
      self.evaluator = Evaluator(
        cfg.env,
        self.agent,
        cfg.eval_episodes_per_skill,
        cfg.eval_steps,
        cfg.device,
        offset_seed(cfg.seed, 7919),
        cfg.episode_options(),
        cfg.env_graph,
      )
    self.action_low = torch.as_tensor(env.action_low, device=env.torch_device)
    self.action_high = torch.as_tensor(env.action_high, device=env.torch_device)
    self.env_steps = 0
    self.updates = 0
    self.random_until = cfg.learning_starts  # random actions before this many env steps
    self.updates_from = cfg.learning_starts  # no gradient updates before this many env steps
    self.sums: dict[str, torch.Tensor] = {}  # device tensors, updated in place (inside the update graph)
    self._sum_vector: torch.Tensor | None = None  # what the sums are views of (_bind_sums)
    self.sum_count = 0
    self.use_graphs = cfg.cuda_graphs and env.is_cuda  # the benchmarks turn it off to time eager launches
    self._collect_graph: CapturedStep | None = None
    self._update_graph: CapturedStep | None = None
    self._stop = StopOnSignal()
    self._saver = checkpoint.BackgroundSaver()
    self.stopped_by_time = False
    self._pace = None  # (time, env steps) once updates run: the start of the pace _warn_if_long measures
    self.last_record: dict = {}
    self.logger: RunLogger | None = None  # rank 0's, made by _claim
    # The run's env steps, counted in whole steps of every world of every rank.
    self.last_env_steps = -(-cfg.steps // self._step_size) * self._step_size

  @property
  def _step_size(self) -> int:
    """The env steps one step of the run takes: one of every world of every rank."""
    return self.cfg.worlds * self.ranks.size

  def _resume(self, state: dict, resume_from: pathlib.Path) -> None:
    """Restore this rank's part of the checkpoint into memory only: a checkpoint it refuses leaves the run as it was."""
    try:
      self._restore(state)
    except torch.OutOfMemoryError:
      raise
    except (RuntimeError, KeyError, TypeError, ValueError) as exc:  # a checkpoint edited, or of another run
      why = one_line(exc, 200)
      raise ValueError(f"cannot resume from {resume_from}: its state does not fit the run ({why})") from None

  def _claim(self, resume_from: pathlib.Path | None) -> None:
    """Rank 0's, once everything was built and restored: the run directory's checks and clean-up,
    its config and the logger."""
    cfg, run_dir, step = self.cfg, self.run_dir, self._step_size
    run_start.check_unchanged_while_building(run_dir, resume_from)
    for path in checkpoint.remove_unfinished(run_dir):
      log.info("removed %s, the temp file of a save that did not finish", path)
    staging.remove_stale(run_dir, BUNDLE_FILES)  # of a final export a kill cut short
    # After every check: a refused run gets its one-line error alone. Updates start once the env
    # steps reach --learning-starts.
    last_env_steps = self.last_env_steps
    if cfg.learning_starts > last_env_steps:
      log.warning(
        "--learning-starts %d > the run's %d env steps (--steps %d, rounded up to whole steps of %d worlds): "
        "no gradient update will run, and the skills stay untrained",
        cfg.learning_starts,
        last_env_steps,
        cfg.steps,
        step,
      )
    if last_env_steps != cfg.steps:  # the progress bar counts to this total, not past --steps
      log.info(
        "--steps %s runs %s env steps: whole steps of all %d worlds (%s of each)",
        f"{cfg.steps:,}",
        f"{last_env_steps:,}",
        step,
        f"{last_env_steps // step:,}",
      )
    write_text(run_dir / "config.json", json.dumps(cfg.to_json(), indent=2))
    self.logger = RunLogger(run_dir)
    if resume_from is not None:
      self.logger.keep_until(self.env_steps)
      log.info("resumed %s at %s env steps", resume_from, f"{self.env_steps:,}")

  def release(self) -> None:
    """Let go of the run directory without training (a run built only to be measured)."""
    if self._lock is not None:
      self._lock.release()

  # ------------------------------------------------------------------------------ one step
  def collect(self) -> None:
    """One env step of every world: act, step, store the transitions, resample finished skills."""
    random_actions = self.env_steps < self.random_until
    if random_actions or not self.use_graphs:
      self.env.run_on_torch_stream(lambda: self.collect_launches(random_actions))
    else:
      if self._collect_graph is None:
        self._collect_graph = CapturedStep(self.collect_launches, self.env.torch_device, "collection")
      self._collect_graph()
    self.env.count_step()
    self.replay.count(self.env.num_worlds)
    self.env_steps += self.env.num_worlds * self.ranks.size  # counted over the run: every rank took this step

  def collect_launches(self, random_actions: bool = False) -> None:
    """The device work of `collect`, issued on the current stream; no host syncs (capturable)."""
    env, agent, cfg = self.env, self.agent, self.cfg
    obs = env.obs.clone()  # the step overwrites env.obs and env.com_xy
    self.agent.actor.observe(obs)  # the policy's input statistics, with --sac.normalize-obs
    feat = self.features.extract(obs, env.com_xy)
    if self.features.kind == "xy":
      feat = feat.clone()  # the other kinds are (cut from) the clone above
    if random_actions:
      env.action.copy_(self.action_low + (self.action_high - self.action_low) * torch.rand_like(env.action))
    else:
      self.acting.launch(self.skills.policy_obs, env.action)  # the draw written into the env's actions
    env.launch_step()
    next_feat = self.features.extract(env.final_obs, env.final_com_xy)
    rows = dict(
      obs=obs,
      next_obs=env.final_obs,
      feat=feat,
      next_feat=next_feat,
      action=env.action,
      skill=self.skills.skill,
      terminated=env.terminated,
      truncated=env.truncated,
      valid=~env.unstable,
    )
    if cfg.disc.reward_at_collection:
      rows["reward"] = agent.reward(next_feat if cfg.disc.on == "next_state" else feat, self.skills.skill)
    self.replay.write(**rows)
    self.skills.launch_resample()  # new skills for finished worlds, policy input rewritten

  def update(self) -> None:
    cfg = self.cfg
    if self.env_steps < self.updates_from or not self.replay.can_sample(cfg.batch_size):
      return
    self.agent.set_disc_noise(self.env_steps)  # before any capture: its first replay reads the std
    if self._update_graph is None and self.use_graphs:
      self._update_graph = CapturedStep(self.update_launches, self.env.torch_device, "update", warmup=3)
    for _ in range(cfg.updates_per_iteration):
      if self.use_graphs:
        self._update_graph()
      else:
        self.update_launches()
      self.sum_count += 1
      self.updates += 1

  def update_launches(self) -> None:
    """One SAC + discriminator update; metrics summed on the device (read at log time)."""
    if list(self.sums) != list(self.agent.METRICS):  # the first update, or sums restored from another version
      zero = torch.zeros((), device=self.env.torch_device)
      self._bind_sums({key: self.sums.get(key, zero) for key in self.agent.METRICS})
    self.agent.update(self.replay.sample(self.cfg.batch_size), sums=self._sum_vector)

  def _bind_sums(self, sums: dict[str, torch.Tensor]) -> None:
    """The metric sums as views into one device vector: an update adds them all in one kernel
    (it was one per metric, on the update's serial tail)."""
    self._sum_vector = torch.stack([value.float().reshape(()) for value in sums.values()])
    self.sums = {key: self._sum_vector[i] for i, key in enumerate(sums)}

  @property
  def graph_status(self) -> dict[str, str]:
    """How the env step, collection and updates run: 'graph', 'eager', or why capture failed.

    'env' is the env step on its own (a CUDA graph, or Warp's replay on the CPU); on CUDA the
    collection graph holds it.
    """

    def status(step):
      if not self.use_graphs:
        return "eager"
      if step is None:
        return "not started"
      return "graph" if step.captured else (f"eager ({step.failed})" if step.failed else "warming up")

    env = "graph" if self.env.captured else "eager"
    return {"env": env, "collection": status(self._collect_graph), "update": status(self._update_graph)}

  # ------------------------------------------------------------------------------ the loop
  def train(self) -> RunResult:
    cfg, main = self.cfg, self.ranks.main
    bar = tqdm.tqdm(
      total=self.last_env_steps,
      initial=self.env_steps,
      unit="step",
      unit_scale=True,
      disable=not (cfg.progress and main),
      dynamic_ncols=True,
    )
    # Ctrl-C: finish this step, then checkpoint below. The run is let go however the loop ends (a
    # notebook that caught a second Ctrl-C can resume it in the same process).
    with self._lock or contextlib.nullcontext(), self._stop, bar:
      try:
        last_record = self._loop(bar)
        path = self.save()  # under the handlers: a repeat within a second can't cut this save short
      except PeerFailed as exc:  # no checkpoint of a step another process never finished
        self._saver.wait(reraise=False)
        raise PeerFailed(f"{exc}: the run stops; {self._what_to_resume()}") from None
      except BaseException:
        self._saver.wait(reraise=False)  # the run stays locked until a checkpoint being written is whole
        raise
    if not main:  # rank 0 reports for the run
      return RunResult(self.run_dir, {}, self.stop_requested, path, main=False)
    self.logger.close()
    if not last_record:
      last_record = self.logger.records()[-1] if self.logger.records() else {}
    if last_record:
      print(summary(last_record, self.run_dir, self.env.spec.moving), flush=True)

    if self.stop_requested or self.stopped_by_time:
      why = "interrupted" if self.stop_requested else f"time limit of {cfg.time_limit:g} s reached"
      print(f"{why} at {self.env_steps:,} env steps; checkpoint {path}; continue with: {self._resume_command()}")
    return RunResult(self.run_dir, last_record, self.stop_requested, path)

  def _loop(self, bar: tqdm.tqdm) -> dict:
    """Collect, update, log and checkpoint until the run's steps are done, a stop is asked for or the
    time is up; returns the last record logged (none: {})."""
    cfg = self.cfg
    start, last_record = time.perf_counter(), {}
    self._loop_start = start
    last_log_steps, last_log_updates, last_log_time = self.env_steps, self.updates, start
    next_log = (self.env_steps // cfg.log_interval + 1) * cfg.log_interval
    next_ckpt = (self.env_steps // cfg.checkpoint_interval + 1) * cfg.checkpoint_interval

    def log() -> dict:  # one record, with the throughput since the last one
      elapsed = time.perf_counter() - last_log_time
      return self._log((self.env_steps - last_log_steps) / elapsed, (self.updates - last_log_updates) / elapsed)

    while self.env_steps < cfg.steps and not self._stopping():
      before = self.env_steps
      self.collect()
      self.update()
      bar.update(self.env_steps - before)
      self._warn_if_long()
      if self.env_steps >= next_log or self.env_steps >= cfg.steps:
        last_record = log()
        last_log_steps, last_log_updates, last_log_time = self.env_steps, self.updates, time.perf_counter()
        if last_record:  # rank 0's
          bar.set_postfix(
            acc=f"{last_record['eval/accuracy_normalized']:.3f}", steps_s=f"{last_record['perf/env_steps_per_s']:.0f}"
          )
        next_log += cfg.log_interval
      if self.env_steps >= next_ckpt:
        saving = time.perf_counter()
        self.save(wait=False)  # the host copy only: the file is written on a thread while the loop goes on
        last_log_time += time.perf_counter() - saving  # like evaluation, not part of the interval's throughput
        next_ckpt += cfg.checkpoint_interval
      if self.callback is not None:
        self.callback(self)
    if self.stopped_by_time and self.env_steps > last_log_steps:
      # The bundle exported next holds these weights: its run's last record should measure them.
      last_record = log() or last_record
    return last_record


def train(
  config: TrainConfig, callback: Callable[[Runner], None] | None = None, given: Collection[str] = ()
) -> RunResult:
  return Runner(config, callback, given).train()
