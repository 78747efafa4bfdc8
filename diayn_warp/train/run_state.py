"""A training run's checkpoint: what it holds, how it is written, and how a resume puts it back.

The Runner's checkpoint half (runner.py is the loop): a mixin over the Runner's attributes (its
agent, env, skills, replay, counters and clocks), so `runner.save()` and `runner.state_dict()`
stay where users call them.
"""

from __future__ import annotations

import json
import pathlib
import time

from diayn_warp.train import checkpoint


class RunCheckpoints:
  """state_dict / save / _restore of a Runner (checkpoint.py holds the file format and I/O)."""

  def state_dict(self, snapshot: bool = False) -> dict:
    """What a checkpoint holds (in a distributed run: this process's, to which save() adds the
    other ranks' own parts); with `snapshot`, as host copies the run may go on changing beside (a
    checkpoint written on a thread)."""
    return {**self._shared_state(snapshot), **self._rank_state(snapshot)}

  def _shared_state(self, snapshot: bool) -> dict:
    """What every rank of a run has alike: counters, networks and optimizers, config, rank 0's records."""
    cfg = self.cfg
    state = {
      "format": 1,
      "world_size": self.ranks.size,
      "env_steps": self.env_steps,
      "updates": self.updates,
      "random_until": self.random_until,
      "updates_from": self.updates_from,
      "agent": self.agent.state_dict(),
      "optimizers": self.agent.optimizer_state(),
      "config": cfg.to_json(),
      "env_info": json.dumps(self.env.describe()),
      "last_eval": json.dumps(self.last_record),
      "elapsed_s": self._elapsed(),
    }
    return checkpoint.host_copy(state) if snapshot else state

  def _rank_state(self, snapshot: bool) -> dict:
    """This process's own part of a checkpoint (checkpoint.RANK_KEYS): its RNG streams, worlds,
    metric sums and replay."""
    state = {
      "rng": {"torch": checkpoint.torch_rng_state(), "numpy": checkpoint.numpy_rng_state()},
      "env": self.env.state_dict(),
      "skills": {"skill": self.skills.skill.clone(), "rng_state": self.skills.rng_state.clone()},
      "acting": {"rng_state": self.acting.rng_state.clone()},
      "metric_sums": {"count": self.sum_count, **{k: v.clone() for k, v in self.sums.items()}},
    }
    if snapshot:
      state = checkpoint.host_copy(state)
    if self.cfg.save_buffer:
      state["replay"] = self.replay.state_dict(own=snapshot)  # its rows copied to the host once
    return state

  def _elapsed(self) -> dict[str, float]:
    """The run's training-loop and wall seconds so far, over every invocation (metrics' time_s and wall_s)."""
    now = time.perf_counter()
    loop = 0.0 if self._loop_start is None else now - self._loop_start
    return {"loop": self._loop_s_before + loop, "wall": self._wall_s_before + now - self._created}

  def save(self, wait: bool = True) -> pathlib.Path:
    """Checkpoint this moment: a host copy of the state, written on a thread (after the previous
    save has finished); returns once it is on disk, or at once with wait=False (the loop's saves).
    In a distributed run every rank sends rank 0 its own part, and rank 0 writes the one file."""
    path = checkpoint.path_of(self.run_dir, self.env_steps)
    own = self._rank_state(snapshot=True)
    parts = self.ranks.gather(own)  # rank 0: every rank's, in rank order
    if self.ranks.main:
      state = {**self._shared_state(snapshot=True), **own}
      if self.ranks.spread:
        state["ranks"] = parts[1:]
      path = self._saver.submit(self.run_dir, self.env_steps, state, self.cfg.keep_checkpoints)
      if wait:
        self._saver.wait()
    return path

  def _restore(self, state: dict) -> None:
    """Put this rank's state of a checkpoint (checkpoint.load's, on the host: run_start.rank_states) into
    what this run has allocated."""
    self.env_steps, self.updates = int(state["env_steps"]), int(state["updates"])
    self.agent.load_state_dict(state["agent"])
    self.agent.load_optimizer_state(state["optimizers"])
    checkpoint.set_torch_rng_state(state["rng"]["torch"])
    checkpoint.set_numpy_rng_state(state["rng"]["numpy"])
    self.env.load_state_dict(state["env"])
    self.skills.skill.copy_(state["skills"]["skill"])
    self.skills.rng_state.copy_(state["skills"]["rng_state"])
    self.env.run(self.skills.write_policy_input)
    if "acting" in state:  # absent before the action noise had its own streams: they start from the seed
      self.acting.rng_state.copy_(state["acting"]["rng_state"])
    sums = dict(state["metric_sums"])
    self.sum_count = int(sums.pop("count"))
    if sums:
      self._bind_sums({k: v.to(self.env.torch_device) for k, v in sums.items()})
    self.random_until = int(state["random_until"])
    self.updates_from = int(state["updates_from"])
    self.last_record = json.loads(state.get("last_eval", "{}"))
    elapsed = state.get("elapsed_s", {})  # absent from checkpoints written before it: the clocks restart
    self._loop_s_before, self._wall_s_before = float(elapsed.get("loop", 0.0)), float(elapsed.get("wall", 0.0))
    if "replay" in state:
      self.replay.load_state_dict(state["replay"])
    else:
      # No buffer saved: every rank refills its own with the restored policy before updates restart.
      self.updates_from = self.env_steps + max(self.cfg.learning_starts, self.cfg.batch_size * self.ranks.size)
