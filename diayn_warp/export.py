"""Export trained skills as a frozen bundle: ONNX policy + discriminator, safetensors, manifest.

The format is documented in docs/skill-library.md; `skill_library` loads it without torch or warp.
"""

from __future__ import annotations

import contextlib
import datetime
import hashlib
import io
import json
import logging
import os
import pathlib
import re
import stat
import warnings
import zipfile

import numpy as np
import onnx
import torch
from safetensors.torch import save as safetensors_bytes
from torch import nn

from diayn_warp import staging
from diayn_warp.atomic import FILE_MODE, atomic_path, hidden_name, writable_folder
from diayn_warp.checks import one_line, output_file, output_folder
from diayn_warp.diayn.agent import DIAYNAgent
from diayn_warp.diayn.features import FeatureSpec
from diayn_warp.sim.registry import UnknownEnvError, get_spec
from diayn_warp.train import checkpoint as ckpt
from diayn_warp.train.config import TrainConfig
from skill_library.bundle import BUNDLE_FILES, DISCRIMINATOR_DTYPES, MAX_MANIFEST_BYTES, MODEL_FILES, POLICY_DTYPES

log = logging.getLogger(__name__)

SCHEMA = "diayn-warp.skills"
SCHEMA_VERSION = 2  # 2: twin-critic tensors stacked per layer (1: critic.q1.*, critic.q2.*)
OPSET = 18
IR_VERSION = 10  # accepted by onnxruntime >= 1.18 (1.16 and 1.17 read IR <= 9)
_ABS_PATH = re.compile(rb"(/(home|root|tmp|usr|work|opt|Users|private)/|site-packages|[A-Za-z]:\\\\)")


def obs_clip(env_info: dict) -> list[float | None]:
  """The symmetric bound the env clipped each observation entry to before the networks saw it (None: none).

  describe() records it; for checkpoints written before it did, the env's registered blocks give it, matched by
  the entry's name ("qvel[3]:thigh_joint" is in block "qvel"), and entries of no known block get None."""
  names = env_info["obs_names"]
  if "obs_clip" in env_info:
    return list(env_info["obs_clip"])
  try:
    blocks = get_spec(env_info["name"]).obs_blocks_fn(bool(env_info.get("include_xy")))
  except UnknownEnvError:
    return [None] * len(names)
  bounds = {b.name: b.clip for b in blocks}
  clip = [bounds.get(re.split(r"[\[:]", n)[0], float("inf")) for n in names]  # "qvel[3]:thigh" is in block "qvel"
  return [c if np.isfinite(c) else None for c in clip]


def _bounds(clip: list[float | None]) -> torch.Tensor | None:
  """A [dim] float32 tensor of bounds (inf where none), or None where no entry is clipped."""
  if all(c is None for c in clip):
    return None
  return torch.tensor([float("inf") if c is None else float(c) for c in clip], dtype=torch.float32)


class _Clamp(nn.Module):
  """clamp(x, -bound, bound) per column, as the env's observe kernel applies it (Max and Min in the graph)."""

  def __init__(self, bound: torch.Tensor):
    super().__init__()
    self.register_buffer("bound", bound)

  def forward(self, x: torch.Tensor) -> torch.Tensor:
    return torch.minimum(torch.maximum(x, -self.bound), self.bound)


class DiscriminatorGraph(nn.Module):
  """features -> logits, clipping observation features as the env did before the discriminator saw them."""

  def __init__(self, agent: DIAYNAgent, clip: list[float | None]):
    super().__init__()
    feat = agent.features
    bound = None if feat.kind == "xy" else _bounds([clip[i] for i in (feat.indices or range(agent.obs_dim))])
    self.clamp = _Clamp(bound) if bound is not None else nn.Identity()
    self.discriminator = agent.discriminator

  def forward(self, features: torch.Tensor) -> torch.Tensor:
    return self.discriminator(self.clamp(features))


class PolicyGraph(nn.Module):
  """(obs, skill) -> deterministic action, plus the Gaussian's pre-tanh mean and log-std.

  Observation entries the env clips (hopper's velocities, ant's contact forces) are clipped first,
  so a caller that computes the observation from MuJoCo state gets the action the trained policy
  would take.

  The first layer's one-hot columns are folded into a [K, H] table that the skill indexes
  (obs @ W_obs + table[z] equals concat(obs, one_hot(z)) @ W + b), which removes the one-hot
  ops and a third of the first layer's work from the graph.
  """

  def __init__(self, agent: DIAYNAgent, clip: list[float | None] | None = None):
    super().__init__()
    actor, obs_dim = agent.actor, agent.obs_dim
    bound = _bounds(clip or [None] * obs_dim)
    self.clamp = _Clamp(bound) if bound is not None else nn.Identity()
    first = actor.trunk[0]
    self.obs_layer = nn.Linear(obs_dim, first.out_features, bias=False)
    with torch.no_grad():
      self.obs_layer.weight.copy_(first.weight[:, :obs_dim])
    self.register_buffer("skill_table", (first.weight[:, obs_dim:].T + first.bias).detach().clone())
    self.rest = actor.trunk[1:]
    self.actor = actor  # for its heads; the trunk's first layer is replaced above
    # Symmetric unit bounds (most envs) need no rescaling: two graph nodes fewer per call.
    self.rescale = not (bool((actor.action_scale == 1).all()) and bool((actor.action_bias == 0).all()))

  def forward(self, obs: torch.Tensor, skill: torch.Tensor):
    # addmm exports as one Gemm whose C input is the skill's row (no separate Add node)
    obs = self.clamp(obs)
    first = torch.addmm(nn.functional.embedding(skill, self.skill_table), obs, self.obs_layer.weight.T)
    mean, log_std = self.actor.heads(self.rest(first))
    action = torch.tanh(mean)
    if self.rescale:
      action = action * self.actor.action_scale + self.actor.action_bias
    return action, mean, log_std


def _export_onnx(module: nn.Module, args: tuple, inputs: list[str], outputs: list[str], path: pathlib.Path, meta: dict):
  """Export to an in-memory model (the exporter's own writes would fail in its own words on a full disk), scrub
  it, and write it to `path`."""
  batch = torch.export.Dim("batch", min=1)
  # The exporter narrates its passes on stdout/stderr and through logging; keep the CLI quiet.
  quiet = [logging.getLogger(name) for name in ("onnxscript", "onnx_ir", "torch.onnx")]
  levels = [q.level for q in quiet]
  for q in quiet:
    q.setLevel(logging.ERROR)
  with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
    warnings.simplefilter("ignore")
    program = torch.onnx.export(
      module.eval(), args, None, input_names=inputs, output_names=outputs,
      dynamic_shapes={name: {0: batch} for name in inputs}, opset_version=OPSET, dynamo=True,
    )  # fmt: skip
  for q, level in zip(quiet, levels):
    q.setLevel(level)
  model = program.model_proto
  _scrub(model)
  model.ir_version = min(model.ir_version, IR_VERSION)
  for key, value in meta.items():
    model.metadata_props.add(key=key, value=json.dumps(value))
  onnx.checker.check_model(model, full_check=True)
  raw = model.SerializeToString()
  if _ABS_PATH.search(raw):
    raise RuntimeError(f"{path.name}: a local file path survived scrubbing; refusing to write it")
  path.write_bytes(raw)


def _scrub(model: onnx.ModelProto) -> None:
  """Drop exporter debug info (stack traces, source paths, node names of the python module)."""
  del model.metadata_props[:]
  model.doc_string = ""
  model.producer_name, model.producer_version = "diayn-warp", ""

  def graph(g):
    g.doc_string = ""
    del g.metadata_props[:]
    for v in (*g.input, *g.output, *g.value_info):
      v.doc_string = ""
      del v.metadata_props[:]
    for init in g.initializer:
      del init.metadata_props[:]
    for node in g.node:
      node.doc_string = ""
      del node.metadata_props[:]
      for attr in node.attribute:
        if attr.g.node:
          graph(attr.g)
        for sub in attr.graphs:
          graph(sub)

  graph(model.graph)
  for fn in model.functions:
    fn.doc_string = ""
    del fn.metadata_props[:]
    for node in fn.node:
      node.doc_string = ""
      del node.metadata_props[:]


def _sha256(path: pathlib.Path) -> str:
  return hashlib.sha256(path.read_bytes()).hexdigest()


def canonical_safetensors(tensors: dict[str, torch.Tensor], metadata: dict[str, str]) -> bytes:
  """safetensors' serialisation with the header's __metadata__ in sorted key order: the library writes
  that map in hash order, which differs from call to call, so two exports of one checkpoint differed."""
  raw = safetensors_bytes(tensors, metadata=metadata)
  size = int.from_bytes(raw[:8], "little")
  header = json.loads(raw[8 : 8 + size])
  header["__metadata__"] = dict(sorted(header["__metadata__"].items()))
  # The same entries reordered: as long as the original once padded with spaces, and the data offsets still hold.
  text = json.dumps(header, separators=(",", ":")).encode()
  if len(text) > size:
    raise RuntimeError(f"safetensors header grew from {size} to {len(text)} bytes when sorted")
  return raw[:8] + text.ljust(size) + raw[8 + size :]


@contextlib.contextmanager
def _naming(path: pathlib.Path, inside: pathlib.Path):
  """OSErrors of writing a bundle name the bundle's path: a full disk's write errors name no file, and
  the files being written lie in a staging folder the user never chose."""
  try:
    yield
  except OSError as exc:
    if exc.errno is not None and (exc.filename is None or os.fspath(exc.filename).startswith(os.fspath(inside))):
      raise OSError(exc.errno, exc.strerror or os.strerror(exc.errno), str(path)) from None
    raise


def _versions() -> dict:
  import mujoco
  import mujoco_warp
  import warp

  import diayn_warp

  return {
    "diayn_warp": diayn_warp.__version__, "mujoco": mujoco.__version__, "mujoco_warp": mujoco_warp.__version__,
    "warp": warp.__version__, "torch": torch.__version__, "onnx": onnx.__version__,
  }  # fmt: skip


def _per_skill(record: dict, k: int) -> list[dict]:
  acc = record.get("eval/per_skill_accuracy") or [None] * k
  vel = record.get("eval/per_skill_x_velocity") or [None] * k
  end = record.get("eval/per_skill_end_xy") or [None] * k
  distance = record.get("eval/per_skill_end_distance") or [None] * k
  return [{"skill": z, "accuracy": acc[z], "x_velocity": vel[z], "end_xy": end[z], "end_distance": distance[z]}
          for z in range(k)]  # fmt: skip


def write_bundle(agent: DIAYNAgent, env_info: dict, config: TrainConfig, record: dict, out: str | os.PathLike,
                 training: dict | None = None) -> pathlib.Path:  # fmt: skip
  """Write NAME.skills/ (a directory) or NAME.skills.zip atomically; returns the path."""
  out = pathlib.Path(out)
  check_bundle_out(out)
  as_zip = out.suffix == ".zip"
  agent = agent.to("cpu").eval()
  k, obs_dim, feat = agent.num_skills, agent.obs_dim, agent.features
  clip = obs_clip(env_info)
  key_facts = {
    "diayn_warp.schema_version": SCHEMA_VERSION, "diayn_warp.env": env_info["name"], "diayn_warp.num_skills": k,
    "diayn_warp.obs_dim": obs_dim, "diayn_warp.act_dim": agent.act_dim,
    "diayn_warp.action_low": env_info["action_low"], "diayn_warp.action_high": env_info["action_high"],
    "diayn_warp.discriminator": {"on": config.disc.on, **feat.to_json()}, "diayn_warp.obs_clip": clip,
  }  # fmt: skip
  with writable_folder(out.parent):
    out.parent.mkdir(parents=True, exist_ok=True)
  staging.remove_stale(out.parent, BUNDLE_FILES)  # a killed export's
  with staging.staging_folder(out.parent) as stage, _naming(out, stage):
    tmp = stage / "bundle"
    tmp.mkdir()
    _export_onnx(
      PolicyGraph(agent, clip), (torch.zeros(2, obs_dim), torch.zeros(2, dtype=torch.int64)), ["obs", "skill"],
      ["action", "mean", "log_std"], tmp / "policy.onnx", key_facts,
    )  # fmt: skip
    _export_onnx(DiscriminatorGraph(agent, clip), (torch.zeros(2, feat.dim),), ["features"], ["logits"], tmp / "discriminator.onnx", key_facts)
    tensors = agent.prefixed_tensors(("actor", "critic", "critic_target", "discriminator"))
    tensors["log_alpha"] = agent.log_alpha.detach().reshape(1).contiguous()
    (tmp / "weights.safetensors").write_bytes(canonical_safetensors(tensors, {"format": "pt", "schema": SCHEMA}))
    manifest = {
      "schema": SCHEMA,
      "schema_version": SCHEMA_VERSION,
      "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
      "env": {k2: env_info[k2] for k2 in ("name", "gym_id", "mjcf_sha256", "frame_skip", "timestep", "control_dt",
                                          "max_episode_steps", "include_xy")},  # fmt: skip
      "observation": {"dim": obs_dim, "names": env_info["obs_names"], "indices": list(range(obs_dim)), "clip": clip},
      "action": {"dim": agent.act_dim, "names": env_info["action_names"], "low": env_info["action_low"],
                 "high": env_info["action_high"]},  # fmt: skip
      "skills": {"count": k, "prior": [1.0 / k] * k},
      "discriminator": {"on": config.disc.on, "input": feat.to_json(), "dtypes": DISCRIMINATOR_DTYPES},
      "policy": {"inputs": {"obs": ["batch", obs_dim], "skill": ["batch"]},
                 "outputs": {"action": ["batch", agent.act_dim], "mean": ["batch", agent.act_dim],
                             "log_std": ["batch", agent.act_dim]},
                 "dtypes": POLICY_DTYPES,
                 "sampling": "action = low + (high - low) * (tanh(mean + exp(log_std) * eps) + 1) / 2, eps ~ N(0, I)"},
      "training": {"config": config.to_json(), **(training or {})},
      "metrics": {
        "summary": {key: v for key, v in record.items() if isinstance(v, (int, float))},
        "per_skill": _per_skill(record, k),
      },
      "versions": _versions(),
      "files": {name: _sha256(tmp / name) for name in MODEL_FILES},
    }  # fmt: skip
    (tmp / "manifest.json").write_text(json.dumps(manifest, indent=2))
    for f in tmp.iterdir():  # safetensors writes 0600; a bundle is meant to be shared
      os.chmod(f, FILE_MODE)
    if as_zip:
      problem = _not_a_bundle_we_wrote(out) if out.exists() or out.is_symlink() else None
      if problem:  # checked again: it may have changed while the bundle was made
        raise ValueError(f"--out {out}: {problem}; remove it or choose another path")
      with atomic_path(out) as zip_tmp:
        with zipfile.ZipFile(zip_tmp, "w", compression=zipfile.ZIP_DEFLATED) as zf:
          for name in sorted(os.listdir(tmp)):
            zf.write(tmp / name, arcname=name)
    else:
      _replace_dir(tmp, out)
  return out


def check_bundle_out(out: pathlib.Path, source: pathlib.Path | None = None) -> None:
  """Refuse a bundle path that would overwrite something other than a bundle: an export replaces
  what is at `out`, so that must be nothing, or a bundle of the same form."""
  if not out.name.endswith((".skills", ".skills.zip")) or out.name in (".skills", ".skills.zip"):
    raise ValueError(f"--out {out}: a bundle path ends in .skills (a directory) or .skills.zip (one file)")
  if out.name.endswith(".zip"):
    output_file("out", out)
  else:
    output_folder("out", out)
  if source is not None:
    src, dst = source.resolve(), out.resolve()
    if dst == src or dst in src.parents:
      raise ValueError(f"--out {out}: would replace the source {source}; choose a path that does not hold it")
  if not out.exists() and not out.is_symlink():
    return
  problem = _not_a_bundle_we_wrote(out)
  if problem:
    raise ValueError(f"--out {out}: {problem}; remove it or choose another path")


def _listed(names: list[str]) -> str:
  shown = ", ".join(names[:3])
  return shown + (f" and {len(names) - 3} more" if len(names) > 3 else "")


def _not_a_bundle_we_wrote(out: pathlib.Path) -> str | None:
  """Why what is at `out` is not exactly a bundle an export wrote (its files, and nothing else), which is all an
  export may replace; None when it is one. A user's folder with a manifest.json beside their own files was
  replaced, and their files deleted."""
  if out.is_symlink():
    return "is a symbolic link; pass the bundle's own path"
  zipped = out.name.endswith(".zip")
  if zipped:
    if not out.is_file() or not zipfile.is_zipfile(out):
      return "exists and is not a .skills.zip bundle"
    try:
      with zipfile.ZipFile(out) as zf:
        names = zf.namelist()
        manifest = zf.read("manifest.json") if "manifest.json" in names else None
    except (zipfile.BadZipFile, OSError, RuntimeError, EOFError, NotImplementedError) as exc:
      return f"exists and is not a readable .skills.zip bundle ({one_line(exc, 120)})"
  elif not out.is_dir() or not (out / "manifest.json").is_file():
    return "exists and is not a .skills bundle directory"
  else:
    names = os.listdir(out)
  extra = sorted(set(names) - set(BUNDLE_FILES))
  if extra:
    where = "members" if zipped else "files"
    return (f"holds {_listed(extra)} besides a bundle's {where} ({', '.join(BUNDLE_FILES)}), and an export replaces it "
            "whole")  # fmt: skip
  if not zipped:
    odd = sorted(name for name in names if not stat.S_ISREG(os.lstat(out / name).st_mode))
    if odd:  # a folder or link named like a bundle file
      return f"its {odd[0]} is not a regular file, as a bundle's files are"
    size = (out / "manifest.json").stat().st_size
    manifest = (out / "manifest.json").read_bytes() if size <= MAX_MANIFEST_BYTES else None
  try:
    schema = json.loads(manifest).get("schema") if manifest is not None else None
  except (ValueError, AttributeError):
    schema = None
  if schema != SCHEMA:
    return f"has a manifest.json that is not a {SCHEMA} bundle's"
  return None


def _remove_bundle(folder: pathlib.Path) -> None:
  """Delete a bundle folder's own files, then the folder: never anything else (rmtree would take all)."""
  for name in BUNDLE_FILES:
    (folder / name).unlink(missing_ok=True)
  try:
    folder.rmdir()
  except OSError:
    log.warning("left %s in place: it holds files no bundle does", folder)


def _replace_dir(src: pathlib.Path, dst: pathlib.Path) -> None:
  """Move a finished directory into place; an existing bundle is swapped out, then removed. A
  directory can't be renamed over another in one step: if the second rename fails or a signal
  lands between the two, the old bundle goes back to its path."""
  if dst.exists() or dst.is_symlink():
    problem = _not_a_bundle_we_wrote(dst)  # checked again: it may have changed while the bundle was made
    if problem:
      raise ValueError(f"--out {dst}: {problem}; remove it or choose another path")
  old = dst.with_name(hidden_name(dst, f".old-{os.getpid()}")) if dst.exists() else None
  try:
    if old is not None:
      os.replace(dst, old)
    os.replace(src, dst)
  except BaseException:
    if old is not None and old.exists() and not dst.exists():
      os.replace(old, dst)
    raise
  if old is not None:
    _remove_bundle(old)


def export(source: str | os.PathLike, out: str | os.PathLike) -> pathlib.Path:
  """Export from a run directory (its latest checkpoint), a checkpoint file, or a bundle (written
  again by this version: an older bundle gains what newer ones state, such as the observation clip)."""
  source = pathlib.Path(source)
  if not source.exists():
    raise FileNotFoundError(f"{source} does not exist; pass a run directory, a checkpoint .pt file or a bundle")
  check_bundle_out(pathlib.Path(out), source)
  if source.name.endswith(".skills.zip") or (source / "manifest.json").is_file():  # a run may be named NAME.skills
    return _export_bundle(source, pathlib.Path(out))
  path = ckpt.latest(source, "export") if source.is_dir() else source
  state = ckpt.load(path, "cpu")
  config = TrainConfig.from_json(state["config"], source=f"the config in {path}")
  env_info = json.loads(state["env_info"])
  record = json.loads(state.get("last_eval", "{}"))
  agent = agent_from_state(state, config, env_info)
  return write_bundle(agent, env_info, config, record, out, {"env_steps": state["env_steps"], "updates": state["updates"]})


def agent_from_state(state: dict, config: TrainConfig, env_info: dict) -> DIAYNAgent:
  features = FeatureSpec.resolve(config.disc, env_info["obs_names"])
  agent = DIAYNAgent(len(env_info["obs_names"]), len(env_info["action_low"]), config.skills, features,
                     np.array(env_info["action_low"]), np.array(env_info["action_high"]), config.sac, config.disc,
                     "cpu")  # fmt: skip
  try:
    agent.load_state_dict(state["agent"])
  except RuntimeError as exc:  # networks that do not match the checkpoint's own config: a damaged or edited file
    raise ValueError(f"the checkpoint's networks do not match its config ({one_line(exc)}); export from an unedited "
                     "checkpoint") from None  # fmt: skip
  return agent


def _export_bundle(source: pathlib.Path, out: pathlib.Path) -> pathlib.Path:
  """Rebuild the agent from a bundle's weights and manifest, and write it as this version would."""
  from skill_library import SkillLibrary

  from diayn_warp.uses.frozen import load_agent_weights, training_config

  lib = SkillLibrary.load(source)
  m = lib.manifest
  if "names" not in m["observation"]:
    raise ValueError(f"{source}: its manifest has no observation.names, which a new export needs; export from its run directory")
  config = training_config(lib)
  env_info = {**m["env"], "obs_names": m["observation"]["names"], "action_names": m["action"]["names"],
              "action_low": m["action"]["low"], "action_high": m["action"]["high"]}  # fmt: skip
  if "clip" in m["observation"]:
    env_info["obs_clip"] = m["observation"]["clip"]
  features = FeatureSpec.resolve(config.disc, env_info["obs_names"])
  agent = DIAYNAgent(lib.obs_dim, lib.act_dim, lib.num_skills, features, lib.action_low, lib.action_high, config.sac,
                     config.disc, "cpu")  # fmt: skip
  load_agent_weights(agent, lib, ("actor", "critic", "critic_target", "discriminator"))
  metrics = m.get("metrics", {})
  record = dict(metrics.get("summary", {}))
  rows = metrics.get("per_skill", [])
  for key, column in (("accuracy", "eval/per_skill_accuracy"), ("x_velocity", "eval/per_skill_x_velocity"),
                      ("end_xy", "eval/per_skill_end_xy"), ("end_distance", "eval/per_skill_end_distance")):  # fmt: skip
    if len(rows) == lib.num_skills and all(isinstance(r, dict) and r.get(key) is not None for r in rows):
      record[column] = [r[key] for r in rows]
  training = {k: v for k, v in m["training"].items() if k != "config"}
  return write_bundle(agent, env_info, config, record, out, training)
