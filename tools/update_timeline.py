"""When each part of a captured update starts and ends, on which CUDA stream: the update's critical path.

torch's profiler sees only part of a CUDA graph replay's kernels (about a third of an update's on
an H100), and summed kernel time says nothing of which stream waits on which. Here a one-thread
Warp kernel writes the GPU's global nanosecond timer into a slot of a device buffer at marks
around the update's stages, the reward kernel and the optimizer steps, on whatever stream each runs.
The marks are captured with the update, so every replay rewrites the same slots. Each stamp is a
kernel of its own (~2 us), so the stamped replay is longer than the plain one: read the order and
the gaps, and compare the plain replay for the real time.

Used by `profile_update.py --timeline`.
"""

from __future__ import annotations

import statistics
import sys

if __name__ == "__main__":  # before the heavy imports: this is a library module, not a command
  print(
    "update_timeline.py: error: a module of profile_update.py, not a command: run "
    "python tools/profile_update.py --device cuda ... --timeline",
    file=sys.stderr,
  )
  sys.exit(2)

import torch
import warp as wp

from diayn_warp.diayn import losses as losses_module
from diayn_warp.sim.streams import launch_stream, warp_device

_GLOBALTIMER = """
#if defined(__CUDA_ARCH__)
unsigned long long t;
asm volatile("mov.u64 %0, %%globaltimer;" : "=l"(t));
return (wp::int64)t;
#else
return (wp::int64)0;
#endif
"""


@wp.func_native(_GLOBALTIMER)
def _global_timer() -> wp.int64: ...


@wp.kernel
def _stamp(slot: int, stamps_out: wp.array(dtype=wp.int64)):
  stamps_out[slot] = _global_timer()


class UpdateTimeline:
  """Marks around an agent's update; `instrument(update)` returns the update with its marks."""

  def __init__(self, agent, device: torch.device, slots: int = 128):
    self.device = torch.device(device)
    self.stamps = torch.zeros(slots, dtype=torch.int64, device=self.device)
    self._stamps_wp = wp.from_torch(self.stamps, dtype=wp.int64)
    self._wp_device = warp_device(self.device)
    self.marks: list[tuple[str, int]] = []  # (name, CUDA stream handle), in slot order
    self._main = 0
    self._patch(agent)

  def mark(self, name: str) -> None:
    slot = len(self.marks)
    if slot >= self.stamps.numel():
      raise RuntimeError(f"update timeline: more than {self.stamps.numel()} marks in one update")
    self.marks.append((name, torch.cuda.current_stream(self.device).cuda_stream))
    wp.launch(
      _stamp, 1, inputs=[slot], outputs=[self._stamps_wp], device=self._wp_device, stream=launch_stream(self.device)
    )

  def instrument(self, update):
    def stamped_update():
      self.marks = []  # the slots of the call being captured (every call numbers them alike)
      self._main = torch.cuda.current_stream(self.device).cuda_stream
      self.mark("update")
      update()
      self.mark("update")

    return stamped_update

  def _around(self, name: str, fn):
    def marked(*args, **kwargs):
      self.mark(name)
      out = fn(*args, **kwargs)
      self.mark(name)
      return out

    return marked

  def _patch(self, agent) -> None:
    agent.stages = {name: self._around(name, fn) for name, fn in agent.stages.items()}
    for name in ("actor_opt", "critic_opt", "disc_opt", "alpha_opt"):
      opt = getattr(agent, name)
      if opt is not None:  # an instance attribute shadows the class's step
        opt.step = self._around(name.replace("_opt", " step"), opt.step)
    reward = losses_module.diayn_reward
    losses_module.diayn_reward = self._around("reward kernel", reward)

  def read(self) -> list[int]:
    torch.cuda.synchronize(self.device)
    return self.stamps[: len(self.marks)].tolist()

  def table(self, replays: list[list[int]]) -> list[dict]:
    """One row per mark pair (start, end) or single mark: its stream, and the median start and end
    in microseconds from the update's first mark over the replays."""
    streams = {self._main: "main"}
    for _, handle in self.marks:
      streams.setdefault(handle, f"side {len(streams)}")
    rel = [[(t - r[0]) / 1e3 for t in r] for r in replays]
    median = [statistics.median(column) for column in zip(*rel)]
    rows, open_at = [], {}
    for slot, (name, handle) in enumerate(self.marks):
      key = (name, handle)
      if key in open_at:
        start = open_at.pop(key)
        rows.append({"name": name, "stream": streams[handle], "start_us": median[start], "end_us": median[slot]})
      else:
        open_at[key] = slot
    return sorted(rows, key=lambda row: row["start_us"])


def print_table(rows: list[dict], plain_us: float, stamped_us: float) -> None:
  print(f"update timeline (median over replays; stamped replay {stamped_us:.1f} us vs {plain_us:.1f} us plain)")
  print(f"{'stream':>8} {'start':>8} {'end':>8} {'us':>7}  part")
  for row in rows:
    print(
      f"{row['stream']:>8} {row['start_us']:8.1f} {row['end_us']:8.1f} "
      f"{row['end_us'] - row['start_us']:7.1f}  {row['name']}"
    )
