#!/usr/bin/env python3
"""Every mode of the update as training runs it, against an eager single-stream recomputation.

    python tools/check_update.py --device cuda                 # all 16 modes at half_cheetah's sizes
    python tools/check_update.py --device cuda --modes bf16-compiled-cublaslt-simultaneous
    python tools/check_update.py --device cuda --n-step 3     # n-step targets (batches with successors)
    compute-sanitizer --tool racecheck python tools/check_update.py --device cuda --batch 1024 --updates 2 --modes ...

A mode is a precision (fp32, bf16), the stages (eager, compiled), the matrix library (cublas,
cublaslt) and the update order (simultaneous, sequential). Per mode, three agents start from the
same weights and take --updates updates on the same synthetic batches (fixed policy noise):

  run   the update as the trainer runs it: side streams, captured as one CUDA graph and replayed,
        its metrics summed on the device as the Runner sums them (on the CPU: eager, one stream)
  same  the same stages and precision, eager, on one stream: what the schedule alone may change
  math  eager float32 stages on one stream: the update's math

Compared with `same` and with `math`: the weight change of all updates together (every network,
the target critics, log alpha) as ||change(run) - change(ref)|| / ||change(ref)||, and each
update's every metric (read from the device sums after each replay) as |run - ref| against
atol + rtol |ref|. Tolerances (TOLERANCES) are per precision and stages; exits 1 on any excess.
"""

from __future__ import annotations

import dataclasses
import itertools
import sys

import tool_args
import torch

PRECISIONS, STAGES, LIBRARIES, ORDERS = (
  ("fp32", "bf16"),
  ("eager", "compiled"),
  ("cublas", "cublaslt"),
  ("simultaneous", "sequential"),
)
# (weight-change relative norm, metric rtol, metric atol) vs `same` and vs `math`, by (precision, stages).
# vs same: the schedule must not change the arithmetic (streams and graphs reorder no reduction).
# vs math: compiled stages fuse float32 reductions in another order (2e-6 to 7e-6 measured, 4
# updates at batch 8192 on an H200); bf16 rounds every product's inputs to 8 bits, and Adam's first
# steps move each weight by about lr x sign(gradient), so weights whose gradients are near zero step
# apart: 6.1e-2 to 6.2e-2 measured at batch 8192 (H100 and H200), 9.6e-2 at batch 1024 (fewer rows
# average the rounding out), metrics within 0.16 of their tolerance; 0.2 leaves room for both.
TOLERANCES = {
  ("fp32", "eager"): {"same": (1e-5, 1e-5, 1e-6), "math": (1e-5, 1e-5, 1e-6)},
  ("fp32", "compiled"): {"same": (1e-5, 1e-5, 1e-6), "math": (2e-3, 1e-4, 1e-5)},
  ("bf16", "eager"): {"same": (1e-5, 1e-5, 1e-6), "math": (0.2, 2e-2, 2e-3)},
  ("bf16", "compiled"): {"same": (1e-5, 1e-5, 1e-6), "math": (0.2, 2e-2, 2e-3)},
}


@dataclasses.dataclass(frozen=True)
class Mode:
  precision: str
  stages: str
  library: str
  order: str

  @property
  def name(self) -> str:
    return f"{self.precision}-{self.stages}-{self.library}-{self.order}"

  @classmethod
  def parse(cls, name: str) -> Mode:
    parts = name.split("-")
    choices = (PRECISIONS, STAGES, LIBRARIES, ORDERS)
    if len(parts) != 4 or any(p not in c for p, c in zip(parts, choices)):
      raise ValueError(
        f"mode {name!r}: write PRECISION-STAGES-LIBRARY-ORDER, e.g. bf16-compiled-cublaslt-simultaneous "
        f"({' / '.join('|'.join(c) for c in choices)})"
      )
    return cls(*parts)


ALL_MODES = [Mode(*parts) for parts in itertools.product(PRECISIONS, STAGES, LIBRARIES, ORDERS)]


def make_agent(args, mode: Mode, bf16: bool, compiled: bool):
  """An agent with auto-tuned alpha (so alpha's step is checked too), seeded: every agent of a mode
  starts from the same weights."""
  from diayn_warp.diayn import DIAYNAgent, DiscriminatorConfig, FeatureSpec, SACConfig

  hidden = tuple(args.hidden)
  disc = DiscriminatorConfig(hidden=hidden)
  sac = SACConfig(
    hidden=hidden,
    autotune_alpha=True,
    update_order=mode.order,
    normalize_obs=args.normalize_obs,
    critic_layer_norm=args.critic_layer_norm,
    n_step=args.n_step,
  )
  torch.manual_seed(args.seed)
  features = FeatureSpec.resolve(disc, [f"o{i}" for i in range(args.obs_dim)])
  agent = DIAYNAgent(
    args.obs_dim,
    args.act_dim,
    args.skills,
    features,
    [-1.0] * args.act_dim,
    [1.0] * args.act_dim,
    sac,
    disc,
    args.device,
    bf16=bf16,
  )
  if args.normalize_obs:  # statistics away from (0, 1), as a collection leaves them
    g = torch.Generator().manual_seed(args.seed + 2)
    agent.actor.observe((torch.randn(1024, args.obs_dim, generator=g) * 3 + 1).to(args.device))
  if compiled:
    agent.stages = agent.compiled_stages()
  return agent


def make_batches(args, n: int) -> list[dict[str, torch.Tensor]]:
  """n batches like the replay's: unit-normal observations and features, actions in the bounds,
  terminated and invalid rows (a diverged world's), fixed policy noise; with --n-step, each row's
  successors as "later_*" columns, the same way (chains cut by each kind of row)."""
  g = torch.Generator().manual_seed(args.seed + 1)
  rows, obs, act = args.batch, args.obs_dim, args.act_dim

  def randn(*shape):
    return torch.randn(*shape, generator=g)

  def transitions(*lead):
    t = dict(
      obs=randn(*lead, rows, obs),
      next_obs=randn(*lead, rows, obs),
      action=torch.rand(*lead, rows, act, generator=g) * 2 - 1,
      skill=torch.randint(args.skills, (*lead, rows), generator=g),
      terminated=(torch.rand(*lead, rows, generator=g) < 0.05).float(),
      truncated=(torch.rand(*lead, rows, generator=g) < 0.05).float(),
      valid=(torch.rand(*lead, rows, generator=g) > 0.02).float(),
    )
    t["feat"], t["next_feat"] = t["obs"], t["next_obs"]
    return t

  batches = []
  for _ in range(n):
    b = dict(**transitions(), noise_next=randn(rows, act), noise_pi=randn(rows, act))
    if args.n_step > 1:  # a chain keeps its first row's skill
      b.update({f"later_{k}": v for k, v in transitions(args.n_step - 1).items() if k != "skill"})
    batches.append({k: v.to(args.device) for k, v in b.items()})
  return batches


def single_stream(agent) -> None:
  from diayn_warp.diayn.update import UpdateSchedule

  agent.schedule = UpdateSchedule("single")


def state_tensors(agent) -> list[torch.Tensor]:
  """Every tensor an update writes: weights, buffers, optimizer moments and step counts."""
  tensors = [*agent.parameters(), *agent.buffers()]
  for opt in (agent.actor_opt, agent.critic_opt, agent.disc_opt, agent.alpha_opt):
    for state in opt.state.values() if opt is not None else ():
      tensors += [v for v in state.values() if torch.is_tensor(v)]
  return tensors


def weight_vector(agent) -> torch.Tensor:
  return torch.cat([p.detach().double().flatten() for p in agent.parameters()])


def run_eager(agent, batches) -> list[dict[str, float]]:
  return [{k: float(v) for k, v in agent.update(batch).items()} for batch in batches]


def run_as_trained(agent, batches, cuda: bool) -> list[dict[str, float]]:
  """The updates as the trainer runs them, metrics read from the device sums after each update."""
  from diayn_warp.train.graphs import CapturedStep

  sums = torch.zeros(len(agent.METRICS), device=batches[0]["obs"].device)
  static = {k: v.clone() for k, v in batches[0].items()}
  step = lambda: agent.update(static, sums=sums)  # noqa: E731
  if cuda:
    start = [t.detach().clone() for t in state_tensors(agent)]
    graph = CapturedStep(step, static["obs"].device, "update check", warmup=1)
    graph()  # warm-up, eager
    graph()  # capture and one replay
    if not graph.captured:
      raise RuntimeError(f"the update did not capture: {graph.failed}")
    with torch.no_grad():  # back to the shared start, in place: the graph holds these addresses
      for t, s in zip(state_tensors(agent), start):
        t.copy_(s)
      sums.zero_()
    step = graph
  metrics, before = [], torch.zeros_like(sums)
  for batch in batches:
    for k, v in batch.items():
      static[k].copy_(v)
    step()
    now = sums.clone()
    metrics.append({k: float(v) for k, v in zip(agent.METRICS, (now - before).tolist())})
    before = now
  return metrics


def compare(run_agent, run_metrics, start, ref_agent, ref_metrics, tolerance) -> tuple[bool, str]:
  rel_tol, rtol, atol = tolerance
  change_run, change_ref = weight_vector(run_agent) - start, weight_vector(ref_agent) - start
  weights = float((change_run - change_ref).norm() / change_ref.norm().clamp_min(1e-30))
  worst, worst_key, ok = 0.0, "", weights <= rel_tol and bool(torch.isfinite(change_run).all())
  for i, (ours, theirs) in enumerate(zip(run_metrics, ref_metrics)):
    for key, ref in theirs.items():
      excess = abs(ours[key] - ref) / (atol + rtol * abs(ref))
      if not excess <= 1.0:  # a NaN fails too
        ok = False
      if not excess <= worst:
        worst, worst_key = excess, f"{key} of update {i + 1} ({ours[key]:.6g} vs {ref:.6g})"
  return ok, f"weights {weights:.2e} (tol {rel_tol:.0e}), worst metric {worst:.2f} x tol: {worst_key}"


def check_mode(args, mode: Mode, batches) -> bool:
  cuda = args.device.startswith("cuda")
  if cuda:
    torch.backends.cuda.preferred_blas_library(mode.library)
  compiled, bf16 = mode.stages == "compiled", mode.precision == "bf16"
  run = make_agent(args, mode, bf16, compiled)
  start = weight_vector(run)
  run_metrics = run_as_trained(run, batches, cuda)
  ok, lines = True, []
  for name, (ref_bf16, ref_compiled) in (("same", (bf16, compiled)), ("math", (False, False))):
    ref = make_agent(args, mode, ref_bf16, ref_compiled)
    single_stream(ref)
    good, line = compare(
      run, run_metrics, start, ref, run_eager(ref, batches), TOLERANCES[mode.precision, mode.stages][name]
    )
    ok &= good
    lines.append(f"vs {name}: {line}")
  print(f"{mode.name}: {' | '.join(lines)} -> {'ok' if ok else 'MISMATCH'}", flush=True)
  return ok


def main() -> int:
  parser = tool_args.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--device", default="cuda", help="cuda, cuda:N, or cpu (eager fp32 modes only: a smoke run)")
  parser.add_argument(
    "--modes",
    nargs="+",
    default=None,
    help="modes to check (default: all 16 on CUDA, the eager fp32 cuBLAS two on the CPU)",
  )
  parser.add_argument("--updates", type=int, default=8)
  parser.add_argument("--batch", type=int, default=8192)
  parser.add_argument("--skills", type=int, default=50)
  parser.add_argument("--obs-dim", type=int, default=17, help="half_cheetah's")
  parser.add_argument("--act-dim", type=int, default=6, help="half_cheetah's")
  parser.add_argument(
    "--hidden", type=int, nargs="+", default=[300, 300], help="widths of every network (the defaults')"
  )
  parser.add_argument("--seed", type=int, default=0)
  parser.add_argument("--normalize-obs", action="store_true", help="the agents' sac.normalize_obs")
  parser.add_argument("--critic-layer-norm", action="store_true", help="the agents' sac.critic_layer_norm")
  parser.add_argument("--n-step", type=int, default=1, help="the agents' sac.n_step (batches with successors)")
  args = parser.parse_args()
  for flag in ("updates", "batch", "skills", "obs_dim", "act_dim", "n_step"):
    if getattr(args, flag) < 1:
      parser.error(f"--{flag.replace('_', '-')} must be >= 1 (got {getattr(args, flag)})")
  if min(args.hidden) < 1:
    parser.error(f"--hidden widths must be >= 1 (got {args.hidden})")
  cuda = args.device.startswith("cuda")
  if cuda and not torch.cuda.is_available():
    parser.error("--device cuda: torch sees no CUDA GPU on this machine; use --device cpu for a smoke run")
  if not cuda and args.device != "cpu":
    parser.error(f"--device {args.device}: use cuda, cuda:N or cpu")
  try:
    modes = [Mode.parse(m) for m in args.modes] if args.modes else None
  except ValueError as exc:
    parser.error(str(exc))
  if modes is None:
    modes = (
      ALL_MODES
      if cuda
      else [m for m in ALL_MODES if m.precision == "fp32" and m.stages == "eager" and m.library == "cublas"]
    )
  if not cuda and any(m.precision == "bf16" or m.stages == "compiled" or m.library == "cublaslt" for m in modes):
    parser.error("on the CPU only fp32-eager-cublas-* modes run (bf16, compiled stages and cuBLASLt are the GPU's)")
  if cuda:
    torch.backends.cuda.matmul.allow_tf32 = False  # float32 products stay float32, as the math reference's
  import warp as wp

  wp.config.quiet = True
  batches = make_batches(args, args.updates)
  failed = [m.name for m in modes if not check_mode(args, m, batches)]
  print(f"{len(modes) - len(failed)} of {len(modes)} modes ok" + (f"; MISMATCH: {', '.join(failed)}" if failed else ""))
  return 1 if failed else 0


if __name__ == "__main__":
  sys.exit(main())
