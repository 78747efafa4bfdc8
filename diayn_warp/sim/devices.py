"""Which device a run uses: the default, or the one asked for, checked against this machine."""

from __future__ import annotations

import re

import torch
import warp as wp


def default_device() -> str:
  return "cuda" if torch.cuda.is_available() and wp.is_cuda_available() else "cpu"


def resolve_device(device: str | None) -> str:
  """`device` checked against this machine ('cpu', 'cuda' or 'cuda:N' of a present GPU), or the default."""
  if device is None:
    return default_device()
  if not re.fullmatch(r"cpu|cuda(:\d+)?", device):
    raise ValueError(f"--device {device!r}: use 'cpu', 'cuda' or 'cuda:N'")
  if device != "cpu":
    if not (
      torch.cuda.is_available() and wp.is_cuda_available()
    ):  # torch first: it asks no driver when built without CUDA
      raise ValueError(f"--device {device}: CUDA is not available on this machine; pass --device cpu")
    count = torch.cuda.device_count()
    if int(device.partition(":")[2] or 0) >= count:
      raise ValueError(f"--device {device}: this machine has {count} CUDA device(s), cuda:0 to cuda:{count - 1}")
  return device
