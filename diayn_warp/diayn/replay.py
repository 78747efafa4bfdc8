"""Replay buffer on the training device: fixed-size torch tensors written as a ring.

The write position and fill level live in device tensors, so `write` and `sample` issue no host
sync and can be captured in a CUDA graph (a Python int would be frozen into the graph). `size`
and `ptr` on the host mirror them; they are advanced by `count`, which `add` calls.
"""

from __future__ import annotations

import torch
import warp as wp

from diayn_warp.diayn import kernels
from diayn_warp.sim.streams import launch_stream, warp_device

FLAGS = ("terminated", "truncated", "valid")  # the 0 / 1 columns, in their order after the vectors
DRAW_LIMIT = 2**62  # replay draws are integers in [0, DRAW_LIMIT), reduced mod the filled size on the device


class ReplayBuffer:
  """Rows of (obs, next_obs, feat, next_feat, skill, action, terminated, truncated, valid[, reward]).

  The float columns sit side by side in one [capacity, width] tensor and the skill in an int64
  one, so a write is one scatter kernel (and one for the counters) and a sample a uniform draw and
  one gather kernel, however many columns there are (on the GPU the kernel count, not the bytes, sets the
  pace: the sample starts every update). `storage[key]` are views.

  With n_step > 1 a sample also holds each drawn row's n - 1 successors, the rows of the same
  world at the next steps: `stride` rows apart (the rows one step writes, one per world).
  """

  def __init__(
    self,
    capacity: int,
    obs_dim: int,
    feat_dim: int,
    act_dim: int,
    device,
    store_reward: bool = False,
    n_step: int = 1,
    stride: int = 0,
  ):
    if capacity < 1:
      raise ValueError(f"replay capacity must be >= 1 (got {capacity})")
    if n_step < 1:
      raise ValueError(f"replay n_step must be >= 1 (got {n_step})")
    if n_step > 1 and stride < 1:
      raise ValueError(
        f"an n-step replay (n_step {n_step}) needs the rows one step writes as its stride (got {stride})"
      )
    self.capacity, self.n_step, self.stride = capacity, n_step, stride
    # The newest min_age rows lack some of their n - 1 successors: never drawn.
    self.min_age = (n_step - 1) * stride
    if capacity <= self.min_age:
      raise ValueError(
        f"a replay of {capacity} rows cannot hold a row and its {n_step - 1} successors {stride} rows apart"
      )
    self.device = torch.device(device)
    self._columns, width = self._layout(obs_dim, feat_dim, act_dim, store_reward)
    self.rows = torch.zeros(capacity, width, dtype=torch.float32, device=self.device)
    self.skills = torch.zeros(capacity, dtype=torch.int64, device=self.device)
    self.storage: dict[str, torch.Tensor] = {**self._split(self.rows), "skill": self.skills}
    self.ptr = 0
    self.size = 0
    self._ptr = torch.zeros((), dtype=torch.int64, device=self.device)
    self._size = torch.zeros((), dtype=torch.int64, device=self.device)
    self._wp_device = warp_device(self.device)
    self._wp_rows = wp.from_torch(self.rows)
    self._wp_skills = wp.from_torch(self.skills, dtype=wp.int64)
    self._wp_size = wp.from_torch(self._size.view(1), dtype=wp.int64)
    self._wp_ptr = wp.from_torch(self._ptr.view(1), dtype=wp.int64)
    self._no_reward = torch.zeros(0, dtype=torch.float32, device=self.device)  # a buffer without the column

  @staticmethod
  def _layout(
    obs_dim: int, feat_dim: int, act_dim: int, store_reward: bool
  ) -> tuple[dict[str, tuple[int, int | None]], int]:
    """key -> (first column, width; None: a scalar) of the float rows, and the rows' width."""
    widths = {"obs": obs_dim, "next_obs": obs_dim, "feat": feat_dim, "next_feat": feat_dim, "action": act_dim}
    scalars = [*FLAGS, *(["reward"] if store_reward else [])]
    columns, offset = {}, 0
    for key, width in [*widths.items(), *((key, None) for key in scalars)]:
      columns[key] = (offset, width)
      offset += 1 if width is None else width
    return columns, offset

  @classmethod
  def bytes_per_row(cls, obs_dim: int, feat_dim: int, act_dim: int, store_reward: bool = False) -> int:
    """Bytes one transition takes: its float32 columns and its int64 skill (before allocating a buffer)."""
    return 4 * cls._layout(obs_dim, feat_dim, act_dim, store_reward)[1] + 8

  def _split(self, rows: torch.Tensor) -> dict[str, torch.Tensor]:
    """Column views of a [..., width] block: [..., dim] for vectors, [...] for scalars."""
    return {
      key: rows[..., start] if width is None else rows[..., start : start + width]
      for key, (start, width) in self._columns.items()
    }

  @property
  def nbytes(self) -> int:
    return self.rows.numel() * self.rows.element_size() + self.skills.numel() * self.skills.element_size()

  def add(self, **rows: torch.Tensor) -> None:
    """Append a batch of rows (all keys of the storage, same leading size)."""
    self.write(**rows)
    self.count(next(iter(rows.values())).shape[0])

  def write(self, **rows: torch.Tensor) -> None:
    """The device half of `add`: store the rows and advance the device counters (capturable).

    Flags (terminated, truncated, valid) are stored as 0 / 1: a nonzero value counts as true."""
    n = next(iter(rows.values())).shape[0]
    if n > self.capacity:
      raise ValueError(f"a batch of {n} rows does not fit a replay buffer of {self.capacity}")
    # Each column is read where it lies (a view, any strides) by one kernel: no packed copy first.
    vectors = [
      wp.from_torch(rows[key].reshape(n, width).to(torch.float32))
      for key, (_, width) in self._columns.items()
      if width is not None
    ]
    flags = [wp.from_torch(_as_flags(rows[key].reshape(n)), dtype=wp.bool) for key in FLAGS]
    reward = rows["reward"].reshape(n).to(torch.float32) if "reward" in self._columns else self._no_reward
    skills = rows["skill"].reshape(n).to(torch.int32)  # the env's skills are int32 already: no kernel
    stream = launch_stream(self.device)
    wp.launch(
      kernels.scatter_transitions,
      (n, self.rows.shape[1]),
      inputs=[
        self.capacity,
        self._wp_ptr,
        *vectors,
        *flags,
        wp.from_torch(reward),
        wp.from_torch(skills, dtype=wp.int32),
      ],
      outputs=[self._wp_rows, self._wp_skills],
      device=self._wp_device,
      stream=stream,
    )
    wp.launch(
      kernels.advance_replay,
      1,
      inputs=[n, self.capacity],
      outputs=[self._wp_ptr, self._wp_size],
      device=self._wp_device,
      stream=stream,
    )

  def count(self, n: int) -> None:
    """The host half of `add`: advance the host mirrors by n rows written on the device."""
    self.ptr = (self.ptr + n) % self.capacity
    self.size = min(self.size + n, self.capacity)

  def can_sample(self, batch_size: int) -> bool:
    """Whether the buffer holds batch_size rows that have their n - 1 successors (host mirrors)."""
    return self.size >= batch_size + self.min_age

  def sample(self, batch_size: int) -> dict[str, torch.Tensor]:
    """batch_size rows drawn uniformly (with replacement) from the filled part. With n_step > 1,
    from the rows whose n - 1 successors are written, and each column of the successors too, as
    "later_KEY" [n - 1, batch_size, ...] (no skill: it changes only where a chain ends)."""
    draws = torch.randint(0, DRAW_LIMIT, (batch_size,), dtype=torch.int64, device=self.device)
    if self.n_step > 1:
      return self._sample_chains(draws)
    rows = torch.empty(batch_size, self.rows.shape[1], dtype=torch.float32, device=self.device)
    skills = torch.empty(batch_size, dtype=torch.int64, device=self.device)
    wp.launch(
      kernels.gather_replay_rows,
      rows.shape,
      inputs=[wp.from_torch(draws, dtype=wp.int64), self._wp_size, self._wp_rows, self._wp_skills],
      outputs=[wp.from_torch(rows), wp.from_torch(skills, dtype=wp.int64)],
      device=self._wp_device,
      stream=launch_stream(self.device),
    )
    return {**self._split(rows), "skill": skills}

  def _sample_chains(self, draws: torch.Tensor) -> dict[str, torch.Tensor]:
    rows = torch.empty(self.n_step, len(draws), self.rows.shape[1], dtype=torch.float32, device=self.device)
    skills = torch.empty(len(draws), dtype=torch.int64, device=self.device)
    wp.launch(
      kernels.gather_replay_chains,
      rows.shape,
      inputs=[
        self.capacity,
        self.stride,
        self.min_age,
        wp.from_torch(draws, dtype=wp.int64),
        self._wp_size,
        self._wp_ptr,
        self._wp_rows,
        self._wp_skills,
      ],
      outputs=[wp.from_torch(rows), wp.from_torch(skills, dtype=wp.int64)],
      device=self._wp_device,
      stream=launch_stream(self.device),
    )
    later = {f"later_{key}": column for key, column in self._split(rows[1:]).items()}
    return {**self._split(rows[0]), "skill": skills, **later}

  def state_dict(self, own: bool = False) -> dict:
    """The filled rows, for saving now, as column views of one host block: a GPU buffer's rows are
    copied to the host in one contiguous copy (a device copy, or a column's strided one, would take
    device memory beside the plan's largest part), and a full CPU buffer is passed as itself unless
    `own` asks for a copy (one written on a thread while the run goes on writing the buffer)."""
    full = self.size == self.capacity and self.device.type == "cpu" and not own
    rows, skills = (
      (self.rows, self.skills) if full else (t[: self.size].to("cpu", copy=True) for t in (self.rows, self.skills))
    )
    return {"ptr": self.ptr, "size": self.size, **self._split(rows), "skill": skills}

  def load_state_dict(self, state: dict) -> None:
    """Saved columns (host or device) into the buffer: assembled on the host, then one contiguous copy."""
    self.ptr, self.size = int(state["ptr"]), int(state["size"])
    self._ptr.fill_(self.ptr)
    self._size.fill_(self.size)
    host = torch.empty(self.size, self.rows.shape[1], dtype=self.rows.dtype)
    for key, column in self._split(host).items():
      column.copy_(state[key])
    self.rows[: self.size].copy_(host)
    self.skills[: self.size].copy_(state["skill"])


def _as_flags(column: torch.Tensor) -> torch.Tensor:
  """A flag column as bool (the env's are bool already: no kernel)."""
  return column if column.dtype == torch.bool else column != 0
