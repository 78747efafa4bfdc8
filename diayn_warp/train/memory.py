"""A run's large allocations, sized from its config and checked against the device's free memory
before they are made: a too-large value is a one-line error naming its flag, not an allocator
traceback (or the out-of-memory killer) minutes into the run."""

from __future__ import annotations

import torch

from diayn_warp.diayn.replay import ReplayBuffer
from diayn_warp.sim import BatchedEnv
from diayn_warp.sim.bench import array_bytes, world_bytes
from diayn_warp.train.config import TrainConfig


def free_bytes(device: str) -> int | None:
  """Memory a run can still allocate on `device` (CPU: the kernel's MemAvailable); None if unknown."""
  if device.startswith("cuda"):
    cuda = torch.device(device)
    cached = torch.cuda.memory_reserved(cuda) - torch.cuda.memory_allocated(cuda)  # torch's free blocks count too
    return torch.cuda.mem_get_info(cuda)[0] + cached
  try:
    with open("/proc/meminfo") as meminfo:
      for line in meminfo:
        if line.startswith("MemAvailable:"):
          return int(line.split()[1]) * 1024
  except OSError:
    pass
  return None


def _mlp_parameters(*sizes: int) -> int:
  return sum((n_in + 1) * n_out for n_in, n_out in zip(sizes, sizes[1:]))


def planned_bytes(cfg: TrainConfig, probe: BatchedEnv, feat_dim: int) -> dict[str, tuple[int, str]]:
  """What the run will allocate, by part: bytes and the flags that set them. `probe` is the run's
  env with any number of worlds (one will do): it gives the bytes of a world."""
  obs, act, k = probe.obs_dim, probe.act_dim, cfg.skills
  # A world's Warp arrays and its policy input concat(obs, one_hot(z)) (SkillSampler).
  per_world = world_bytes(probe) + 4 * (obs + k)
  actor = _mlp_parameters(obs + k, *cfg.sac.hidden, 2 * act)  # mean and log-std heads
  critics = 2 * _mlp_parameters(obs + k + act, *cfg.sac.hidden, 1)
  disc = _mlp_parameters(feat_dim, *cfg.disc.hidden, k)
  # float32 weights, autograd's gradients, FlatAdam's flat gradient and two moments of each
  # network, and the target critics' weights
  networks = 4 * (5 * (actor + critics + disc) + critics)
  eval_worlds = k * cfg.eval_episodes_per_skill
  # The evaluation env's worlds, their x-y traces and its own copy of the model.
  evaluation = int(eval_worlds * (per_world + 8 * cfg.eval_steps) + array_bytes(probe.model))
  replay = cfg.buffer_size * ReplayBuffer.bytes_per_row(obs, feat_dim, act, cfg.disc.reward_at_collection)
  return {
    "training worlds": (int(cfg.worlds * per_world + array_bytes(probe.model)), "--worlds"),
    "replay buffer": (replay, "--buffer-size"),
    "networks and optimizer state": (networks, "--skills, --sac.hidden or --disc.hidden"),
    "evaluation worlds": (
      evaluation,
      "--eval-episodes-per-skill, --eval-steps (default: the episode length) or --skills",
    ),
  }


def check_fits(parts: dict[str, tuple[int, str]], device: str, free: int | None) -> None:
  """Raise a ValueError naming the largest part and its flags when the parts exceed `free` bytes."""
  total = sum(size for size, _ in parts.values())
  if free is None or total <= free:
    return
  label, (size, flags) = max(parts.items(), key=lambda part: part[1][0])
  raise ValueError(
    f"this run needs about {_gib(total)} on {device}, more than the {_gib(free)} free (its {label} "
    f"{_gib(size)}): lower {flags}"
  )


def _gib(size: float) -> str:
  return f"{size / 2**30:,.1f} GiB"
