"""`skill-library`: inspect, verify and run skill bundles from the shell (no torch, no warp)."""

from __future__ import annotations

import argparse
import difflib
import math
import os
import stat
import sys

import numpy as np

from skill_library.bundle import BundleError, file_kind, first_line
from skill_library.library import SkillLibrary, real_array, thread_count_problem

NPY_MAGIC = b"\x93NUMPY"
BROKEN_PIPE_EXIT = 141  # 128 + SIGPIPE, what a shell reports for a writer whose reader went away


def quiet_stdout() -> None:
  """After a BrokenPipeError: point stdout at /dev/null, so Python's flush at exit raises no second one."""
  devnull = os.open(os.devnull, os.O_WRONLY)
  os.dup2(devnull, sys.stdout.fileno())
  os.close(devnull)


def _num(value, spec: str) -> str:
  """A metric formatted by spec, or '-' where it is not a number of that kind (metrics are informative only)."""
  if isinstance(value, bool) or not isinstance(value, (int, float)):
    return "-"
  try:
    return format(value, spec)
  except (ValueError, OverflowError):  # a float for an integer spec; an int too large for a float
    return "-"


def _xy(value) -> str:
  return f"({_num(value[0], '.2f')}, {_num(value[1], '.2f')})" if isinstance(value, list) and len(value) == 2 else "-"


def _metrics_lines(metrics: dict) -> list[str]:
  summary, lines = metrics.get("summary", {}), []
  if "eval/accuracy_normalized" in summary:
    lines.append(
      f"training    {_num(summary.get('env_steps'), ',')} env steps; "
      f"accuracy {_num(summary.get('eval/accuracy'), '.3f')} "
      f"(normalized {_num(summary['eval/accuracy_normalized'], '.3f')}), "
      f"I(S;Z) >= {_num(summary.get('eval/mi_bound_nats'), '.3f')} nats"
    )
  per_skill = metrics.get("per_skill", [])
  if per_skill and per_skill[0].get("accuracy") is not None:
    lines.append("skill  accuracy  x-velocity  end x-y")
    for row in per_skill:
      lines.append(
        f"{_num(row.get('skill'), 'd'):>5}  {_num(row.get('accuracy'), '.3f'):>8}  "
        f"{_num(row.get('x_velocity'), '.3f'):>10}  {_xy(row.get('end_xy'))}"
      )
  return lines


def _prior(prior: list[float]) -> str:
  """The manifest's p(z) (read_manifest checked it): export writes 1/K each."""
  if max(prior) - min(prior) <= 1e-9 * max(prior):
    return "uniform prior"
  return f"prior p(z) from {min(prior):.3g} to {max(prior):.3g}"


def _inspect(lib: SkillLibrary) -> str:
  m = lib.manifest
  env, disc = m["env"], m["discriminator"]
  lines = [
    f"bundle      {lib.source}",
    f"env         {env['name']} (gym twin {env.get('gym_id') or '-'}), control dt {env['control_dt']:.4g} s, "
    f"frame_skip {env['frame_skip']}, MJCF sha256 {env['mjcf_sha256'][:12]}",
    f"skills      K={lib.num_skills}, {_prior(m['skills']['prior'])}",
    f"obs / act   {lib.obs_dim} / {lib.act_dim}   action bounds [{lib.action_low.min():g}, {lib.action_high.max():g}]",
    f"disc input  {disc['input']['kind']} ({disc['input']['dim']} features) scored on {disc['on'].replace('_', ' ')}",
  ]
  return "\n".join(lines + _metrics_lines(m.get("metrics", {})))


def _read_obs(path: str) -> np.ndarray:
  """--obs: a .npy file of numbers, its header checked against the file before numpy allocates what it declares."""
  try:
    st = os.stat(path)
    if not stat.S_ISREG(st.st_mode):  # a FIFO would block the read, /dev/zero be read as zeros
      raise ValueError(f"{path}: is {file_kind(st.st_mode)}; pass a .npy file (save one with numpy.save)")
    with open(path, "rb") as f:
      if f.read(len(NPY_MAGIC)) != NPY_MAGIC:
        raise ValueError(f"{path}: not a .npy array file (save one with numpy.save)")
      f.seek(0)
      version = np.lib.format.read_magic(f)
      # Versions 2.0 and 3.0 share the 4-byte header length (3.0 allows UTF-8 in field names).
      read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
      shape, _, dtype = read_header(f)
      data_bytes = st.st_size - f.tell()
  except ValueError as exc:
    if str(exc).startswith(f"{path}: "):
      raise
    raise ValueError(f"{path}: cannot read as .npy ({first_line(exc)})") from None
  except (OSError, EOFError) as exc:
    raise ValueError(f"{path}: cannot read as .npy ({first_line(exc)})") from None
  if dtype.hasobject:
    raise ValueError(f"{path}: cannot read as .npy (Object arrays cannot be loaded when allow_pickle=False)")
  if dtype.kind not in "biuf":
    raise ValueError(f"{path}: obs must be numbers (got dtype {dtype}); save a float array with numpy.save")
  declared = math.prod(shape) * dtype.itemsize
  if declared > data_bytes:  # numpy would allocate the declared array (16 TiB for shape (2**40, 4)), then fail
    raise ValueError(
      f"{path}: its header declares shape {shape} of {dtype} ({declared:,} bytes), but the file holds "
      f"{data_bytes:,} bytes of data; save it again with numpy.save"
    )
  try:
    obs = np.load(path, allow_pickle=False)
  except (OSError, ValueError, EOFError) as exc:
    raise ValueError(f"{path}: cannot read as .npy ({first_line(exc)})") from None
  try:
    return real_array(obs, "obs", "the policy")
  except ValueError as exc:  # a policy maps NaN to NaN actions: say where it came from instead
    raise ValueError(f"{path}: {exc}") from None


class _OneLineErrors(argparse.ArgumentParser):
  """argparse, with its usage-and-error pair as one line naming the help to read, and no abbreviated
  options (as diayn-warp's own CLI): `--skil` is an error, not `--skill`."""

  def __init__(self, *args, **kwargs):
    self.known_options: list[str] = []  # filled by add_argument, --help included: for "did you mean"
    super().__init__(*args, allow_abbrev=False, **kwargs)

  def add_argument(self, *args, **kwargs):
    action = super().add_argument(*args, **kwargs)
    self.known_options.extend(action.option_strings)
    return action

  def error(self, message: str):
    print(f"{self.prog}: error: {message} (see {self.prog} --help)", file=sys.stderr)
    sys.exit(2)

  def unrecognized(self, extra: list[str]):
    """Report the unknown options (else every stray argument), each with the known option closest to it, if any."""
    named = []
    # names compared without their dashes, which every option shares (--bogus is not close to --obs)
    names = {option.lstrip("-"): option for option in self.known_options}
    for token in [t for t in extra if t.startswith("-")] or extra:
      close = difflib.get_close_matches(token.split("=", 1)[0].lstrip("-"), list(names), n=1, cutoff=0.7)
      named.append(f"{token} (did you mean {names[close[0]]}?)" if close else token)
    self.error(f"unrecognized arguments: {' '.join(named)}")


def _threads_option(text: str) -> int:
  """--threads, checked by the library's rule while parsing, so that the error names the flag."""
  try:
    count = int(text)
  except ValueError:
    count = None
  problem = thread_count_problem(count)
  if problem:
    raise argparse.ArgumentTypeError(f"{problem}, not {text!r}")
  return count


def _parser(strict: bool = True) -> tuple[_OneLineErrors, dict[str, _OneLineErrors]]:
  """The parser and its commands' parsers; with strict=False nothing is required, to find unknown options first."""
  parser = _OneLineErrors(prog="skill-library", description="Inspect, verify and run DIAYN skill bundles.")
  sub = parser.add_subparsers(dest="command", required=strict)
  path = {"nargs": None if strict else "?", "help": "NAME.skills directory or NAME.skills.zip"}
  commands = {}
  for name, summary in (
    ("inspect", "human summary: env, K, dims, per-skill metrics"),
    ("verify", "check hashes, ONNX validity, shapes, and the models against weights.safetensors"),
    ("run", "print the actions of one skill for observations from a .npy file"),
  ):
    commands[name] = sub.add_parser(name, help=summary, description=summary[0].upper() + summary[1:] + ".")
  for p in commands.values():
    p.add_argument("path", **path)
  p = commands["run"]
  p.add_argument("--skill", type=int, required=strict, help="skill index in [0, K)")
  p.add_argument("--obs", required=strict, help=".npy file of shape [obs_dim] or [batch, obs_dim]")
  p.add_argument(
    "--threads",
    type=_threads_option,
    default=None,
    help="onnxruntime threads (default $SKILL_LIBRARY_THREADS, else 1; more pay off for large batches)",
  )
  return parser, commands


def _parse(argv: list[str] | None) -> argparse.Namespace:
  """argparse reports a missing required argument before an unknown one, so that `--skil 1` would read as
  "--skill is required": look for unknown arguments with nothing required first."""
  argv = sys.argv[1:] if argv is None else list(argv)
  loose, commands = _parser(strict=False)
  args, extra = loose.parse_known_args([a for a in argv if a not in ("-h", "--help")])  # the strict parser's help
  if extra:  # reported by the command's own parser, so that the error points to its help
    commands.get(args.command, loose).unrecognized(extra)
  return _parser()[0].parse_args(argv)


def main(argv: list[str] | None = None) -> int:
  try:
    return _main(argv)
  except KeyboardInterrupt:
    print("skill-library: interrupted", file=sys.stderr)
    return 130
  except BrokenPipeError:  # `skill-library run ... | head`: the reader has all it wants
    quiet_stdout()
    return BROKEN_PIPE_EXIT


def _main(argv: list[str] | None) -> int:
  args = _parse(argv)
  try:
    lib = SkillLibrary.load(args.path, threads=getattr(args, "threads", None))
    if args.command == "inspect":
      print(_inspect(lib))
    elif args.command == "verify":
      print(
        f"ok: {args.path} ({lib.num_skills} skills, every file matches its sha256, ONNX models valid and the same "
        "networks as weights.safetensors)"
      )
    else:
      np.savetxt(sys.stdout, np.atleast_2d(lib.act(_read_obs(args.obs), args.skill)), fmt="%.6f")
  except (BundleError, ValueError) as exc:
    print(f"skill-library: error: {exc}", file=sys.stderr)
    return 2
  except MemoryError:  # every size a bundle or --obs declares is checked first: this is the machine's own limit
    print("skill-library: error: out of memory; pass fewer observations, or free some memory", file=sys.stderr)
    return 2
  return 0


if __name__ == "__main__":
  sys.exit(main())
