"""Reading and validating skill bundles (numpy, onnx and onnxruntime only; never torch or warp)."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import pathlib
import re
import stat
import tempfile
import zipfile
import zlib
from collections.abc import Callable

from skill_library.schema import (  # noqa: F401  (re-exported: callers read them from here too)
  BUNDLE_FILES,
  DISCRIMINATOR_DTYPES,
  MODEL_FILES,
  POLICY_DTYPES,
  SCHEMA,
  SUPPORTED_SCHEMA_VERSIONS,
)

MAX_ZIP_MEMBERS = 16
# The size limits hold for a folder's files as for a zip's members: a reader never reads more than this.
MAX_MEMBER_BYTES = 512 * 1024 * 1024
MAX_TOTAL_BYTES = 1024 * 1024 * 1024
MAX_MANIFEST_BYTES = 16 * 1024 * 1024  # parsed whole: JSON of this size takes ~10x as much memory
# Observation, action and feature widths and the skill count: far past any env (humanoid has 348 observations), and
# small enough that what a load allocates from them (a bound [1, obs_dim] input) stays small.
MAX_DIM = 65536
_CHUNK = 1 << 20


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
    total, seen = 0, set()
    for m in members:
      name = m.filename
      if name.rstrip("/") in ("", "."):
        raise BundleError(f"{path.name}: member {name!r} is not a file name")
      if name in seen:  # which copy an unzip tool keeps differs: the bundle would mean two things
        raise BundleError(f"{path.name}: member {name!r} appears twice")
      seen.add(name)
      if m.flag_bits & 0x1:
        raise BundleError(f"{path.name}: member {name!r} is encrypted; bundles are not")
      if len(name.encode()) > 255:
        raise BundleError(f"{path.name}: member name {name[:40]!r}... is longer than a file name may be")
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
      except BundleError:
        raise
      # A damaged or unusual member; OSError and RuntimeError are how zipfile and the file system refuse the rest.
      except (zipfile.BadZipFile, zlib.error, EOFError, NotImplementedError, OSError, RuntimeError) as exc:
        raise BundleError(
          f"{path.name}: member {m.filename!r} cannot be extracted ({exc}); export the bundle again"
        ) from None
  return into


_KINDS = (
  (stat.S_ISDIR, "a folder"),
  (stat.S_ISFIFO, "a named pipe"),
  (stat.S_ISCHR, "a character device"),
  (stat.S_ISBLK, "a block device"),
  (stat.S_ISSOCK, "a socket"),
)


def file_kind(mode: int) -> str:
  """What a stat mode that is not a regular file is, in words."""
  return next((words for test, words in _KINDS if test(mode)), "not a regular file")


def regular_file_size(path: pathlib.Path, name: str, limit: int = MAX_MEMBER_BYTES) -> int:
  """The size of a bundle file, refused unless it is a regular file of at most `limit` bytes: a FIFO
  would block its reader and /dev/zero never end."""
  try:
    st = os.stat(path)
  except FileNotFoundError:
    raise BundleError(f"{name}: missing from the bundle") from None
  except OSError as exc:
    raise BundleError(f"{name}: cannot be read ({(exc.strerror or str(exc)).lower()})") from None
  if not stat.S_ISREG(st.st_mode):
    raise BundleError(f"{name}: is {file_kind(st.st_mode)}, not a regular file; {_FIX}")
  if st.st_size > limit:
    raise BundleError(f"{name}: is {st.st_size} bytes, over the {limit} limit of a bundle file")
  return st.st_size


def open_bundle(path: str | os.PathLike) -> tuple[pathlib.Path, tempfile.TemporaryDirectory | None]:
  """The bundle's directory (a zip is extracted into a temporary one, returned for cleanup)."""
  path = pathlib.Path(path)
  try:
    mode = os.stat(path).st_mode
  except FileNotFoundError:
    raise BundleError(f"{path}: no such bundle (expected NAME.skills/ or NAME.skills.zip)") from None
  except OSError as exc:
    raise BundleError(f"{path}: cannot be read ({(exc.strerror or str(exc)).lower()})") from None
  if stat.S_ISDIR(mode):
    return path, None
  if not stat.S_ISREG(mode):  # /dev/zero would be read forever, a FIFO block the reader
    raise BundleError(f"{path}: is {file_kind(mode)}; a bundle is a NAME.skills folder or a NAME.skills.zip file")
  tmp = tempfile.TemporaryDirectory(prefix="skills-")
  try:
    return extract_zip(path, pathlib.Path(tmp.name)), tmp
  except BaseException:
    tmp.cleanup()
    raise


def first_line(exc: BaseException) -> str:
  """An exception's message as one line: its first line, or the exception's class name when it has none."""
  lines = str(exc).strip().splitlines()
  return lines[0] if lines else type(exc).__name__


_FIX = "export the bundle again with diayn-warp export"
# A model newer than this reader's onnx or onnxruntime: exporting again writes the same versions.
UPGRADE = "upgrade onnx and onnxruntime (pip install -U onnx onnxruntime), which read newer IR versions and opsets"
_MISSING = object()


def _integer(value) -> bool:
  return isinstance(value, int) and not isinstance(value, bool)


def _finite(value) -> bool:
  if not isinstance(value, (int, float)) or isinstance(value, bool):
    return False
  try:
    return math.isfinite(value)
  except OverflowError:  # an int too large for a float
    return False


@dataclasses.dataclass(frozen=True)
class _Field:
  """One manifest field: what it must be (for the message, or a function of the manifest giving it) and its test."""

  want: str | Callable[[dict], str]
  ok: Callable[[object, dict], bool]  # (value, manifest) -> bool
  optional: bool = False  # may be absent
  when: Callable[[dict], bool] | None = None  # read, so checked, only where this holds


def _count(low: int = 1) -> _Field:
  return _Field(f"an integer >= {low}", lambda v, m: _integer(v) and v >= low)


def _dim() -> _Field:
  return _Field(f"an integer in [1, {MAX_DIM}]", lambda v, m: _integer(v) and 1 <= v <= MAX_DIM)


def _one_of(*choices: str) -> _Field:
  return _Field("one of " + ", ".join(map(repr, choices)), lambda v, m: isinstance(v, str) and v in choices)


def _list_of(length: str, each: str, entry_ok: Callable[[object, int, dict], bool], **kwargs) -> _Field:
  """A list as long as the integer at the dotted path `length`, each entry passing entry_ok(entry, i, manifest);
  `each` describes the entries, with {obs_dim} standing for observation.dim."""

  def ok(v, m: dict) -> bool:
    return isinstance(v, list) and len(v) == _lookup(m, length) and all(entry_ok(x, i, m) for i, x in enumerate(v))

  def want(m: dict) -> str:
    return f"a list of {_lookup(m, length)} " + each.format(obs_dim=m["observation"]["dim"])

  return _Field(want, ok, **kwargs)


def _object(optional: bool = False) -> _Field:
  return _Field("an object", lambda v, m: isinstance(v, dict), optional)


def _rows(v, m: dict) -> bool:
  return isinstance(v, list) and all(isinstance(row, dict) for row in v)


def _kind(m: dict) -> str:
  return m["discriminator"]["input"]["kind"]


def _feature_dim(m: dict) -> int | None:
  """The discriminator input width its kind implies (as FeatureSpec.resolve builds it); None for any (indices)."""
  return {"obs": m["observation"]["dim"], "xy": 2}.get(_kind(m))


def _feature_dim_want(m: dict) -> str:
  if _feature_dim(m) is None:
    return f"an integer in [1, {MAX_DIM}]"
  return f"{_feature_dim(m)}, the width of input kind {_kind(m)!r}"


def _feature_dim_ok(v, m: dict) -> bool:
  return _integer(v) and (1 <= v <= MAX_DIM if _feature_dim(m) is None else v == _feature_dim(m))


_PRIOR_ENTRIES = _list_of("skills.count", "finite numbers > 0", lambda x, i, m: _finite(x) and x > 0)
_SHA256 = _Field(
  "a sha256 digest (64 lowercase hex digits)",
  lambda v, m: isinstance(v, str) and re.fullmatch("[0-9a-f]{64}", v) is not None,
)

# Every manifest field a reader uses (skill_library, `skill-library inspect`, diayn_warp.uses.frozen), checked in this
# order, so that a field's test may read the fields above it. A key is a dotted path, or a tuple where a name has dots.
MANIFEST_FIELDS: dict[str | tuple[str, ...], _Field] = {
  "env": _object(),
  "env.name": _Field("a non-empty string", lambda v, m: isinstance(v, str) and v != ""),
  "env.gym_id": _Field("a string or null", lambda v, m: v is None or isinstance(v, str)),
  "env.mjcf_sha256": _SHA256,
  "env.frame_skip": _count(),
  "env.control_dt": _Field("a finite number > 0", lambda v, m: _finite(v) and v > 0),
  "env.max_episode_steps": _count(),
  "env.include_xy": _Field("true or false", lambda v, m: isinstance(v, bool)),
  "observation": _object(),
  "observation.dim": _dim(),
  "observation.names": _list_of("observation.dim", "strings", lambda x, i, m: isinstance(x, str), optional=True),
  # optional: bundles exported before it was recorded lack it (their models clip nothing either)
  "observation.clip": _list_of(
    "observation.dim", "finite numbers > 0 or nulls", lambda x, i, m: x is None or (_finite(x) and x > 0), optional=True
  ),
  "action": _object(),
  "action.dim": _dim(),
  "action.low": _list_of("action.dim", "finite numbers", lambda x, i, m: _finite(x)),
  "action.high": _list_of(
    "action.dim", "finite numbers, each >= its action.low", lambda x, i, m: _finite(x) and x >= m["action"]["low"][i]
  ),
  "skills": _object(),
  "skills.count": _dim(),
  "skills.prior": _Field(
    lambda m: _PRIOR_ENTRIES.want(m) + " that sum to 1",
    lambda v, m: _PRIOR_ENTRIES.ok(v, m) and abs(math.fsum(v) - 1) <= 1e-6,
  ),
  "discriminator": _object(),
  "discriminator.on": _one_of("next_state", "state"),
  "discriminator.input": _object(),
  "discriminator.input.kind": _one_of("obs", "xy", "indices"),
  "discriminator.input.dim": _Field(_feature_dim_want, _feature_dim_ok),
  "discriminator.input.indices": _list_of(
    "discriminator.input.dim",
    "integers in [0, {obs_dim})",
    lambda x, i, m: _integer(x) and 0 <= x < m["observation"]["dim"],
    when=lambda m: _kind(m) == "indices",
  ),
  # optional: bundles exported before they were stated lack them (their models' types are the same)
  "policy.dtypes": _Field(repr(POLICY_DTYPES), lambda v, m: v == POLICY_DTYPES, optional=True),
  "discriminator.dtypes": _Field(repr(DISCRIMINATOR_DTYPES), lambda v, m: v == DISCRIMINATOR_DTYPES, optional=True),
  "files": _object(),
  **{("files", name): _SHA256 for name in MODEL_FILES},
  "training": _object(),
  "training.config": _object(),
  "metrics": _object(optional=True),  # informative only: `inspect` prints what it finds
  "metrics.summary": _object(optional=True),
  "metrics.per_skill": _Field("a list of objects", _rows, optional=True),
}


def _parts(key: str | tuple[str, ...]) -> tuple[str, ...]:
  return key if isinstance(key, tuple) else tuple(key.split("."))


def _lookup(manifest: dict, key: str | tuple[str, ...]):
  value = manifest
  for part in _parts(key):
    if not isinstance(value, dict) or part not in value:
      return _MISSING
    value = value[part]
  return value


def _shown(value) -> str:
  text = repr(value)
  return text if len(text) <= 60 else text[:57] + "..."


def manifest_problem(manifest: dict) -> str | None:
  """The first field of MANIFEST_FIELDS that is missing or wrong, as a one-line message; None when all are right."""
  for key, field in MANIFEST_FIELDS.items():
    if field.when is not None and not field.when(manifest):
      continue
    name, value = ".".join(_parts(key)), _lookup(manifest, key)
    if value is _MISSING:
      if field.optional:
        continue
      return f"manifest.json: missing {name}; {_FIX}"
    if not field.ok(value, manifest):
      want = field.want(manifest) if callable(field.want) else field.want
      return f"manifest.json: {name} must be {want} (got {_shown(value)}); {_FIX}"
  return None


def read_manifest(folder: pathlib.Path, source: str | os.PathLike | None = None) -> dict:
  """The checked manifest of an opened bundle; `source`, the path the user gave, names it in errors."""
  path = folder / "manifest.json"
  if not path.exists():
    given = pathlib.Path(source or folder)
    inside = sorted(p.name for p in folder.glob("*.skills*") if p.name.endswith((".skills", ".skills.zip")))
    if inside and given.is_dir():  # a training run's folder, which holds its exported library.skills
      raise BundleError(
        f"manifest.json: missing from {given}, which holds the bundle {inside[0]}: pass {given / inside[0]}"
      )
    raise BundleError(f"manifest.json: missing from {source or folder}; is it a bundle written by diayn-warp export?")
  regular_file_size(path, "manifest.json", MAX_MANIFEST_BYTES)
  try:
    manifest = json.loads(path.read_text())
  except (ValueError, RecursionError) as exc:  # bad JSON or UTF-8, an integer of thousands of digits, deep nesting
    raise BundleError(f"manifest.json: not valid JSON ({first_line(exc)}); {_FIX}") from None
  if not isinstance(manifest, dict):
    raise BundleError(f"manifest.json: the top level must be a JSON object (got a {type(manifest).__name__}); {_FIX}")
  if manifest.get("schema") != SCHEMA:
    raise BundleError(f"manifest.json: schema is {manifest.get('schema')!r}, expected {SCHEMA!r}")
  version = manifest.get("schema_version")
  if not _integer(version) or version not in SUPPORTED_SCHEMA_VERSIONS:
    raise BundleError(
      f"manifest.json: schema_version {version!r} is not supported "
      f"(this skill_library reads {SUPPORTED_SCHEMA_VERSIONS}); "
      "upgrade skill_library, or export the bundle with a diayn-warp of this version"
    )
  problem = manifest_problem(manifest)
  if problem:
    raise BundleError(problem)
  return manifest


def file_sha256(path: pathlib.Path) -> str:
  """A file's sha256, read in chunks (a weights file may be hundreds of MB)."""
  digest = hashlib.sha256()
  with open(path, "rb") as f:
    while chunk := f.read(_CHUNK):
      digest.update(chunk)
  return digest.hexdigest()


def check_files(folder: pathlib.Path, manifest: dict) -> None:
  """Every model file present, a regular file within the size limits, and matching its sha256 in the manifest."""
  declared = manifest["files"]  # read_manifest checked that it lists a sha256 for each
  total = 0
  for name in MODEL_FILES:  # every size first: none is hashed when one of them is too large
    total += regular_file_size(folder / name, name)
  if total > MAX_TOTAL_BYTES:
    raise BundleError(f"the bundle's files add up to {total} bytes, over the {MAX_TOTAL_BYTES} limit of a bundle")
  for name in MODEL_FILES:
    digest = file_sha256(folder / name)
    if digest != declared[name]:
      raise BundleError(
        f"{name}: sha256 {digest[:12]}... does not match the manifest's {declared[name][:12]}...; the file was changed"
      )


def _model_facts(manifest: dict) -> dict:
  """What export writes into each model's metadata_props, as the manifest states it."""
  return {
    "diayn_warp.env": manifest["env"]["name"],
    "diayn_warp.num_skills": manifest["skills"]["count"],
    "diayn_warp.obs_dim": manifest["observation"]["dim"],
    "diayn_warp.act_dim": manifest["action"]["dim"],
    "diayn_warp.action_low": manifest["action"]["low"],
    "diayn_warp.action_high": manifest["action"]["high"],
    "diayn_warp.discriminator": {"on": manifest["discriminator"]["on"], **manifest["discriminator"]["input"]},
    "diayn_warp.obs_clip": manifest["observation"].get("clip"),
  }


def _check_model_facts(name: str, model, manifest: dict) -> None:
  """The manifest has no hash of its own: an edited one (action bounds, skill count) would disagree
  with the facts baked into the hashed models, and sample() would use the edited bounds."""
  props = {p.key: p.value for p in model.metadata_props}
  for key, stated in _model_facts(manifest).items():
    if key not in props:
      continue
    try:
      baked = json.loads(props[key])
    except ValueError:
      raise BundleError(f"{name}: metadata {key} is not JSON; {_FIX}") from None
    if baked != stated:
      raise BundleError(
        f"{name}: its {key} {_shown(baked)} disagrees with manifest.json's {_shown(stated)}; the manifest "
        f"was changed: {_FIX}"
      )


def check_onnx(folder: pathlib.Path, manifest: dict) -> None:
  """onnx.checker, the declared input/output shapes, and the facts export baked into each model."""
  import numpy as np
  import onnx

  obs_dim, act_dim = manifest["observation"]["dim"], manifest["action"]["dim"]
  k, feat_dim = manifest["skills"]["count"], manifest["discriminator"]["input"]["dim"]
  expected = {
    "policy.onnx": (
      {"obs": [None, obs_dim], "skill": [None]},
      {"action": [None, act_dim], "mean": [None, act_dim], "log_std": [None, act_dim]},
    ),
    "discriminator.onnx": ({"features": [None, feat_dim]}, {"logits": [None, k]}),
  }
  for name, (inputs, outputs) in expected.items():
    try:
      # Never what lies beside the file: the sha256s cover the model files alone.
      model = onnx.load(str(folder / name), load_external_data=False)
    except Exception as exc:
      raise BundleError(f"{name}: not a valid ONNX model ({first_line(exc)}); {_FIX}") from None
    external = external_tensors(model)
    if external:
      raise BundleError(
        f"{name}: keeps tensor {external[0]!r} in an external file; a bundle's models are "
        f"self-contained, so that their sha256s cover every weight: {_FIX}"
      )
    try:
      onnx.checker.check_model(model)
    except Exception as exc:
      text = first_line(exc)
      raise BundleError(
        f"{name}: not a valid ONNX model ({text}); {UPGRADE if 'higher than the checker' in text else _FIX}"
      ) from None
    _check_model_facts(name, model, manifest)
    dtypes = POLICY_DTYPES if name == "policy.onnx" else DISCRIMINATOR_DTYPES
    for kind, values, want in (("input", model.graph.input, inputs), ("output", model.graph.output, outputs)):
      shapes = {
        v.name: [d.dim_value if d.HasField("dim_value") else None for d in v.type.tensor_type.shape.dim] for v in values
      }
      types = {v.name: v.type.tensor_type.elem_type for v in values}
      for tensor, shape in want.items():
        if tensor not in shapes:
          raise BundleError(f"{name}: no {kind} named {tensor!r} (has {sorted(shapes)}); {_FIX}")
        if shapes[tensor] != shape:
          raise BundleError(
            f"{name}: {kind} {tensor!r} has shape {shapes[tensor]}, the manifest implies {shape}; {_FIX}"
          )
        if types[tensor] != onnx.helper.np_dtype_to_tensor_dtype(np.dtype(dtypes[tensor])):
          try:
            got = onnx.helper.tensor_dtype_to_np_dtype(types[tensor]).name
          except (KeyError, ValueError):  # no numpy twin (undefined, a string)
            known = types[tensor] in onnx.TensorProto.DataType.values()
            got = onnx.TensorProto.DataType.Name(types[tensor]).lower() if known else "untyped"
          raise BundleError(f"{name}: {kind} {tensor!r} is {got}, where a bundle's is {dtypes[tensor]}; {_FIX}")


def external_tensors(model) -> list[str]:
  """The names of the tensors of an ONNX model (initializers, constants, in subgraphs and functions too)
  whose data lies in another file."""
  import onnx

  found: list[str] = []

  def tensors(tensor_protos):
    for t in tensor_protos:
      if t.data_location == onnx.TensorProto.EXTERNAL or len(t.external_data):
        found.append(t.name)

  def sparse(sparse_protos):
    for s in sparse_protos:
      tensors((s.values, s.indices))

  def nodes(node_protos):
    for node in node_protos:
      for attr in node.attribute:
        tensors([attr.t, *attr.tensors])
        sparse([attr.sparse_tensor, *attr.sparse_tensors])
        for g in (attr.g, *attr.graphs):
          graph(g)

  def graph(g):
    tensors(g.initializer)
    sparse(g.sparse_initializer)
    nodes(g.node)

  graph(model.graph)
  for fn in model.functions:
    nodes(fn.node)
  return found
