"""Adam over one flat buffer per network: a whole-network step in one kernel (and its target's average).

torch's fused Adam hands each block of its multi-tensor kernel a 65536-element chunk: a 3x256
network of ~150 k weights gets a dozen blocks, and on an H100/H200 the three optimizer steps of
a SAC + discriminator update took ~150 us of a ~1.3 ms captured update, bound by latency, not by
the 20 MB they move (docs/benchmarks.md, tools/profile_update.py). Here a network's parameters
are views into one buffer, the step is one Warp kernel with a thread per element that reads each
gradient where autograd left it, and the target critic, laid out the same way, follows inside the
same kernel. The bias corrections come from a one-thread kernel that `begin_step` may launch early,
on another stream, off the update's critical path.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Callable

import torch
import warp as wp
from torch.optim.adam import adam

from diayn_warp.diayn import kernels
from diayn_warp.sim.streams import launch_stream, warp_device

# Element alignment of each parameter inside a flat buffer: 256 bytes, so every view keeps the
# alignment cuBLAS and Triton kernels expect of a fresh allocation.
_ALIGN = 64


class FlatParameters:
  """Re-points parameters (same dtype and device) into one contiguous buffer, each at an aligned
  offset; the padding between them stays zero. Modules that own the parameters see no change:
  `load_state_dict` and in-place updates write through the views."""

  def __init__(self, params):
    self.params = list(params)
    if not self.params:
      raise ValueError("FlatParameters needs at least one parameter")
    first = self.params[0]
    if any(p.dtype != first.dtype or p.device != first.device for p in self.params):
      raise ValueError("FlatParameters: every parameter must share one dtype and device")
    self.offsets, total = [], 0
    for p in self.params:
      self.offsets.append(total)
      total += -(-p.numel() // _ALIGN) * _ALIGN
    self.buffer = torch.zeros(total, dtype=first.dtype, device=first.device)
    # read-only zeros: the padding's gradient, and the gradient of a parameter that got none
    self._zeros = torch.zeros(max(p.numel() for p in self.params) + _ALIGN, dtype=first.dtype, device=first.device)
    ends = [*self.offsets[1:], total]
    self._pads = [
      self._zeros[: end - o - p.numel()] if end - o > p.numel() else None
      for p, o, end in zip(self.params, self.offsets, ends)
    ]
    with torch.no_grad():
      for p, view in zip(self.params, self.views(self.buffer)):
        view.copy_(p)
        p.data = view

  def views(self, buffer: torch.Tensor) -> list[torch.Tensor]:
    """Each parameter's slice of a buffer laid out like this one, shaped like the parameter."""
    return [buffer[o : o + p.numel()].view_as(p) for o, p in zip(self.offsets, self.params)]

  def gather_grads(self, out: torch.Tensor) -> None:
    """Copy every parameter's gradient (zero where there is none) into `out`, laid out like the
    buffer: one concatenation kernel."""
    pieces = []
    for p, pad in zip(self.params, self._pads):
      pieces.append(p.grad.reshape(-1) if p.grad is not None else self._zeros[: p.numel()])
      if pad is not None:
        pieces.append(pad)
    torch.cat(pieces, out=out)

  def same_layout(self, other: FlatParameters) -> bool:
    return (
      self.offsets == other.offsets
      and self.buffer.shape == other.buffer.shape
      and [p.shape for p in self.params] == [p.shape for p in other.params]
    )

  def check_bound(self) -> None:
    base, size = self.buffer.data_ptr(), self.buffer.element_size()
    if any(p.data_ptr() != base + size * o for p, o in zip(self.params, self.offsets)):
      raise RuntimeError(
        "the parameters no longer live in their flat buffer (a module .to() or a parameter replaced "
        "after the optimizer was built): build the optimizer after moving the network"
      )


class FlatAdam(torch.optim.Optimizer):
  """torch.optim.Adam (no weight decay, amsgrad or maximize) over one flat buffer.

  Same update as torch's Adam to float32 rounding, except that a parameter without a gradient is
  stepped with a zero one (torch's Adam skips it; every parameter of the agent's networks gets a
  gradient in each update). Only the parameter objects it was built with are checked: a module
  given new Parameter objects needs a new optimizer. Its state_dict has torch.optim.Adam's layout
  (per-parameter step, exp_avg, exp_avg_sq), so checkpoints load either way. The step count lives
  on the device and the step makes no host sync: a CUDA graph can capture it.

  `grad_hook`, when set, is called in each step with the flat gradient (every parameter's gathered
  into one buffer laid out like the weights), on the step's stream just before the update, and may
  change it in place: distributed training averages it over the processes there, one collective
  per network and step.
  """

  def __init__(
    self,
    params,
    lr: float = 1e-3,
    betas: tuple[float, float] = (0.9, 0.999),
    eps: float = 1e-8,
    warp_kernel: bool | None = None,
  ):
    """warp_kernel: step with the Warp kernels (default on CUDA) or with torch ops on the flat
    buffers (default on the CPU, where Warp's kernels run on one thread and torch's on all)."""
    params = list(params)
    # torch.optim.Adam's group keys, so either optimizer loads the other's state_dict
    defaults = dict(
      lr=lr,
      betas=tuple(betas),
      eps=eps,
      weight_decay=0.0,
      amsgrad=False,
      maximize=False,
      foreach=None,
      capturable=False,
      differentiable=False,
      fused=None,
    )
    super().__init__(params, defaults)
    if len(self.param_groups) != 1:
      raise ValueError("FlatAdam takes one parameter group")
    self.flat = FlatParameters(self.param_groups[0]["params"])
    buffer = self.flat.buffer
    self._grad, self._exp_avg, self._exp_avg_sq = (torch.zeros_like(buffer) for _ in range(3))
    self._step = torch.zeros(1, dtype=torch.float32, device=buffer.device)
    self._coef = torch.zeros(2, dtype=torch.float32, device=buffer.device)
    self.warp_kernel = buffer.is_cuda if warp_kernel is None else warp_kernel
    self._wp_device = warp_device(buffer.device)
    self._arrays = {
      name: wp.from_torch(t)
      for name, t in (
        ("param", buffer),
        ("grad", self._grad),
        ("exp_avg", self._exp_avg),
        ("exp_avg_sq", self._exp_avg_sq),
        ("step", self._step),
        ("coef", self._coef),
      )
    }
    self._target: FlatParameters | None = None
    self._target_array = self._arrays["param"]  # the kernel's target: itself (untouched at tau 0) until track()
    self._tau = 0.0
    self._coefficients_pending = False
    self._grads_read: list[torch.Tensor] = []  # kept until the next step: the kernel reads them in place
    self.grad_hook: Callable[[torch.Tensor], None] | None = None
    self._bind_state()

  def track(self, target: FlatParameters, tau: float) -> None:
    """After each step, move `target` (laid out like these parameters: a target network) a
    fraction tau toward them: target += tau * (params - target), in the step's own kernel."""
    if not self.flat.same_layout(target):
      raise ValueError(
        "FlatAdam.track: the target's parameters must be laid out like the optimizer's (a copy of the network)"
      )
    if not 0.0 < tau <= 1.0:
      raise ValueError(f"FlatAdam.track: tau={tau} must be in (0, 1]")
    self._target, self._target_array, self._tau = target, wp.from_torch(target.buffer), float(tau)

  def _moments(self):
    """(parameter, its exp_avg view, its exp_avg_sq view) for each parameter."""
    return zip(self.flat.params, self.flat.views(self._exp_avg), self.flat.views(self._exp_avg_sq))

  def _bind_state(self) -> None:
    step = self._step.view(())
    self.state = defaultdict(dict)
    for p, m, v in self._moments():
      self.state[p] = {"step": step, "exp_avg": m, "exp_avg_sq": v}

  def state_dict(self) -> dict:
    """torch.optim.Adam's layout, as copies: our state tensors are views into the flat buffers (and
    one step count shared by all), which an optimizer loading this dict in place would otherwise alias."""
    state = super().state_dict()
    state["state"] = {i: {key: value.clone() for key, value in entry.items()} for i, entry in state["state"].items()}
    return state

  def load_state_dict(self, state_dict: dict) -> None:
    # Refused before anything is loaded: a refused state leaves this optimizer as it was.
    for group in state_dict.get("param_groups", []):
      for key in ("weight_decay", "amsgrad", "maximize"):
        if group.get(key):
          raise ValueError(f"optimizer state: {key}={group[key]} is not supported by FlatAdam")
    steps = {float(saved["step"]) for saved in state_dict.get("state", {}).values() if "step" in saved}
    if len(steps) > 1:
      raise ValueError(f"optimizer state: parameters at different step counts {sorted(steps)}; FlatAdam keeps one")
    super().load_state_dict(state_dict)  # checks the groups and maps the saved state onto our parameters
    loaded = self.state
    with torch.no_grad():
      for p, m, v in self._moments():
        saved = loaded.get(p, {})
        for moment, key in ((m, "exp_avg"), (v, "exp_avg_sq")):  # a parameter never stepped has no moments yet
          moment.copy_(saved[key]) if key in saved else moment.zero_()
      self._step.fill_(steps.pop() if steps else 0.0)
    self._coefficients_pending = False  # a begun step's bias corrections were for the old count
    self._bind_state()

  @torch.no_grad()
  def begin_step(self) -> None:
    """Advance the step count and compute its bias corrections now, on the current stream (one
    thread): the next `step` then launches its update alone. A stream that runs `step` must be
    ordered after this one. Called twice before a step, it computes them once."""
    if not self.warp_kernel or self._coefficients_pending:
      return  # torch's Adam counts its own steps
    group = self.param_groups[0]
    beta1, beta2 = group["betas"]
    wp.launch(
      kernels.adam_coefficients,
      1,
      inputs=[float(group["lr"]), float(beta1), float(beta2)],
      outputs=[self._arrays["step"], self._arrays["coef"]],
      device=self._wp_device,
      stream=launch_stream(self.flat.buffer.device),
    )
    self._coefficients_pending = True

  def forget_begun_step(self) -> None:
    """Drop a begun step that will not be taken: a failed CUDA graph capture ran none of its
    kernels, so the eager retry must compute the bias corrections (and count the step) again."""
    self._coefficients_pending = False

  @torch.no_grad()
  def step(self, closure=None):
    loss = None
    if closure is not None:
      with torch.enable_grad():
        loss = closure()
    self.flat.check_bound()
    if self._target is not None:
      self._target.check_bound()  # a replaced target parameter would stop following
    group = self.param_groups[0]
    beta1, beta2 = group["betas"]
    if not self.warp_kernel:
      self._flat_grad()
      self._torch_step(float(group["lr"]), beta1, beta2, float(group["eps"]))
      if self._target is not None:
        self._target.buffer.lerp_(self.flat.buffer, self._tau)
      return loss
    self.begin_step()
    count, ptrs, starts, sizes = self._grad_segments()
    a = self._arrays
    wp.launch(
      kernels.adam_update,
      self.flat.buffer.numel(),
      inputs=[
        float(beta1),
        float(beta2),
        float(group["eps"]),
        self._tau,
        count,
        kernels.adam_grad_ptrs(*ptrs),
        kernels.adam_grad_ints(*starts),
        kernels.adam_grad_ints(*sizes),
        a["coef"],
      ],
      outputs=[a["param"], a["exp_avg"], a["exp_avg_sq"], self._target_array],
      device=self._wp_device,
      stream=launch_stream(self.flat.buffer.device),
    )
    self._coefficients_pending = False
    return loss

  def _grad_segments(self) -> tuple[int, list[int], list[int], list[int]]:
    """The segment count, and per segment the float32 gradient's address (0: none), its start in
    the buffer and its size, padded to the kernel's segment count. A segment is a parameter; a
    network of more parameters than that, or one with a grad_hook, has its gradients concatenated
    first (one kernel more)."""
    total = kernels.ADAM_GRAD_SEGMENTS
    params = self.flat.params
    if len(params) > total or self.grad_hook is not None:
      self._grads_read = [self._flat_grad()]
      ptrs, starts, sizes = [self._grad.data_ptr()], [0], [self._grad.numel()]
    else:
      grads = [None if p.grad is None else p.grad.detach().to(torch.float32).contiguous() for p in params]
      self._grads_read = [g for g in grads if g is not None]
      ptrs = [0 if g is None else g.data_ptr() for g in grads]
      starts, sizes = list(self.flat.offsets), [p.numel() for p in params]
    count, pad = len(ptrs), total - len(ptrs)
    return count, ptrs + [0] * pad, starts + [0] * pad, sizes + [0] * pad

  def _flat_grad(self) -> torch.Tensor:
    """Every parameter's gradient gathered into the flat gradient buffer, then through grad_hook."""
    self.flat.gather_grads(self._grad)
    if self.grad_hook is not None:
      self.grad_hook(self._grad)
    return self._grad

  def _torch_step(self, lr: float, beta1: float, beta2: float, eps: float) -> None:
    """torch's fused Adam on the flat buffers: on the CPU one multi-threaded pass (on CUDA its
    65536-element chunks are what the Warp kernel avoids)."""
    adam(
      [self.flat.buffer],
      [self._grad],
      [self._exp_avg],
      [self._exp_avg_sq],
      [],
      [self._step.view(())],
      fused=True,
      amsgrad=False,
      beta1=beta1,
      beta2=beta2,
      lr=lr,
      weight_decay=0.0,
      eps=eps,
      maximize=False,
    )
