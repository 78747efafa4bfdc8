"""`skill-library`: inspect, verify and run skill bundles from the shell (no torch, no warp)."""

from __future__ import annotations

import argparse
import sys

import numpy as np

from skill_library.bundle import BundleError
from skill_library.library import SkillLibrary, thread_count


def _inspect(lib: SkillLibrary) -> str:
  m = lib.manifest
  env, disc = m["env"], m["discriminator"]
  lines = [
    f"bundle      {lib.source}",
    f"env         {env['name']} (gym twin {env.get('gym_id') or '-'}), control dt {env['control_dt']:.4g} s, "
    f"frame_skip {env['frame_skip']}, MJCF sha256 {env['mjcf_sha256'][:12]}",
    f"skills      K={lib.num_skills}, uniform prior",
    f"obs / act   {lib.obs_dim} / {lib.act_dim}   action bounds [{lib.action_low.min():g}, {lib.action_high.max():g}]",
    f"disc input  {disc['input']['kind']} ({disc['input']['dim']} features) scored on {disc['on'].replace('_', ' ')}",
  ]
  summary = m.get("metrics", {}).get("summary", {})
  if "eval/accuracy_normalized" in summary:
    lines.append(
      f"training    {summary.get('env_steps', 0):,} env steps; accuracy {summary['eval/accuracy']:.3f} "
      f"(normalized {summary['eval/accuracy_normalized']:.3f}), I(S;Z) >= {summary['eval/mi_bound_nats']:.3f} nats"
    )
  per_skill = m.get("metrics", {}).get("per_skill", [])
  if per_skill and per_skill[0].get("accuracy") is not None:
    lines.append("skill  accuracy  x-velocity  end x-y")
    for row in per_skill:
      end = row["end_xy"] or [float("nan")] * 2
      lines.append(f"{row['skill']:>5}  {row['accuracy']:>8.3f}  {row['x_velocity']:>10.3f}  ({end[0]:.2f}, {end[1]:.2f})")
  return "\n".join(lines)


class _OneLineErrors(argparse.ArgumentParser):
  """argparse, with its usage-and-error pair as one line naming the help to read, and no abbreviated
  options (as diayn-warp's own CLI): `--skil` is an error, not `--skill`."""

  def __init__(self, *args, **kwargs):
    super().__init__(*args, allow_abbrev=False, **kwargs)

  def error(self, message: str):
    print(f"{self.prog}: error: {message} (see {self.prog} --help)", file=sys.stderr)
    sys.exit(2)


def _threads_option(text: str) -> int:
  """--threads, checked by the library's rule while parsing, so that the error names the flag."""
  try:
    return thread_count(int(text))
  except ValueError:
    raise argparse.ArgumentTypeError(f"must be an integer >= 1, not {text!r}") from None


def main(argv: list[str] | None = None) -> int:
  parser = _OneLineErrors(prog="skill-library", description="Inspect, verify and run DIAYN skill bundles.")
  sub = parser.add_subparsers(dest="command", required=True)
  commands = {}
  p = commands["inspect"] = sub.add_parser("inspect", help="human summary: env, K, dims, per-skill metrics")
  p.add_argument("path", help="NAME.skills directory or NAME.skills.zip")
  p = commands["verify"] = sub.add_parser("verify", help="check hashes, ONNX validity and declared shapes")
  p.add_argument("path")
  p = commands["run"] = sub.add_parser("run", help="print the actions of one skill for observations from a .npy file")
  p.add_argument("path")
  p.add_argument("--skill", type=int, required=True, help="skill index in [0, K)")
  p.add_argument("--obs", required=True, help=".npy file of shape [obs_dim] or [batch, obs_dim]")
  p.add_argument("--threads", type=_threads_option, default=None,
                 help="onnxruntime threads (default $SKILL_LIBRARY_THREADS, else 1; more pay off for large batches)")
  args, extra = parser.parse_known_args(argv)
  if extra:  # reported by the command's own parser, so that the error points to its help
    commands[args.command].error(f"unrecognized arguments: {' '.join(extra)}")
  try:
    lib = SkillLibrary.load(args.path, threads=getattr(args, "threads", None))
    if args.command == "inspect":
      print(_inspect(lib))
    elif args.command == "verify":
      print(f"ok: {args.path} ({lib.num_skills} skills, every file matches its sha256, ONNX models valid)")
    else:
      try:
        obs = np.load(args.obs, allow_pickle=False)
      except (OSError, ValueError) as exc:
        raise ValueError(f"{args.obs}: cannot read as .npy ({exc})") from None
      np.savetxt(sys.stdout, np.atleast_2d(lib.act(obs, args.skill)), fmt="%.6f")
  except (BundleError, ValueError) as exc:
    print(f"skill-library: error: {exc}", file=sys.stderr)
    return 2
  return 0


if __name__ == "__main__":
  sys.exit(main())
