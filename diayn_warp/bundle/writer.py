"""Writing skill bundles: the manifest, the weights, the models, and the bundle's atomic swap into place.

The format is documented in docs/skill-library.md; its facts are in skill_library/schema.py, which
`skill_library` reads too (it loads bundles without torch or warp).
"""

from __future__ import annotations

import contextlib
import datetime
import hashlib
import json
import logging
import os
import pathlib
import re
import stat
import zipfile

import numpy as np
import onnx
import torch
from safetensors.torch import save as safetensors_bytes

from diayn_warp import staging
from diayn_warp.atomic import FILE_MODE, atomic_path, hidden_name, writable_folder
from diayn_warp.bundle.graphs import DiscriminatorGraph, PolicyGraph, export_onnx
from diayn_warp.bundle.load import agent_from_state, load_agent_weights, training_config
from diayn_warp.checks import one_line, output_file, output_folder
from diayn_warp.diayn.agent import DIAYNAgent
from diayn_warp.diayn.features import FeatureSpec
from diayn_warp.sim.registry import UnknownEnvError, get_spec
from diayn_warp.train import checkpoint as ckpt
from diayn_warp.train.config import TrainConfig
from skill_library.bundle import MAX_MANIFEST_BYTES
from skill_library.schema import (
  BUNDLE_FILES,
  DISCRIMINATOR,
  DISCRIMINATOR_DTYPES,
  DISCRIMINATOR_INPUTS,
  DISCRIMINATOR_OUTPUTS,
  MANIFEST,
  MODEL_FILES,
  POLICY,
  POLICY_DTYPES,
  POLICY_INPUTS,
  POLICY_OUTPUTS,
  SCHEMA,
  SCHEMA_VERSION,
  WEIGHTS,
)

log = logging.getLogger(__name__)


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
    "diayn_warp": diayn_warp.__version__,
    "mujoco": mujoco.__version__,
    "mujoco_warp": mujoco_warp.__version__,
    "warp": warp.__version__,
    "torch": torch.__version__,
    "onnx": onnx.__version__,
  }


def _per_skill(record: dict, k: int) -> list[dict]:
  acc = record.get("eval/per_skill_accuracy") or [None] * k
  vel = record.get("eval/per_skill_x_velocity") or [None] * k
  end = record.get("eval/per_skill_end_xy") or [None] * k
  distance = record.get("eval/per_skill_end_distance") or [None] * k
  return [
    {"skill": z, "accuracy": acc[z], "x_velocity": vel[z], "end_xy": end[z], "end_distance": distance[z]}
    for z in range(k)
  ]


def write_bundle(
  agent: DIAYNAgent,
  env_info: dict,
  config: TrainConfig,
  record: dict,
  out: str | os.PathLike,
  training: dict | None = None,
) -> pathlib.Path:
  """Write NAME.skills/ (a directory) or NAME.skills.zip atomically; returns the path."""
  out = pathlib.Path(out)
  check_bundle_out(out)
  as_zip = out.suffix == ".zip"
  agent = agent.to("cpu").eval()
  k, obs_dim, feat = agent.num_skills, agent.obs_dim, agent.features
  clip = obs_clip(env_info)
  key_facts = {
    "diayn_warp.schema_version": SCHEMA_VERSION,
    "diayn_warp.env": env_info["name"],
    "diayn_warp.num_skills": k,
    "diayn_warp.obs_dim": obs_dim,
    "diayn_warp.act_dim": agent.act_dim,
    "diayn_warp.action_low": env_info["action_low"],
    "diayn_warp.action_high": env_info["action_high"],
    "diayn_warp.discriminator": {"on": config.disc.on, **feat.to_json()},
    "diayn_warp.obs_clip": clip,
  }
  with writable_folder(out.parent):
    out.parent.mkdir(parents=True, exist_ok=True)
  staging.remove_stale(out.parent, BUNDLE_FILES)  # a killed export's
  with staging.staging_folder(out.parent) as stage, _naming(out, stage):
    tmp = stage / "bundle"
    tmp.mkdir()
    export_onnx(
      PolicyGraph(agent, clip),
      (torch.zeros(2, obs_dim), torch.zeros(2, dtype=torch.int64)),
      list(POLICY_INPUTS),
      list(POLICY_OUTPUTS),
      tmp / POLICY,
      key_facts,
    )
    export_onnx(
      DiscriminatorGraph(agent, clip),
      (torch.zeros(2, feat.dim),),
      list(DISCRIMINATOR_INPUTS),
      list(DISCRIMINATOR_OUTPUTS),
      tmp / DISCRIMINATOR,
      key_facts,
    )
    tensors = agent.prefixed_tensors(("actor", "critic", "critic_target", "discriminator"))
    tensors["log_alpha"] = agent.log_alpha.detach().reshape(1).contiguous()
    (tmp / WEIGHTS).write_bytes(canonical_safetensors(tensors, {"format": "pt", "schema": SCHEMA}))
    manifest = {
      "schema": SCHEMA,
      "schema_version": SCHEMA_VERSION,
      "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
      "env": {
        k2: env_info[k2]
        for k2 in (
          "name",
          "gym_id",
          "mjcf_sha256",
          "frame_skip",
          "timestep",
          "control_dt",
          "max_episode_steps",
          "include_xy",
        )
      },
      "observation": {"dim": obs_dim, "names": env_info["obs_names"], "indices": list(range(obs_dim)), "clip": clip},
      "action": {
        "dim": agent.act_dim,
        "names": env_info["action_names"],
        "low": env_info["action_low"],
        "high": env_info["action_high"],
      },
      "skills": {"count": k, "prior": [1.0 / k] * k},
      "discriminator": {"on": config.disc.on, "input": feat.to_json(), "dtypes": DISCRIMINATOR_DTYPES},
      "policy": {
        "inputs": {"obs": ["batch", obs_dim], "skill": ["batch"]},
        "outputs": {
          "action": ["batch", agent.act_dim],
          "mean": ["batch", agent.act_dim],
          "log_std": ["batch", agent.act_dim],
        },
        "dtypes": POLICY_DTYPES,
        "sampling": "action = low + (high - low) * (tanh(mean + exp(log_std) * eps) + 1) / 2, eps ~ N(0, I)",
      },
      "training": {"config": config.to_json(), **(training or {})},
      "metrics": {
        "summary": {key: v for key, v in record.items() if isinstance(v, (int, float))},
        "per_skill": _per_skill(record, k),
      },
      "versions": _versions(),
      "files": {name: _sha256(tmp / name) for name in MODEL_FILES},
    }
    (tmp / MANIFEST).write_text(json.dumps(manifest, indent=2))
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
    return (
      f"holds {_listed(extra)} besides a bundle's {where} ({', '.join(BUNDLE_FILES)}), and an export replaces it whole"
    )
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
  return write_bundle(
    agent, env_info, config, record, out, {"env_steps": state["env_steps"], "updates": state["updates"]}
  )


def _export_bundle(source: pathlib.Path, out: pathlib.Path) -> pathlib.Path:
  """Rebuild the agent from a bundle's weights and manifest, and write it as this version would."""
  from skill_library import SkillLibrary

  lib = SkillLibrary.load(source)
  m = lib.manifest
  if "names" not in m["observation"]:
    raise ValueError(
      f"{source}: its manifest has no observation.names, which a new export needs; export from its run directory"
    )
  config = training_config(lib)
  env_info = {
    **m["env"],
    "obs_names": m["observation"]["names"],
    "action_names": m["action"]["names"],
    "action_low": m["action"]["low"],
    "action_high": m["action"]["high"],
  }
  if "clip" in m["observation"]:
    env_info["obs_clip"] = m["observation"]["clip"]
  features = FeatureSpec.resolve(config.disc, env_info["obs_names"])
  agent = DIAYNAgent(
    lib.obs_dim, lib.act_dim, lib.num_skills, features, lib.action_low, lib.action_high, config.sac, config.disc, "cpu"
  )
  load_agent_weights(agent, lib, ("actor", "critic", "critic_target", "discriminator"))
  metrics = m.get("metrics", {})
  record = dict(metrics.get("summary", {}))
  rows = metrics.get("per_skill", [])
  for key, column in (
    ("accuracy", "eval/per_skill_accuracy"),
    ("x_velocity", "eval/per_skill_x_velocity"),
    ("end_xy", "eval/per_skill_end_xy"),
    ("end_distance", "eval/per_skill_end_distance"),
  ):
    if len(rows) == lib.num_skills and all(isinstance(r, dict) and r.get(key) is not None for r in rows):
      record[column] = [r[key] for r in rows]
  training = {k: v for k, v in m["training"].items() if k != "config"}
  return write_bundle(agent, env_info, config, record, out, training)
