"""Reading and validating skill bundles (numpy, onnx and onnxruntime only; never torch or warp)."""

from __future__ import annotations

import hashlib
import json
import os
import pathlib
import stat
import tempfile
import zipfile
import zlib

SCHEMA = "diayn-warp.skills"
SUPPORTED_SCHEMA_VERSIONS = (1, 2)  # they differ only in weights.safetensors, which this package never reads
MODEL_FILES = ("policy.onnx", "discriminator.onnx", "weights.safetensors")
MAX_ZIP_MEMBERS = 16
MAX_MEMBER_BYTES = 512 * 1024 * 1024
MAX_TOTAL_BYTES = 1024 * 1024 * 1024


class BundleError(ValueError):
  """A bundle that cannot be used; the message names the file and the problem."""


def extract_zip(path: pathlib.Path, into: pathlib.Path) -> pathlib.Path:
  """Extract a .skills.zip safely: flat names only, no links, bounded count and size."""
  try:
    zf = zipfile.ZipFile(path)
  except (zipfile.BadZipFile, OSError) as exc:
    raise BundleError(f"{path.name}: not a readable zip file ({exc})") from None
  with zf:
    members = zf.infolist()
    if len(members) > MAX_ZIP_MEMBERS:
      raise BundleError(f"{path.name}: {len(members)} members, more than the {MAX_ZIP_MEMBERS} a bundle may hold")
    total = 0
    for m in members:
      name = m.filename
      if name.startswith(("/", "\\")) or (len(name) > 1 and name[1] == ":"):
        raise BundleError(f"{path.name}: member {name!r} has an absolute path")
      if ".." in pathlib.PurePosixPath(name.replace("\\", "/")).parts:
        raise BundleError(f"{path.name}: member {name!r} climbs out of the bundle with '..'")
      if "/" in name.rstrip("/") or "\\" in name:
        raise BundleError(f"{path.name}: member {name!r} is in a subfolder; bundles are flat")
      mode = m.external_attr >> 16
      if stat.S_ISLNK(mode):
        raise BundleError(f"{path.name}: member {name!r} is a symbolic link")
      if m.is_dir():
        raise BundleError(f"{path.name}: member {name!r} is a directory; bundles are flat")
      if m.file_size > MAX_MEMBER_BYTES:
        raise BundleError(f"{path.name}: member {name!r} is {m.file_size} bytes, over the {MAX_MEMBER_BYTES} limit")
      total += m.file_size
      if total > MAX_TOTAL_BYTES:
        raise BundleError(f"{path.name}: members add up to over {MAX_TOTAL_BYTES} bytes")
    into.mkdir(parents=True, exist_ok=True)
    for m in members:
      try:
        with zf.open(m) as src, open(into / m.filename, "wb") as dst:
          # Copy with a hard cap: a lying header cannot make us write more than it declared.
          remaining = m.file_size
          while chunk := src.read(min(1 << 20, remaining + 1)):
            remaining -= len(chunk)
            if remaining < 0:
              raise BundleError(f"{path.name}: member {m.filename!r} is larger than its header says")
            dst.write(chunk)
      except (zipfile.BadZipFile, zlib.error, EOFError, NotImplementedError) as exc:  # a damaged or unusual member
        raise BundleError(f"{path.name}: member {m.filename!r} cannot be extracted ({exc}); export the bundle again") from None
  return into


def open_bundle(path: str | os.PathLike) -> tuple[pathlib.Path, tempfile.TemporaryDirectory | None]:
  """The bundle's directory (a zip is extracted into a temporary one, returned for cleanup)."""
  path = pathlib.Path(path)
  if not path.exists():
    raise BundleError(f"{path}: no such bundle (expected NAME.skills/ or NAME.skills.zip)")
  if path.is_dir():
    return path, None
  tmp = tempfile.TemporaryDirectory(prefix="skills-")
  try:
    return extract_zip(path, pathlib.Path(tmp.name)), tmp
  except BaseException:
    tmp.cleanup()
    raise


# The manifest's fields a reader relies on, by section (a dotted field lies in a nested section).
REQUIRED_FIELDS = {"env": ("name",), "observation": ("dim",), "action": ("dim", "low", "high"), "skills": ("count", "prior"),
                   "discriminator": ("input.dim",), "files": ()}  # fmt: skip


def read_manifest(folder: pathlib.Path, source: str | os.PathLike | None = None) -> dict:
  """The checked manifest of an opened bundle; `source`, the path the user gave, names it in errors."""
  path = folder / "manifest.json"
  if not path.is_file():
    raise BundleError(f"manifest.json: missing from {source or folder}; is it a bundle written by diayn-warp export?")
  try:
    manifest = json.loads(path.read_text())
  except (json.JSONDecodeError, UnicodeDecodeError) as exc:
    raise BundleError(f"manifest.json: not valid JSON ({exc})") from None
  if manifest.get("schema") != SCHEMA:
    raise BundleError(f"manifest.json: schema is {manifest.get('schema')!r}, expected {SCHEMA!r}")
  version = manifest.get("schema_version")
  if version not in SUPPORTED_SCHEMA_VERSIONS:
    raise BundleError(
      f"manifest.json: schema_version {version!r} is not supported (this skill_library reads {SUPPORTED_SCHEMA_VERSIONS})"
    )
  for section, fields in REQUIRED_FIELDS.items():
    if not isinstance(manifest.get(section), dict):
      raise BundleError(f"manifest.json: missing the {section!r} section")
    for field in fields:
      value = manifest[section]
      for part in field.split("."):
        if not isinstance(value, dict) or part not in value:
          raise BundleError(f"manifest.json: missing {section}.{field}")
        value = value[part]
  return manifest


def check_files(folder: pathlib.Path, manifest: dict) -> None:
  """Every model file present and matching its sha256 in the manifest."""
  declared = manifest["files"]
  for name in MODEL_FILES:
    if name not in declared:
      raise BundleError(f"manifest.json: no sha256 listed for {name}")
    path = folder / name
    if not path.is_file():
      raise BundleError(f"{name}: missing from the bundle")
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    if digest != declared[name]:
      raise BundleError(f"{name}: sha256 {digest[:12]}... does not match the manifest's {declared[name][:12]}...; the file was changed")


def check_onnx(folder: pathlib.Path, manifest: dict) -> None:
  """onnx.checker plus the declared input/output shapes."""
  import onnx

  obs_dim, act_dim = manifest["observation"]["dim"], manifest["action"]["dim"]
  k, feat_dim = manifest["skills"]["count"], manifest["discriminator"]["input"]["dim"]
  expected = {
    "policy.onnx": ({"obs": [None, obs_dim], "skill": [None]}, {"action": [None, act_dim]}),
    "discriminator.onnx": ({"features": [None, feat_dim]}, {"logits": [None, k]}),
  }
  for name, (inputs, outputs) in expected.items():
    try:
      model = onnx.load(str(folder / name))
      onnx.checker.check_model(model)
    except Exception as exc:
      raise BundleError(f"{name}: not a valid ONNX model ({str(exc).splitlines()[0]})") from None
    for kind, values, want in (("input", model.graph.input, inputs), ("output", model.graph.output, outputs)):
      shapes = {v.name: [d.dim_value if d.HasField("dim_value") else None for d in v.type.tensor_type.shape.dim] for v in values}
      for tensor, shape in want.items():
        if tensor not in shapes:
          raise BundleError(f"{name}: no {kind} named {tensor!r} (has {sorted(shapes)})")
        if shapes[tensor] != shape:
          raise BundleError(f"{name}: {kind} {tensor!r} has shape {shapes[tensor]}, the manifest implies {shape}")
