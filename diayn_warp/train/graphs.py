"""CUDA graphs of one training step: collection (policy, physics, reward, replay, skills) and update.

`CapturedStep(fn)` turns a function that issues device work and no host syncs into a CUDA graph
replayed on every call. It runs fn eagerly for `warmup` calls first (cuBLAS handles, optimizer
state, autograd buffers), then captures it with `torch.cuda.graph` and also opens a Warp capture
on the same stream (`external=True`), so Warp launches and Warp's conditional nodes (the env's
reset branch) land in the same graph as the torch kernels. Tensors allocated inside fn come from
the graph's private memory pool and keep their addresses on every replay.

Python values read inside fn (ints, floats, flags) are frozen at capture: everything that changes
between steps must live in device tensors (the replay's write position, the RNG state).
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Callable

import torch
import warp as wp

from diayn_warp.sim.streams import current_warp_stream, indexed_device, warp_device

log = logging.getLogger(__name__)


class CapturedStep:
  """Run `fn` eagerly `warmup` times, then capture it once and replay the graph on every call."""

  def __init__(self, fn: Callable[[], None], device: torch.device, name: str, warmup: int = 2, priority: int = 0):
    """priority: the CUDA priority of the stream it captures on (lower goes first where kernels of
    several streams contend; 0 is torch's default and the lowest)."""
    device = indexed_device(device)  # Warp maps torch devices by index
    if device.type != "cuda":
      raise ValueError(f"{name}: CUDA graphs need a CUDA device (got {device})")
    self.fn, self.device, self.name = fn, device, name
    self.warmup_left = warmup
    self.graph: torch.cuda.CUDAGraph | None = None
    self.failed: str | None = None
    self._side = torch.cuda.Stream(device, priority=priority)

  def __call__(self) -> None:
    if self.graph is not None:
      self.graph.replay()
      return
    if self.failed is not None or self.warmup_left > 0:
      self._eager()
      self.warmup_left -= 1
      return
    self._capture()
    if self.graph is not None:
      self.graph.replay()  # capture records the work without running it
    else:
      self._eager()

  @property
  def captured(self) -> bool:
    return self.graph is not None

  def _eager(self) -> None:
    # Warm-up runs on a side stream, as torch's graph notes recommend, ordered with the caller's.
    current = torch.cuda.current_stream(self.device)
    self._side.wait_stream(current)
    with torch.cuda.stream(self._side), _warp_on_torch_stream(self.device):
      self.fn()
    current.wait_stream(self._side)

  def _capture(self) -> None:
    graph = torch.cuda.CUDAGraph()
    first: list[BaseException] = []  # the cause: cleanup of a broken capture raises errors of its own
    try:
      torch.cuda.synchronize(self.device)
      with torch.cuda.graph(graph, stream=self._side, capture_error_mode="thread_local"):
        with _warp_on_torch_stream(self.device) as (wp_device, stream):
          wp.capture_begin(wp_device, stream=stream, external=True, capture_mode=wp.CaptureMode.THREAD_LOCAL)
          try:
            self.fn()
          except Exception as exc:
            first.append(exc)
            raise
          finally:
            try:
              wp.capture_end(wp_device, stream=stream)
            except Exception as exc:
              first.append(exc)
              if len(first) == 1:
                raise
      self.graph = graph
      log.info("%s: captured as one CUDA graph", self.name)
    except Exception as exc:  # pragma: no cover - depends on the driver and the captured work
      cause = first[0] if first else exc
      self.failed = f"{type(cause).__name__}: {cause}".splitlines()[0]
      log.warning("%s: CUDA graph capture failed, running eagerly (%s)", self.name, self.failed, exc_info=cause)
      torch.cuda.synchronize(self.device)


@contextlib.contextmanager
def _warp_on_torch_stream(device: torch.device):
  """Warp launches go to torch's current stream, in order with the torch kernels around them."""
  wp_device = warp_device(device)
  stream = current_warp_stream(device)
  with wp.ScopedDevice(wp_device), wp.ScopedStream(stream, sync_enter=False, sync_exit=False):
    yield wp_device, stream
