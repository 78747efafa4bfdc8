"""`diayn-warp` command line: one subcommand per job, each configured by a typed dataclass."""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import logging
import os
import re
import signal
import sys
from typing import Annotated

import tyro

from diayn_warp import interrupt
from diayn_warp.cli_parse import ParseError, parse, values_of


class CliError(Exception):
  """A bad input the user can fix; printed as one line, exit code 2."""


class _StdoutOutlivingItsReader:
  """sys.stdout while a command runs: once its reader has gone (`diayn-warp train | head`), the rest
  of what it prints goes to /dev/null and the command still finishes (a run writes its bundle and
  report), where the BrokenPipeError of a print would have stopped it."""

  def __init__(self, stream):
    self._stream, self.reader_gone = stream, False

  def write(self, text: str) -> int:
    try:
      return self._stream.write(text)
    except BrokenPipeError:
      self._lose_reader()
      return len(text)

  def flush(self) -> None:
    try:
      self._stream.flush()
    except BrokenPipeError:
      self._lose_reader()

  def _lose_reader(self) -> None:
    from skill_library.cli import quiet_stdout

    self.reader_gone = True
    quiet_stdout()

  def __getattr__(self, name):
    return getattr(self._stream, name)


@dataclasses.dataclass
class ExportConfig:
  """Export trained skills as a bundle (ONNX policy and discriminator, weights, manifest)."""

  source: tyro.conf.Positional[Annotated[str, tyro.conf.arg(metavar="RUN|CHECKPOINT|BUNDLE")]]
  """A run directory (its latest checkpoint is used), a checkpoint file, or a bundle to write again with this version (an older one gains the observation clip newer bundles state)."""
  out: str
  """Bundle path: NAME.skills (a directory) or NAME.skills.zip (one file)."""


def _commands():
  from diayn_warp.cli_configs import (
    BenchEnvConfig,
    BestSkillConfig,
    FinetuneConfig,
    HRLConfig,
    ImitateConfig,
    MakeExpertsConfig,
    RenderConfig,
    ReportConfig,
  )
  from diayn_warp.train.config import TrainConfig

  return {
    "train": TrainConfig,
    "export": ExportConfig,
    "best-skill": BestSkillConfig,
    "finetune": FinetuneConfig,
    "hrl": HRLConfig,
    "imitate": ImitateConfig,
    "make-experts": MakeExpertsConfig,
    "render": RenderConfig,
    "report": ReportConfig,
    "bench-env": BenchEnvConfig,
  }


# train's switches of how fast a run goes, not what it learns, under a heading of their own in --help.
_PERFORMANCE = (
  "Performance: how fast a run goes, not what it learns (the same math either way). The GPU switches "
  "act on CUDA only; --torch-threads and --no-env-graph on a CPU too (docs/benchmarks.md).",
  ("cuda_graphs", "env_graph", "tf32", "bf16", "compile_update", "compile_autotune", "cublaslt", "torch_threads"),
)


def _dispatch(config, given: set[str]) -> None:
  from diayn_warp.bundle import export
  from diayn_warp.cli_configs import BenchEnvConfig
  from diayn_warp.sim.bench import run
  from diayn_warp.train import TrainConfig, train

  if not isinstance(config, TrainConfig):  # a run sets its own, from --torch-threads
    from diayn_warp import cpu_threads
    from diayn_warp.sim import resolve_device

    cpu_threads.use_for(resolve_device(getattr(config, "device", "cpu")))  # beside Warp's single-threaded CPU kernels
  if isinstance(config, TrainConfig):
    result = train(config, given=given)  # a --resume refuses what the command line changes
    # Nothing to export before the first evaluation (a time limit shorter than one log interval);
    # in a distributed run rank 0 exports for every rank.
    finished = result.main and not result.interrupted and bool(result.last_record)
    if config.export and finished:
      print(f"skill bundle: {export(result.checkpoint, result.run_dir / 'library.skills')}", flush=True)
    if config.export and config.report and finished:
      from diayn_warp.viz.report import ReportConfig, report

      # Curves, table and trace plot; videos need a GL backend and time: `diayn-warp report RUN_DIR`.
      report(ReportConfig(str(result.run_dir), videos=False, device=config.device, progress=config.progress))
  elif isinstance(config, ExportConfig):
    print(f"wrote {export(config.source, config.out)}")
  elif isinstance(config, BenchEnvConfig):
    run(config)
  else:
    from diayn_warp.uses.best_skill import BestSkillConfig, best_skill
    from diayn_warp.uses.finetune import FinetuneConfig, finetune
    from diayn_warp.uses.hrl import HRLConfig, hrl
    from diayn_warp.uses.imitation import ImitateConfig, MakeExpertsConfig, imitate, make_experts
    from diayn_warp.viz.render import RenderConfig, render
    from diayn_warp.viz.report import ReportConfig, report

    handlers = {
      BestSkillConfig: best_skill,
      FinetuneConfig: finetune,
      HRLConfig: hrl,
      ImitateConfig: imitate,
      MakeExpertsConfig: make_experts,
      RenderConfig: render,
      ReportConfig: report,
    }
    handlers[type(config)](config)


def main(argv: list[str] | None = None) -> int:
  try:
    with interrupt.terminate_like_ctrl_c():
      return _main(argv)
  except interrupt.Terminated:  # a SIGTERM outside a training loop (compiling, exporting), or a second one in it
    print("diayn-warp: terminated", file=sys.stderr)
    return 128 + signal.SIGTERM
  except KeyboardInterrupt:  # a Ctrl-C during the imports or parsing, or a second one while a loop saves
    print("diayn-warp: interrupted", file=sys.stderr)
    return 128 + signal.SIGINT
  except BrokenPipeError:  # `diayn-warp ... | head`: the reader has all it wants
    from skill_library.cli import BROKEN_PIPE_EXIT, quiet_stdout

    quiet_stdout()
    return BROKEN_PIPE_EXIT


def _main(argv: list[str] | None) -> int:
  # Only what parsing needs is imported before the command line is parsed: --help and a usage error
  # answer without torch, warp or mujoco (docs/benchmarks.md, "Start-up"); the command imports its own.
  from diayn_warp.viz.gl import NoGLError, choose_backend

  args = sys.argv[1:] if argv is None else argv
  asks_help = any(a in ("-h", "--help") for a in args)
  gl_error = None
  if args and args[0] in ("render", "report", "train") and not asks_help:
    # mujoco fixes its GL backend when first imported, so choose it before anything imports mujoco.
    try:
      choose_backend(_last_value(args, "--gl"))
    except NoGLError as exc:
      if args[0] == "render" or "--no-videos" not in args and args[0] == "report":
        gl_error = exc  # told after the command line's own errors, which come first

  try:
    commands = _commands()
    how = dict(
      prog="diayn-warp",
      description="Unsupervised skill discovery on MuJoCo-Warp.",
      groups={commands["train"]: {"performance": _PERFORMANCE}},
    )
    config, given, preset_notes = parse(commands, args, **how), set(), []
    start = _resume_start(config)
    if start is not None:  # parsed again over the run's config: a flag not given keeps the run's value
      config = parse(commands, args, **how, default=start)
      given = config.differences(start)  # what the command line changes, which the resume may refuse
    elif (start := _preset_start(config)) is not None:  # again over the preset's settings: flags given win
      config = parse(commands, args, **how, default=start).over_preset(start)
      preset_notes = config.preset_warnings(start)
  except ParseError as exc:
    print(f"diayn-warp: error: {exc}", file=sys.stderr)
    return 2
  if gl_error is not None:
    print(f"diayn-warp: error: {gl_error}", file=sys.stderr)
    return 2

  logging.basicConfig(level=logging.INFO, format="%(message)s")
  logging.getLogger("OpenGL").setLevel(logging.WARNING)  # PyOpenGL's "No OpenGL_accelerate module" at import
  for line in preset_notes:
    logging.getLogger(__name__).warning(line)
  from diayn_warp.sim import quiet  # Warp's banner, module-load lines and no-driver notice stay off
  from diayn_warp.train.distributed import PeerFailed, Refused
  from skill_library import BundleError

  quiet.quiet_warp()
  quiet.route_mujoco_warnings()  # to the log, not into MUJOCO_LOG.TXT in the working directory
  interrupt.clear_stopped_by()
  stdout = _StdoutOutlivingItsReader(sys.stdout)
  try:
    with contextlib.redirect_stdout(stdout):
      _dispatch(config, given)
  except Refused:  # another process of a distributed run printed the bad input's line
    return 2
  except PeerFailed as exc:  # not a bad input: the failing process printed its own error
    print(f"diayn-warp: error: {exc}", file=sys.stderr)
    return 1
  except (CliError, ValueError, BundleError, NoGLError) as exc:
    print(f"diayn-warp: error: {exc}", file=sys.stderr)
    return 2
  except OSError as exc:  # a path that cannot be read or written: name it and the reason
    print(f"diayn-warp: error: {_os_error_line(exc)}", file=sys.stderr)
    return 2
  except RuntimeError as exc:
    if not _out_of_memory(exc):
      raise
    print(
      f"diayn-warp: error: out of memory ({_failed_allocation(exc)}); use fewer --worlds, a smaller --batch-size, "
      "or the command's other size flags",
      file=sys.stderr,
    )
    return 2
  # Stopped early by Ctrl-C or SIGTERM, after saving: not a success to `cmd && next`.
  signum = interrupt.stopped_by()
  if signum is None and stdout.reader_gone:
    from skill_library.cli import BROKEN_PIPE_EXIT

    return BROKEN_PIPE_EXIT
  return 0 if signum is None else 128 + signum


def _resume_start(config):
  """For `train --resume RUN`, the config its command line is read over (TrainConfig.resume_command);
  None for other commands, and where RUN's config cannot be read (train then says why)."""
  from diayn_warp.train.config import TrainConfig

  if not isinstance(config, TrainConfig) or not config.resume:
    return None
  try:
    saved, _ = TrainConfig.load(config.resume)
  except (OSError, ValueError):
    return None
  return saved.resume_command(config.resume)


def _preset_start(config):
  """For `train --preset NAME` (a new run), the config its command line is read over
  (TrainConfig.preset_start); None otherwise."""
  from diayn_warp.train.config import TrainConfig

  if not isinstance(config, TrainConfig) or config.resume:
    return None
  try:
    return config.preset_start()
  except ValueError as exc:
    raise ParseError(str(exc)) from None


def _last_value(args: list[str], name: str) -> str | None:
  """The value of the last `name VALUE` or `name=VALUE` in args (the one the parser keeps)."""
  values = values_of(args, name)
  return values[0] if values else None


def _out_of_memory(exc: RuntimeError) -> bool:
  """torch's or Warp's allocators failing (train checks its large parts first, train/memory.py; what
  is left is sizes it cannot foresee, such as the worlds' contacts)."""
  import torch

  text = str(exc)
  return isinstance(exc, torch.OutOfMemoryError) or "can't allocate memory" in text or "Failed to allocate" in text


def _failed_allocation(exc: RuntimeError) -> str:
  size = re.search(r"[Tt]ried to allocate (\d[\d.,]* ?[A-Za-z]+)", str(exc))
  if size:
    return f"an allocation of {size.group(1)} failed"
  warp_bytes = re.search(r"Failed to allocate (\d+) bytes", str(exc))  # Warp's words
  return f"an allocation of {int(warp_bytes.group(1)):,} bytes failed" if warp_bytes else "an allocation failed"


_OS_ERROR_FIXES = {
  errno.ENOENT: "check the path",
  errno.EACCES: "choose another path, or change its permissions",
  errno.EPERM: "choose another path, or change its permissions",
  errno.EROFS: "choose a path on a writable disk",
  errno.ENOSPC: "free some space, or choose a path on another disk",
  errno.EISDIR: "pass a file, not a folder",
  errno.ENAMETOOLONG: "choose a shorter name (at most 255 bytes)",
  errno.EFBIG: "raise the file size limit (ulimit -f), or choose a path on another disk",
  errno.EDQUOT: "free some space under your quota, or choose a path on another disk",
}


def _os_error_line(exc: OSError) -> str:
  if exc.filename is None or exc.strerror is None:
    return str(exc)  # our own FileNotFoundErrors carry a whole sentence
  path = exc.filename if exc.filename2 is None else exc.filename2
  if exc.errno == errno.ENOENT and os.path.isdir(path):  # /proc, /sys: a folder that takes no new files
    return f"cannot create files in {path} (its file system refuses them): choose another folder"
  fix = _OS_ERROR_FIXES.get(exc.errno)
  return f"cannot use {path}: {exc.strerror.lower()}" + (f"; {fix}" if fix else "")


if __name__ == "__main__":
  sys.exit(main())
