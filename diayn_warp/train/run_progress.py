"""A training run's progress: its records, how it stops, and what continues it.

The Runner's progress half (runner.py is the loop, run_state.py the checkpoint): a mixin over the
Runner's attributes (its config, ranks, counters, clocks and logger). It evaluates and logs a
record, decides when the loop stops (a signal, request_stop, the time limit; agreed on by every
rank), warns early of a run whose pace puts its end hours away, and says how to continue a run
that stopped.
"""

from __future__ import annotations

import sys
import time

import tqdm

from diayn_warp import interrupt
from diayn_warp.train import checkpoint


class RunProgress:
  """_log / _stopping / _warn_if_long / request_stop and the resume hints of a Runner."""

  def _stopping(self) -> bool:
    """A stop asked for (a signal, request_stop) or the time limit. The processes of a distributed
    run agree on it at every step: one that stopped alone would leave the others waiting for it."""
    if not self.ranks.spread:
      return self.stop_requested or self._out_of_time()
    signum = interrupt.stopped_by() if self.stop_requested else None
    stop, timed, signum = self.ranks.any(self.stop_requested, self._out_of_time(), int(signum or 0))
    if stop and not self.stop_requested:
      self.request_stop()
      if signum:  # the exit status of a process the signal did not reach says it too
        interrupt.note_stopped_by(signum)
    self.stopped_by_time = bool(timed)
    return bool(stop or timed)

  # A run whose pace, measured once updates run, puts its end this far off is told so early.
  ETA_MEASURED_FOR_S = 20.0  # seconds of training (with updates) the pace is measured over
  ETA_WARN_ABOVE_S = 2 * 3600.0

  def _warn_if_long(self) -> None:
    """One warning, early in a run, where its pace puts its end hours away (a GPU-sized --steps on a
    CPU: ant's 50 M steps took an ETA of 1,244 h and no word), naming the flags that shorten it."""
    if self._pace is False or not self.ranks.main or self.env_steps < self.updates_from or self.updates == 0:
      return
    now = time.perf_counter()
    if self._pace is None:
      self._pace = (now, self.env_steps)
      return
    started, steps_then = self._pace
    if now - started < self.ETA_MEASURED_FOR_S or self.env_steps == steps_then:
      return
    self._pace = False  # measured once
    rate = (self.env_steps - steps_then) / (now - started)
    eta = (self.last_env_steps - self.env_steps) / rate
    if eta > self.ETA_WARN_ABOVE_S and not self.cfg.time_limit:
      step = self._step_size
      hour = max(step, int(rate * 3600) // step * step)
      tqdm.tqdm.write(
        f"warning: at {rate:,.0f} env steps/s this run's {self.last_env_steps:,} env steps take about "
        f"{_duration(eta)} on {self.cfg.device}; for about an hour pass --steps {hour} (or --time-limit "
        f"SECONDS, which stops with a checkpoint that --resume continues)",
        file=sys.stderr,
      )

  def _out_of_time(self) -> bool:
    if self.cfg.time_limit is not None and time.perf_counter() - self._created >= self.cfg.time_limit:
      self.stopped_by_time = True
    return self.stopped_by_time

  @property
  def stop_requested(self) -> bool:
    return self._stop.requested

  def request_stop(self) -> None:
    """Finish the current step, write a checkpoint and return (what Ctrl-C does)."""
    self._stop.requested = True

  def _log(self, env_steps_per_s: float, updates_per_s: float) -> dict:
    """Evaluate and log (rank 0; the record, {} on the other ranks). env_steps count every rank's
    worlds; an update is one step of the networks, whichever number of ranks averaged it, and its
    metrics are means over every rank's batch."""
    means = {}
    if self.sums:
      if self.sum_count:  # no update since the last record (a resume refilling its buffer): no means to log
        sums, count = (
          self.ranks.sum(self._sum_vector) if self.ranks.spread else self._sum_vector,
          self.sum_count * self.ranks.size,
        )
        means = {k: v / count for k, v in zip(self.sums, sums.tolist())}
      self._sum_vector.zero_()
    self.sum_count = 0
    self.ranks.check_alike(self.agent, self.updates)
    if not self.ranks.main:
      return {}
    clocks = self._elapsed()
    record = {
      "env_steps": self.env_steps,
      "updates": self.updates,
      "time_s": clocks["loop"],
      "wall_s": clocks["wall"],
      **means,
    }
    record["alpha"] = float(self.agent.alpha)
    record["perf/env_steps_per_s"] = env_steps_per_s
    record["perf/updates_per_s"] = updates_per_s
    record["graphs"] = self.graph_status  # 'graph', 'eager' or why a capture failed
    record.update(self.evaluator.run())
    self.logger.log(record)
    self.last_record = record
    return record

  def _resume_command(self) -> str:
    ranks = self.ranks
    if not ranks.spread:
      return f"diayn-warp train --resume {self.run_dir}"
    hosts = ranks.size // ranks.local_size
    launch = f"torchrun --nproc-per-node {ranks.local_size}" + (
      f" --nnodes {hosts} (on each host)" if hosts > 1 else ""
    )
    return f"{launch} -m diayn_warp.cli train --resume {self.run_dir}"

  def _what_to_resume(self) -> str:
    """Where a failed run can continue from. Only rank 0 knows which of its checkpoints are on disk
    (each written whole or not at all: atomic.py)."""
    if not self.ranks.main:
      return f"continue from the latest checkpoint rank 0 wrote with {self._resume_command()} once the cause is fixed"
    latest = checkpoint.checkpoints(self.run_dir)
    if not latest:
      return "it wrote no checkpoint yet: start it again once the cause is fixed"
    return (
      f"its last checkpoint, {latest[-1]}, is whole: continue with {self._resume_command()} once the cause is fixed"
    )


def _duration(seconds: float) -> str:
  hours = seconds / 3600
  return f"{hours:,.0f} h" if hours >= 10 else f"{hours:.1f} h" if hours >= 1 else f"{seconds / 60:.0f} min"
