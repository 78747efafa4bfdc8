"""torch's CPU thread count on a CPU run, chosen beside Warp's CPU kernels, which run on one thread.

torch's default, one thread per core, fights the Warp kernels and anything else on the machine for
the cores: on a 2-core CPU with one other busy process a training iteration of the default run took
about 25 times as long with torch's two threads as with one (docs/benchmarks.md, "torch's CPU
threads"), and idle one thread was as fast. So a CPU run uses 1 thread unless told otherwise:
`--torch-threads N` on `diayn-warp train`, or the environment variable DIAYN_WARP_TORCH_THREADS=N
for every command (and the tests). GPU runs keep torch's own default.
"""

from __future__ import annotations

import os

ENV_VAR = "DIAYN_WARP_TORCH_THREADS"
DEFAULT = 1


def torch_threads(requested: int | None = None) -> int:
  """The thread count a CPU run uses: `requested`, else $DIAYN_WARP_TORCH_THREADS, else 1."""
  if requested is not None:
    if isinstance(requested, bool) or not isinstance(requested, int) or requested < 1:
      raise ValueError(f"--torch-threads must be an integer >= 1 (got {requested!r})")
    return requested
  text = os.environ.get(ENV_VAR, "").strip()
  if not text:
    return DEFAULT
  try:
    value = int(text)
  except ValueError:
    value = 0
  if value < 1:
    raise ValueError(f"{ENV_VAR}={text!r}: set it to an integer >= 1 (torch's CPU threads), or unset it for {DEFAULT}")
  return value


def use_for(device: str, requested: int | None = None) -> int | None:
  """Set torch's intra-op threads for a run on `device` ('cpu': torch_threads(requested)); a CUDA
  device keeps torch's default. Returns the count set, or None."""
  if device != "cpu":
    return None
  import torch

  threads = torch_threads(requested)
  if torch.get_num_threads() != threads:
    torch.set_num_threads(threads)
  return threads
