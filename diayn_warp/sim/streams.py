"""Warp handles on torch's devices and CUDA streams (the streams' made once and kept for the process).

A `wp.Stream` made by `wp.stream_from_torch` unregisters its CUDA stream from Warp when it is
garbage collected, and with it any Warp capture open on that stream: a temporary handle made for
one launch inside a captured update ended the capture ("Warp error: unknown capture stream" at
capture_end). Every Warp launch onto a torch stream goes through one long-lived handle instead.
"""

from __future__ import annotations

import torch
import warp as wp

_handles: dict[tuple[int, int], wp.Stream] = {}


def indexed_device(device: torch.device | str) -> torch.device:
  """The torch device with its index: `--device cuda` arrives as torch.device("cuda"), index None,
  which Warp cannot map; no index means torch's current CUDA device."""
  device = torch.device(device)
  if device.type == "cuda" and device.index is None:
    device = torch.device("cuda", torch.cuda.current_device())
  return device


def warp_device(device: torch.device | str):
  """Warp's device for a torch device. wp.device_from_torch indexes Warp's CUDA devices by the
  torch index, so an indexless one was a TypeError, which CPU tests never reach."""
  wp.init()  # no-op once Warp is up; this may be a process's first Warp call
  return wp.device_from_torch(indexed_device(device))


def warp_stream(stream: torch.cuda.Stream) -> wp.Stream:
  """The kept Warp handle on a torch CUDA stream."""
  key = (stream.device.index, stream.cuda_stream)
  handle = _handles.get(key)
  if handle is None:
    handle = _handles[key] = wp.stream_from_torch(stream)
  return handle


def current_warp_stream(device: torch.device | str) -> wp.Stream:
  """The kept Warp handle on torch's current stream of a CUDA device."""
  return warp_stream(torch.cuda.current_stream(device))


def launch_stream(device: torch.device) -> wp.Stream | None:
  """The stream for a Warp launch that belongs with torch work on `device`: torch's current one on
  CUDA (in order with the kernels around it, and inside a capture), None (synchronous) on the CPU."""
  return current_warp_stream(device) if device.type == "cuda" else None
