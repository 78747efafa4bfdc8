"""Our Warp kernels compile for a GPU on a machine without one.

CI and laptops run every kernel on Warp's CPU device, so a construct that only CUDA code generation
rejects (inline PTX, a CUDA-only builtin, a register-hungry loop) would first fail on the GPU
machine, which is scarce. Warp's Linux wheels carry NVRTC, which compiles a module ahead of time
for an architecture with no driver present; here each module goes to an sm_90 (H100, H200) cubin.
"""

import re
import sys
from pathlib import Path

import pytest
import warp as wp

from diayn_warp.diayn import kernels as diayn_kernels
from diayn_warp.sim import kernels as sim_kernels

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
import update_timeline

# Warp's macOS and Windows-on-ARM wheels have no CUDA toolchain; its Linux x86-64 and aarch64 ones do.
pytestmark = pytest.mark.skipif(sys.platform != "linux", reason="Warp ships NVRTC in its Linux wheels only")


@pytest.mark.parametrize("module", [diayn_kernels, sim_kernels, update_timeline], ids=lambda m: m.__name__)
def test_module_compiles_to_an_sm90_cubin(module, tmp_path):
  outputs = wp.compile_aot_module(module, arch=90, module_dir=tmp_path, use_ptx=False)
  assert len(outputs) == 1 and outputs[0].suffix == ".cubin"
  cubin = outputs[0].read_bytes()
  assert cubin[:4] == b"\x7fELF", "a cubin is an ELF object"
  # Every kernel of the module is in it, by its (hashed) entry name.
  kernels = [k for k in vars(module).values() if isinstance(k, wp.Kernel)]
  assert kernels
  for kernel in kernels:
    assert kernel.key.encode() in cubin, f"{kernel.key} missing from {outputs[0].name}"


def test_timeline_stamp_reads_the_global_timer_in_cuda_code(tmp_path):
  """On the CPU the stamp's native function returns 0; only the CUDA path reads %globaltimer."""
  wp.compile_aot_module(update_timeline, arch=90, module_dir=tmp_path, use_ptx=True)
  (ptx,) = tmp_path.glob("*.sm90.ptx")
  assert ptx.read_text().count("%globaltimer") >= 1


def test_update_kernels_keep_their_state_in_registers(tmp_path):
  """No forward kernel of the update touches local memory: a vector indexed by a loop variable
  spills there, and that made the Adam step's kernel ~3x slower on an H200 (docs/benchmarks.md,
  2026-12-20). (The env's observe and reset_worlds kernels do use some; they run per world.)"""
  module = diayn_kernels
  wp.compile_aot_module(module, arch=90, module_dir=tmp_path, use_ptx=True)
  (ptx,) = tmp_path.glob("*.sm90.ptx")
  entries = re.findall(r"\.visible \.entry (\w+)(.*?)(?=\.visible \.entry |\Z)", ptx.read_text(), re.S)
  forward = {name: body for name, body in entries if name.endswith("_cuda_kernel_forward")}
  assert len(forward) == len([k for k in vars(module).values() if isinstance(k, wp.Kernel)])
  spilling = sorted(name for name, body in forward.items() if re.search(r"\b(?:ld|st)\.local\b", body))
  assert not spilling, f"local memory in {spilling}"
