"""One training run over several processes (torchrun), one device each: docs/distributed.md.

Every process steps its own worlds (its own range of the run's worlds, so its reset noise, skill
draws and action noise are streams no other process draws) into its own replay buffer, and runs
the same update on its own batch. The networks stay alike everywhere because nothing else changes
them: the weights start as rank 0's, and every gradient (and, with --disc.normalize, the
discriminator's batch statistics) is averaged over the processes just before its step, in place
in the flat buffer FlatAdam steps from. An average of equal-sized batches' mean gradients is the
mean gradient of the batches together: N processes of batch B update as one of batch N * B.

Two process groups: the default one (NCCL for CUDA tensors, gloo for CPU ones) carries those
averages, one all-reduce per network and update, issued on the stream of that network's step, so
a captured update holds them; a gloo group carries what the hosts agree on (when to stop, the
config, checkpoints' per-process parts, metric sums) without waiting for the device.
"""

from __future__ import annotations

import atexit
import contextlib
import dataclasses
import io
import os
import re

import numpy as np
import torch
import torch.distributed as dist

from diayn_warp.checks import one_line

_ENV = ("RANK", "WORLD_SIZE", "LOCAL_RANK", "LOCAL_WORLD_SIZE")
_BAD_INPUT = (ValueError, OSError)  # what the CLI prints as one line and exits 2 for


class PeerFailed(RuntimeError):
  """Another process of the run failed or vanished; this one stops too (one line)."""


class Refused(ValueError):
  """A bad input (a ValueError or OSError) another process reported: the CLI prints it there, once,
  and exits 2 here."""


@dataclasses.dataclass(frozen=True)
class Ranks:
  """This process's place in the run: rank of size (1: a plain single-process run)."""

  rank: int = 0
  size: int = 1
  local_rank: int = 0
  local_size: int = 1  # processes on this host
  control: object = None  # the gloo group of the hosts' agreements

  @property
  def main(self) -> bool:
    """Rank 0 evaluates, logs, writes the run's files and checkpoints, and exports."""
    return self.rank == 0

  @property
  def spread(self) -> bool:
    return self.size > 1

  # ------------------------------------------------------------------------- devices, seeds
  def check_device(self, requested: str | None) -> None:
    """A --device the command line may give: under torchrun each process takes cuda:LOCAL_RANK."""
    if self.spread and requested is not None and re.fullmatch(r"cuda:\d+", requested):
      raise ValueError(
        f"--device {requested}: each of torchrun's processes uses the GPU of its LOCAL_RANK; "
        "pass --device cuda (or leave it out), and CUDA_VISIBLE_DEVICES to choose a host's GPUs"
      )

  def device(self, resolved: str) -> str:
    """This process's device for a run resolved to `resolved` ('cpu', 'cuda' or 'cuda:N')."""
    if not self.spread or resolved == "cpu":
      return resolved
    count = torch.cuda.device_count()
    if self.local_rank >= count:
      raise ValueError(
        f"LOCAL_RANK {self.local_rank}: this host has {count} CUDA device(s); start at most {count} "
        "processes on it (torchrun --nproc-per-node)"
      )
    torch.cuda.set_device(self.local_rank)  # what NCCL and torch take "cuda" to be in this process
    return f"cuda:{self.local_rank}"

  def seed(self, seed: int) -> int:
    """This process's seed of torch and numpy (replay draws, the update's noise): the run's on rank
    0, so that one process trains as before; one mixed from (seed, rank) on the others."""
    return seed if self.main else int(np.random.SeedSequence([seed, self.rank]).generate_state(1)[0])

  def first_world(self, worlds: int) -> int:
    """The index of this process's first world among the run's: each process steps --worlds."""
    return self.rank * worlds

  # ------------------------------------------------------------------------- the networks
  def share_weights(self, agent) -> None:
    """Every process starts from rank 0's weights, target critic and buffers."""
    if self.spread:
      for tensor in agent.state_dict().values():  # views of the parameters: the broadcast lands in them
        _collective(dist.broadcast, tensor, src=0)

  def average_updates(self, agent) -> None:
    """Average every gradient over the processes just before its step (FlatAdam.grad_hook), and
    the discriminator's input statistics (Discriminator.stats_hook). update.py's schedule steps the
    discriminator on its stream, the actor and alpha on the actor's (or the main one with
    update_order=sequential) and the critic on the main stream: each all-reduce is issued on the
    stream of its step, after that network's backward pass, and NCCL's stream waits for it there."""
    if not self.spread:
      return
    for opt in (agent.actor_opt, agent.critic_opt, agent.disc_opt, agent.alpha_opt):
      if opt is not None:
        opt.grad_hook = self.average
    agent.discriminator.stats_hook = self.average

  def average(self, tensor: torch.Tensor) -> None:
    """The mean of `tensor` over the processes, in place, on the current stream (no host sync on CUDA)."""
    if tensor.is_cuda:
      _collective(dist.all_reduce, tensor, op=dist.ReduceOp.AVG)
    else:  # gloo has no AVG
      _collective(dist.all_reduce, tensor)
      tensor.div_(self.size)

  def check_alike(self, agent, updates: int) -> None:
    """Raise if any weight differs between the processes (compared bit for bit: exact sums of each
    tensor's bits): the averaging keeps them alike, so a difference is a bug, caught at a log."""
    if not self.spread:
      return
    names = list(agent.state_dict())
    bits = torch.stack([_bit_sum(tensor) for tensor in agent.state_dict().values()]).cpu()
    every = [torch.empty_like(bits) for _ in range(self.size)]
    _collective(dist.all_gather, every, bits, group=self.control)
    for rank, other in enumerate(every):
      differ = [name for name, a, b in zip(names, every[0].tolist(), other.tolist()) if a != b]
      if differ:
        raise RuntimeError(
          f"after {updates:,} updates the weights of rank {rank} differ from rank 0's ({', '.join(differ[:3])}"
          f"{', ...' if len(differ) > 3 else ''}): a bug in keeping the processes alike; please report it"
        )

  # ------------------------------------------------------------------------- host agreements
  def any(self, *values: int) -> list[int]:
    """Each value's largest over the processes (flags: whether any process has it)."""
    if not self.spread:
      return list(values)
    tensor = torch.tensor(values, dtype=torch.int64)
    _collective(dist.all_reduce, tensor, op=dist.ReduceOp.MAX, group=self.control)
    return tensor.tolist()

  def sum(self, tensor: torch.Tensor) -> torch.Tensor:
    """The sum over the processes of a host tensor (a copy)."""
    tensor = tensor.detach().to("cpu", copy=True)
    if self.spread:
      _collective(dist.all_reduce, tensor, group=self.control)
    return tensor

  def gather(self, obj) -> list | None:
    """Every process's `obj` (tensors and plain containers) on rank 0, in rank order (None elsewhere)."""
    if not self.spread:
      return [obj]
    out = [None] * self.size if self.main else None
    _collective(dist.gather_object, _packed(obj), out, dst=0, group=self.control)
    return [_unpacked(item) for item in out] if self.main else None

  def from_main(self, fn, scatter: bool = False):
    """fn() run on rank 0, its result on every process (with `scatter`, fn returns one item per
    rank and each gets its own). An error there is raised everywhere: on rank 0 itself, elsewhere
    as Refused (a bad input, printed once, by rank 0) or PeerFailed."""
    if not self.spread:
      result = fn()
      return result[0] if scatter else result
    outcome = None
    if self.main:
      try:
        result = fn()
      except Exception as exc:
        self._send(("failed", isinstance(exc, _BAD_INPUT), one_line(exc)), scatter)
        raise
      outcome = [("done", _packed(item)) for item in result] if scatter else ("done", result)
    kind, *rest = self._send(outcome, scatter)
    if kind == "failed":
      bad_input, message = rest
      raise (Refused if bad_input else PeerFailed)(f"rank 0 stopped the run: {message}")
    return _unpacked(rest[0]) if scatter else rest[0]

  def _send(self, outcome, scatter: bool):
    if scatter:
      outcomes = outcome if isinstance(outcome, list) else [outcome] * self.size
      mine = [None]
      _collective(dist.scatter_object_list, mine, outcomes if self.main else None, src=0, group=self.control)
      return mine[0]
    box = [outcome]
    _collective(dist.broadcast_object_list, box, src=0, group=self.control)
    return box[0]

  @contextlib.contextmanager
  def together(self):
    """The processes leave the block together: when one raised in it, every one raises (that one
    its own error, the others Refused for a bad input, else PeerFailed). The block must make no
    collective call: a process that failed before it would never join that call."""
    if not self.spread:
      yield
      return
    try:
      yield
    except Exception as exc:
      if not isinstance(exc, PeerFailed):
        self._exchange((self.rank, isinstance(exc, _BAD_INPUT), one_line(exc)))
      raise
    failures = [failure for failure in self._exchange(None) if failure is not None]
    if failures:
      rank, bad_input, message = failures[0]
      raise (Refused if bad_input else PeerFailed)(f"rank {rank} of {self.size} stopped the run: {message}")

  def _exchange(self, failure) -> list:
    every = [None] * self.size
    _collective(dist.all_gather_object, every, failure, group=self.control)
    return every


def _packed(obj) -> bytes:
  """torch.save's bytes of `obj`: the object collectives' own pickling of tensors that share a
  storage (a replay's column views) fails to load on the receiving side."""
  buffer = io.BytesIO()
  torch.save(obj, buffer)
  return buffer.getvalue()


def _unpacked(data: bytes):
  return torch.load(io.BytesIO(data), weights_only=True)


def _bit_sum(tensor: torch.Tensor) -> torch.Tensor:
  """The sum of a float32 tensor's bits as int32s, in int64: exact, so equal tensors give equal sums
  whatever order a device adds them in."""
  return tensor.detach().float().reshape(-1).contiguous().view(torch.int32).to(torch.int64).sum()


def _collective(fn, *args, **kwargs):
  """A collective call; a peer's failure (its sockets closed, a timeout) as PeerFailed."""
  try:
    return fn(*args, **kwargs)
  except RuntimeError as exc:  # gloo's and NCCL's errors (DistBackendError, DistNetworkError) are RuntimeErrors
    if isinstance(exc, PeerFailed):
      raise
    raise PeerFailed(f"lost touch with another process of the run ({one_line(exc, 200)})") from exc


_joined: Ranks | None = None


def join(environ=os.environ) -> Ranks:
  """This process's Ranks from torchrun's environment (RANK, WORLD_SIZE, LOCAL_RANK, MASTER_ADDR,
  MASTER_PORT), joining the run's process groups once per process; a plain Ranks() without it."""
  global _joined
  values = {}
  for key in _ENV:
    text = environ.get(key)
    if text is not None and not re.fullmatch(r"\d+", text.strip()):
      raise ValueError(
        f"{key}={text!r}: torchrun's {key} must be a whole number; launch with torchrun (docs/distributed.md)"
      )
    values[key] = None if text is None else int(text)
  size = values["WORLD_SIZE"] or 1
  if size == 1:
    return Ranks()
  rank, local_rank = values["RANK"], values["LOCAL_RANK"]
  if rank is None or local_rank is None:
    raise ValueError(
      f"WORLD_SIZE={size} without RANK and LOCAL_RANK: launch each process with torchrun (docs/distributed.md)"
    )
  if rank >= size:
    raise ValueError(f"RANK={rank} is not below WORLD_SIZE={size}: launch with torchrun (docs/distributed.md)")
  if _joined is not None:
    if (_joined.rank, _joined.size) != (rank, size):
      raise ValueError(f"this process joined a run as rank {_joined.rank} of {_joined.size}, not {rank} of {size}")
    return _joined
  if not dist.is_initialized():
    # NCCL for CUDA tensors where torch has it, gloo for CPU ones: a run on --device cpu needs no GPU.
    backend = "cpu:gloo,cuda:nccl" if torch.cuda.is_available() and dist.is_nccl_available() else "gloo"
    try:
      dist.init_process_group(backend, init_method="env://", rank=rank, world_size=size)
    except (RuntimeError, ValueError) as exc:
      raise ValueError(
        f"cannot join the run as rank {rank} of {size} ({one_line(exc, 200)}); launch with torchrun "
        "(docs/distributed.md)"
      ) from None
    atexit.register(_leave)
  elif (dist.get_rank(), dist.get_world_size()) != (rank, size):
    raise ValueError(
      f"torch.distributed is set up as rank {dist.get_rank()} of {dist.get_world_size()}, "
      f"not RANK={rank} of WORLD_SIZE={size}"
    )
  control = dist.new_group(backend="gloo")
  _joined = Ranks(rank, size, local_rank, values["LOCAL_WORLD_SIZE"] or size, control)
  return _joined


def _leave() -> None:
  with contextlib.suppress(Exception):  # at exit, after a peer's failure too: nothing left to report
    if dist.is_initialized():
      dist.destroy_process_group()
