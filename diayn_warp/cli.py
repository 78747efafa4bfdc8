"""`diayn-warp` command line: one subcommand per job, each configured by a typed dataclass."""

from __future__ import annotations

import dataclasses
import logging
import os
import sys
import tyro

# Kernel-cache chatter is noise on a terminal; set DIAYN_WARP_VERBOSE=1 to see it.
_VERBOSE = bool(os.environ.get("DIAYN_WARP_VERBOSE"))


class CliError(Exception):
  """A bad input the user can fix; printed as one line, exit code 2."""


@dataclasses.dataclass
class ExportConfig:
  """Export trained skills as a bundle (ONNX policy and discriminator, weights, manifest)."""

  source: tyro.conf.Positional[str]
  """A run directory (its latest checkpoint is used) or a checkpoint file."""
  out: str
  """Bundle path: NAME.skills (a directory) or NAME.skills.zip (one file)."""


def _commands():
  from diayn_warp.sim.bench import BenchEnvConfig
  from diayn_warp.train.config import TrainConfig

  from diayn_warp.uses.best_skill import BestSkillConfig
  from diayn_warp.uses.finetune import FinetuneConfig
  from diayn_warp.uses.hrl import HRLConfig
  from diayn_warp.uses.imitation import ImitateConfig, MakeExpertsConfig

  return {
    "train": TrainConfig, "export": ExportConfig, "best-skill": BestSkillConfig, "finetune": FinetuneConfig, "hrl": HRLConfig,
    "imitate": ImitateConfig, "make-experts": MakeExpertsConfig, "bench-env": BenchEnvConfig,
  }  # fmt: skip


def _dispatch(config) -> None:
  from diayn_warp.export import export
  from diayn_warp.sim.bench import BenchEnvConfig, run
  from diayn_warp.train import TrainConfig, train

  if isinstance(config, TrainConfig):
    result = train(config)
    if config.export and not result.interrupted:
      print(f"skill bundle: {export(result.checkpoint, result.run_dir / 'library.skills')}", flush=True)
  elif isinstance(config, ExportConfig):
    print(f"wrote {export(config.source, config.out)}")
  elif isinstance(config, BenchEnvConfig):
    run(config)
  else:
    from diayn_warp.uses.best_skill import BestSkillConfig, best_skill
    from diayn_warp.uses.finetune import FinetuneConfig, finetune
    from diayn_warp.uses.hrl import HRLConfig, hrl
    from diayn_warp.uses.imitation import ImitateConfig, MakeExpertsConfig, imitate, make_experts

    handlers = {BestSkillConfig: best_skill, FinetuneConfig: finetune, HRLConfig: hrl, ImitateConfig: imitate, MakeExpertsConfig: make_experts}
    handlers[type(config)](config)


def main(argv: list[str] | None = None) -> int:
  import warp as wp

  from skill_library import BundleError

  if not _VERBOSE:
    wp.config.quiet = True
    wp.config.log_level = wp.LOG_WARNING
  logging.basicConfig(level=logging.INFO, format="%(message)s")
  commands = _commands()
  config = tyro.extras.subcommand_cli_from_dict(
    commands, args=argv, prog="diayn-warp", description="Unsupervised skill discovery on MuJoCo-Warp."
  )
  try:
    _dispatch(config)
  except KeyboardInterrupt:
    print("diayn-warp: interrupted", file=sys.stderr)
    return 130
  except (CliError, ValueError, FileNotFoundError, BundleError) as exc:
    print(f"diayn-warp: error: {exc}", file=sys.stderr)
    return 2
  return 0


if __name__ == "__main__":
  sys.exit(main())
