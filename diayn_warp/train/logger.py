"""Run logging: metrics.jsonl (one JSON object per evaluation), TensorBoard events, a summary."""

from __future__ import annotations

import contextlib
import json
import math
import os
import pathlib

from diayn_warp.atomic import write_text
from diayn_warp.sim.types import MovingRule
from diayn_warp.train.evaluate import FAR_DISTANCE


class RunLogger:
  def __init__(self, run_dir: pathlib.Path, tensorboard: bool = True):
    self.run_dir = pathlib.Path(run_dir)
    self.metrics_path = self.run_dir / "metrics.jsonl"
    self.writer = None
    if tensorboard:
      from torch.utils.tensorboard import SummaryWriter

      self.writer = SummaryWriter(str(self.run_dir / "tensorboard"))

  def log(self, record: dict) -> None:
    # Appending a line is atomic enough: a crash loses at most the line being written.
    with _naming(self.metrics_path), self.metrics_path.open("a") as f:
      f.write(json.dumps(record) + "\n")
      f.flush()
    if self.writer is not None:
      step = record["env_steps"]
      with _naming(self.run_dir / "tensorboard"):
        for key, value in record.items():
          if isinstance(value, (int, float)) and key != "env_steps" and math.isfinite(value):
            self.writer.add_scalar(key, value, step)
        self.writer.flush()

  def keep_until(self, env_steps: int) -> None:
    """For a resume from a checkpoint at `env_steps`: drop the records logged after it (the resumed
    run logs them again) and a last line cut short by a crash, which the next record would join."""
    if not self.metrics_path.exists():
      return
    text = self.metrics_path.read_text()
    lines = text.splitlines(keepends=True)
    if lines and not lines[-1].endswith("\n"):
      lines.pop()
    kept = [line for line in lines if not _logged_after(line, env_steps)]
    if "".join(kept) != text:
      write_text(self.metrics_path, "".join(kept))

  def records(self) -> list[dict]:
    if not self.metrics_path.exists():
      return []
    return [json.loads(line) for line in self.metrics_path.read_text().splitlines() if line.strip()]

  def close(self) -> None:
    if self.writer is not None:
      self.writer.close()


@contextlib.contextmanager
def _naming(path: pathlib.Path):
  """Write errors name the file or folder written: a full disk's name none."""
  try:
    yield
  except OSError as exc:
    if exc.errno is not None and exc.filename is None:
      raise OSError(exc.errno, exc.strerror or os.strerror(exc.errno), str(path)) from None
    raise


def _logged_after(line: str, env_steps: int) -> bool:
  try:
    record = json.loads(line)
  except ValueError:
    return False  # not ours to judge: `report` names the damaged line
  return isinstance(record, dict) and isinstance(record.get("env_steps"), int) and record["env_steps"] > env_steps


def movement_line(record: dict, moving: MovingRule) -> str | None:
  """What the evaluation says of movement, or None for a record logged before it measured it."""
  if "eval/moving_skills" not in record:
    return None
  k = len(record["eval/per_skill_x_velocity"])
  far, octants = record["eval/far_skills"], record["eval/far_skill_octants"]
  return (
    f"moving skills {record['eval/moving_skills']} of {k} ({moving.describe()})   "
    f"mean x-velocity {record['eval/x_velocity_min']:.2f} .. {record['eval/x_velocity_max']:.2f} m/s   "
    f"{far} ending >= {FAR_DISTANCE:g} m away, in {octants} of 8 octants"
  )


def summary(record: dict, run_dir: pathlib.Path, moving: MovingRule) -> str:
  """The one-screen end-of-run summary; `moving` is the env's rule for a moving skill."""
  k = len(record.get("eval/per_skill_accuracy", []))
  lines = [
    f"run: {run_dir}",
    # wall_s counts from the Runner's build (kernel compilation, graph capture), time_s the loop;
    # both over every invocation of the run (a resume goes on)
    f"env steps {record['env_steps']:,}  updates {record['updates']:,}  "
    f"wall {record.get('wall_s', record['time_s']):.0f} s (training loop {record['time_s']:.0f} s)",
    f"discriminator accuracy {record['eval/accuracy']:.3f} "
    f"(normalized {record['eval/accuracy_normalized']:.3f}) over {k} skills",
    f"I(S;Z) >= {record['eval/mi_bound_nats']:.3f} nats ({record['eval/mi_bound_fraction']:.0%} of log K)",
    f"effective skills {record['eval/effective_skills']:.1f}   x-y cells visited {record['eval/coverage_cells']}",
    f"alpha {record['alpha']:.4f}   env steps/s {record['perf/env_steps_per_s']:,.0f}   "
    f"updates/s {record['perf/updates_per_s']:,.1f}",
  ]
  movement = movement_line(record, moving)
  if movement:
    lines.append(movement)
  if "graphs" in record:
    lines.append("graphs: " + ", ".join(f"{k} {v}" for k, v in record["graphs"].items()))
  accs = record.get("eval/per_skill_accuracy", [])
  vels = record.get("eval/per_skill_x_velocity", [])
  ends = record.get("eval/per_skill_end_xy", [])
  distances = record.get("eval/per_skill_end_distance")
  shown = min(k, 12)
  if shown:
    lines.append("skill  accuracy  x-velocity  end x-y" + ("           end distance" if distances else ""))
    for z in range(shown):
      end = f"({ends[z][0]:.2f}, {ends[z][1]:.2f})"
      distance = f"{end:<16}  {distances[z]:>12.2f}" if distances else end  # padded: the column lines up
      lines.append(f"{z:>5}  {accs[z]:>8.3f}  {vels[z]:>10.3f}  {distance}")
    if k > shown:
      lines.append(f"  ... {k - shown} more in metrics.jsonl")
  return "\n".join(lines)
