"""Bundles and files as a hostile or careless user would hand them over, for the integrity and CLI-contract tests."""

import hashlib
import json
import os
import pathlib
import shutil

import numpy as np


def rehash(bundle: pathlib.Path, *names: str) -> pathlib.Path:
  """The manifest's sha256s of `names` made to match the files again: the tampering a hash cannot show."""
  m = json.loads((bundle / "manifest.json").read_text())
  for name in names:
    m["files"][name] = hashlib.sha256((bundle / name).read_bytes()).hexdigest()
  (bundle / "manifest.json").write_text(json.dumps(m))
  return bundle


def copy(bundle: pathlib.Path, target: pathlib.Path) -> pathlib.Path:
  shutil.copytree(bundle, target)
  return target


def external_data(bundle, target) -> pathlib.Path:
  """policy.onnx with every initializer in policy.data beside it, its sha256 updated."""
  import onnx

  target = copy(bundle, target)
  model = onnx.load(str(target / "policy.onnx"))
  onnx.save_model(
    model,
    str(target / "policy.onnx"),
    save_as_external_data=True,
    all_tensors_to_one_file=True,
    location="policy.data",
    size_threshold=0,
  )
  return rehash(target, "policy.onnx")


def edited_weights(bundle, target, edit) -> pathlib.Path:
  """weights.safetensors after edit(tensors) (in place), its sha256 updated."""
  from safetensors.numpy import load_file, save_file

  target = copy(bundle, target)
  tensors = load_file(str(target / "weights.safetensors"))
  edit(tensors)
  save_file(tensors, str(target / "weights.safetensors"))
  return rehash(target, "weights.safetensors")


def nan_weights(bundle, target) -> pathlib.Path:
  return edited_weights(bundle, target, lambda t: t["actor.mean.bias"].__setitem__(0, np.nan))


def other_policy_weights(bundle, target) -> pathlib.Path:
  """An actor that is not the one policy.onnx holds (its mean head shifted), hashed as if exported so."""
  return edited_weights(bundle, target, lambda t: t["actor.mean.bias"].__iadd__(0.5))


def other_discriminator_weights(bundle, target) -> pathlib.Path:
  return edited_weights(bundle, target, lambda t: t["discriminator.net.0.weight"].__imul__(-1))


def edited_manifest(bundle, target, edit) -> pathlib.Path:
  target = copy(bundle, target)
  m = json.loads((target / "manifest.json").read_text())
  edit(m)
  (target / "manifest.json").write_text(json.dumps(m))
  return target


def absurd_obs_dim(bundle, target, dim: int = 2**40) -> pathlib.Path:
  def edit(m):
    m["observation"] = {"dim": dim}
    m["discriminator"]["input"] = {"kind": "obs", "dim": dim}

  return edited_manifest(bundle, target, edit)


def huge_weights(bundle, target, size: int = 600 * 2**20) -> pathlib.Path:
  """weights.safetensors grown (sparsely: no disk is used) past the size limit of a bundle file."""
  target = copy(bundle, target)
  os.truncate(target / "weights.safetensors", size)
  return target


def fifo_in_place_of(bundle, target, name: str) -> pathlib.Path:
  target = copy(bundle, target)
  (target / name).unlink()
  os.mkfifo(target / name)
  return target


def npy_declaring(path: pathlib.Path, shape, data: bytes = b"\0" * 64) -> pathlib.Path:
  """A .npy whose header declares `shape` of float32 while the file holds `data` only."""
  with open(path, "wb") as f:
    np.lib.format.write_array_header_1_0(f, {"descr": "<f4", "fortran_order": False, "shape": tuple(shape)})
    f.write(data)
  return path


def tree(root: pathlib.Path) -> dict[str, tuple]:
  """Every path under root (links not followed) with what identifies its content: a file's mode, size, mtime and, up
  to 1 MiB, sha256 (sparse files of hundreds of MiB are told by size and mtime); a folder's or FIFO's mode, size and
  mtime. Nothing is read but regular files."""
  out = {}
  for dirpath, dirnames, filenames in os.walk(root):
    for name in [*dirnames, *filenames]:
      path = pathlib.Path(dirpath) / name
      st = os.lstat(path)
      if os.path.isfile(path) and not os.path.islink(path) and st.st_size <= 2**20:
        with open(path, "rb") as f:
          digest = hashlib.sha256()
          while chunk := f.read(1 << 20):
            digest.update(chunk)
        out[str(path.relative_to(root))] = (st.st_mode, st.st_size, st.st_mtime_ns, digest.hexdigest())
      else:
        out[str(path.relative_to(root))] = (st.st_mode, st.st_size, st.st_mtime_ns)
  return out
