"""The CLI error contract, held by `skill-library` and `diayn-warp` for hostile and careless inputs alike: exit
code 2, exactly one line on stderr, no warning, and nothing on disk changed (the case's folder and the trained run
it reads)."""

import json
import os
import shutil
import warnings
import zipfile

import numpy as np
import pytest
import torch

from diayn_warp.cli import main as diayn_cli
from diayn_warp.train import checkpoint
from skill_library.cli import main as skill_cli
from tests import hostile

S, D = "skill-library", "diayn-warp"


def _bundle(tmp, trained, make=None):
  """The trained bundle copied into the case's folder, through one of tests.hostile's makers."""
  return str(make(trained[1], tmp / "b.skills") if make else hostile.copy(trained[1], tmp / "b.skills"))


def _npy(tmp, array):
  np.save(tmp / "o.npy", array, allow_pickle=True)
  return str(tmp / "o.npy")


def _run(tmp, trained, edit=None, last=None):
  """The trained run copied into the case's folder; edit(config dict) rewrites its config.json, last(path) its
  latest checkpoint."""
  run = tmp / "run"
  shutil.copytree(trained[0].run_dir, run, ignore=shutil.ignore_patterns("library.skills"))
  if edit:
    config = json.loads((run / "config.json").read_text())
    edit(config)
    (run / "config.json").write_text(json.dumps(config))
  if last:
    last(checkpoint.checkpoints(run)[-1])
  return str(run)


def _zip(tmp, members):
  path = tmp / "z.skills.zip"
  with zipfile.ZipFile(path, "w") as zf:
    for name, data in members.items():
      zf.writestr(name, data)
  return str(path)


def _fifo(tmp, name):
  os.mkfifo(tmp / name)
  return str(tmp / name)


def _folder_out(tmp, trained, extra: dict[str, str], manifest: str | None = None):
  """--out as a folder holding the trained bundle's files (or a manifest of the user's) and `extra` files."""
  out = tmp / "mine.skills"
  if manifest is None:
    hostile.copy(trained[1], out)
  else:
    out.mkdir()
    (out / "manifest.json").write_text(manifest)
  for name, text in extra.items():
    (out / name).write_text(text)
  return str(out)


def _manifest(edit):
  return lambda tmp, trained: ["verify", _bundle(tmp, trained, lambda b, t: hostile.edited_manifest(b, t, edit))]


def _bad_json(bundle, target):
  target = hostile.copy(bundle, target)
  (target / "manifest.json").write_text('{"schema": ')
  return target


def _retyped_policy(bundle, target):
  import onnx

  target = hostile.copy(bundle, target)
  model = onnx.load(str(target / "policy.onnx"))
  model.graph.output[0].type.tensor_type.elem_type = onnx.TensorProto.DOUBLE
  onnx.save(model, str(target / "policy.onnx"))
  return hostile.rehash(target, "policy.onnx")


def _changed_byte(bundle, target):
  target = hostile.copy(bundle, target)
  raw = bytearray((target / "policy.onnx").read_bytes())
  raw[len(raw) // 2] ^= 0xFF
  (target / "policy.onnx").write_bytes(bytes(raw))
  return target


def _big_manifest(bundle, target):
  target = hostile.copy(bundle, target)
  os.truncate(target / "manifest.json", 17 * 2**20)  # sparse: past the 16 MiB limit, before it is parsed
  return target


def _manifest_folder(bundle, target):
  target = hostile.copy(bundle, target)
  (target / "manifest.json").unlink()
  (target / "manifest.json").mkdir()
  return target


def _removed(name):
  def make(bundle, target):
    target = hostile.copy(bundle, target)
    (target / name).unlink()
    return target

  return make


def _misfit(path):
  state = torch.load(path, weights_only=True)
  state["agent"]["actor.mean.weight"] = torch.zeros(3, 3)
  torch.save(state, path)


def _cut(path):
  path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def _run_obs(array_or_path, skill="0"):
  def argv(tmp, trained):
    obs = array_or_path(tmp) if callable(array_or_path) else _npy(tmp, array_or_path)
    return ["run", _bundle(tmp, trained), "--skill", skill, "--obs", obs]

  return argv


def _verify(make):
  return lambda tmp, trained: ["verify", _bundle(tmp, trained, make)]


def _export_to(out):
  return lambda tmp, trained: ["export", str(trained[0].run_dir), "--out", out(tmp, trained)]


def _export_from(make):
  return lambda tmp, trained: ["export", _bundle(tmp, trained, make), "--out", str(tmp / "new.skills")]


def _resume(**kw):
  return lambda tmp, trained: ["train", "--resume", _run(tmp, trained, **kw), "--device", "cpu", "--no-progress"]


def _best_skill(make):
  return lambda tmp, trained: ["best-skill", _bundle(tmp, trained, make), "--task", "point_nav_x", "--device", "cpu"]


def _write(tmp, name, data: bytes):
  (tmp / name).write_bytes(data)
  return str(tmp / name)


def _file_then(tmp, trained):
  (tmp / "afile").write_text("")
  return str(tmp / "afile" / "b.skills")


def _link_out(tmp, trained):
  (tmp / "link.skills").symlink_to(hostile.copy(trained[1], tmp / "real.skills"))
  return str(tmp / "link.skills")


def _zip_out(tmp, trained):
  path = tmp / "extra.skills.zip"
  with zipfile.ZipFile(path, "w") as zf:
    for f in sorted(trained[1].iterdir()):
      zf.write(f, arcname=f.name)
    zf.writestr("thesis.pdf", "mine")
  return str(path)


# (entry point, argv from (case folder, trained fixture), what the line must hold)
CASES = {
  # skill-library: the bundle itself
  "verify /dev/zero": (S, lambda tmp, trained: ["verify", "/dev/zero"], "is a character device"),
  "verify a FIFO": (S, lambda tmp, trained: ["verify", _fifo(tmp, "p.skills.zip")], "is a named pipe"),
  "verify nothing": (S, lambda tmp, trained: ["verify", str(tmp / "none.skills")], "no such bundle"),
  "external data": (S, _verify(hostile.external_data), "in an external file"),
  "NaN weights": (S, _verify(hostile.nan_weights), "holds NaN or infinite values"),
  "another actor": (S, _verify(hostile.other_policy_weights), "policy.onnx and weights.safetensors are different"),
  "another discriminator": (
    S,
    _verify(hostile.other_discriminator_weights),
    "discriminator.onnx and weights.safetensors",
  ),
  "obs_dim 2**40": (S, _verify(hostile.absurd_obs_dim), "observation.dim must be an integer in [1, 65536]"),
  "inspect obs_dim 2**40": (
    S,
    lambda tmp, trained: ["inspect", _bundle(tmp, trained, hostile.absurd_obs_dim)],
    "observation.dim must be",
  ),
  "a million skills": (S, _manifest(lambda m: m["skills"].update(count=10**6)), "skills.count must be an integer in"),
  "600 MiB weights": (S, _verify(hostile.huge_weights), "is 629145600 bytes, over the 536870912 limit"),
  "17 MiB manifest": (S, _verify(_big_manifest), "manifest.json: is 17825792 bytes, over the 16777216 limit"),
  "FIFO weights": (S, _verify(lambda b, t: hostile.fifo_in_place_of(b, t, "weights.safetensors")), "is a named pipe"),
  "FIFO manifest": (S, _verify(lambda b, t: hostile.fifo_in_place_of(b, t, "manifest.json")), "is a named pipe"),
  "manifest a folder": (S, _verify(_manifest_folder), "manifest.json: is a folder, not a regular file"),
  "manifest not JSON": (S, _verify(_bad_json), "manifest.json: not valid JSON"),
  "changed byte": (S, _verify(_changed_byte), "does not match the manifest"),
  "missing model": (S, _verify(_removed("discriminator.onnx")), "discriminator.onnx: missing from the bundle"),
  "skill dtype int32": (S, _manifest(lambda m: m["policy"]["dtypes"].update(skill="int32")), "policy.dtypes must be"),
  "float64 action": (S, _verify(_retyped_policy), "output 'action' is float64, where a bundle's is float32"),
  "zip climbing out": (S, lambda tmp, trained: ["verify", _zip(tmp, {"../evil.txt": "x"})], "climbs out of the bundle"),
  "zip of 17": (S, lambda tmp, trained: ["verify", _zip(tmp, {f"f{i}": "x" for i in range(17)})], "17 members"),
  # skill-library run: the observations
  "npy of 2**40 rows": (
    S,
    _run_obs(lambda tmp: str(hostile.npy_declaring(tmp / "h.npy", (2**40, 4)))),
    "its header declares shape (1099511627776, 4)",
  ),
  "npy of 2**28 rows": (
    S,
    _run_obs(lambda tmp: str(hostile.npy_declaring(tmp / "h.npy", (2**28, 4)))),
    "(4,294,967,296 bytes), but the file holds 64 bytes",
  ),
  "npy a FIFO": (S, _run_obs(lambda tmp: _fifo(tmp, "o.npy")), "is a named pipe; pass a .npy file"),
  "npy /dev/zero": (S, _run_obs(lambda tmp: "/dev/zero"), "is a character device; pass a .npy file"),
  "npy NaN": (S, _run_obs(np.array([[0.0, np.nan, 0.0, 0.0]])), "obs must be finite (entry (0, 1) is nan)"),
  "npy 1e39": (S, _run_obs(np.array([[0.0, 1e39, 0.0, 0.0]])), "obs must fit float32"),
  "npy complex": (S, _run_obs(np.array([[1j, 0, 0, 0]])), "obs must be numbers (got dtype complex128)"),
  "npy strings": (S, _run_obs(np.array(["a", "b", "c", "d"])), "obs must be numbers (got dtype <U1)"),
  "npy objects": (S, _run_obs(np.array([{}], dtype=object)), "Object arrays cannot be loaded"),
  "npy text": (S, _run_obs(lambda tmp: _write(tmp, "o.npy", b"0 1 2 3\n")), "not a .npy array file"),
  "npy 3 wide": (S, _run_obs(np.zeros((2, 3), np.float32)), "obs must be [batch, 4] (batch >= 1) or [4]"),
  "skill K": (S, _run_obs(np.zeros((1, 4), np.float32), skill="4"), "skill must lie in [0, 4) (got 4)"),
  "skill not a number": (S, _run_obs(np.zeros((1, 4), np.float32), skill="one"), "invalid int value: 'one'"),
  "threads 0": (S, lambda tmp, trained: [*_run_obs(np.zeros(4))(tmp, trained), "--threads", "0"], "--threads: must be"),
  "unknown option": (S, lambda tmp, trained: ["verify", _bundle(tmp, trained), "--fast"], "unrecognized arguments"),
  # diayn-warp export: what --out holds, and bundles as sources
  "out: a user's folder": (
    D,
    _export_to(lambda tmp, trained: _folder_out(tmp, trained, {"notes.txt": "mine"}, '{"a": 1}')),
    "holds notes.txt besides a bundle's files",
  ),
  "out: a bundle and more": (
    D,
    _export_to(lambda tmp, trained: _folder_out(tmp, trained, {"README.md": "mine"})),
    "holds README.md besides",
  ),
  "out: a foreign manifest": (
    D,
    _export_to(lambda tmp, trained: _folder_out(tmp, trained, {}, '{"schema": "x"}')),
    "has a manifest.json that is not a diayn-warp.skills bundle's",
  ),
  "out: a link": (D, _export_to(_link_out), "is a symbolic link"),
  "out: a zip and more": (D, _export_to(_zip_out), "holds thesis.pdf besides a bundle's members"),
  "out: under a file": (D, _export_to(_file_then), "afile is a file, not a folder"),
  "out: no bundle suffix": (D, _export_to(lambda tmp, trained: str(tmp / "x.bundle")), "a bundle path ends in .skills"),
  "export nothing": (
    D,
    lambda tmp, trained: ["export", str(tmp / "none"), "--out", str(tmp / "b.skills")],
    "does not exist",
  ),
  "export NaN weights": (D, _export_from(hostile.nan_weights), "holds NaN or infinite values"),
  "export external data": (D, _export_from(hostile.external_data), "in an external file"),
  # diayn-warp train --resume: the run's checkpoint and config
  "resume a cut checkpoint": (D, _resume(last=_cut), "cannot read checkpoint"),
  "resume an empty checkpoint": (D, _resume(last=lambda p: p.write_bytes(b"")), "the file is empty or cut short"),
  "resume another run's state": (D, _resume(last=_misfit), "its state does not fit the run"),
  "resume worlds '16'": (
    D,
    _resume(edit=lambda c: c.update(worlds="16")),
    "config.json: field worlds must be an integer",
  ),
  "resume hidden ['a']": (D, _resume(edit=lambda c: c["sac"].update(hidden=["a"])), "field sac.hidden must be a list"),
  # diayn-warp uses: a bundle they cannot trust
  "best-skill NaN weights": (D, _best_skill(hostile.nan_weights), "holds NaN or infinite values"),
  "best-skill another actor": (D, _best_skill(hostile.other_policy_weights), "are different networks"),
  "best-skill obs_dim 2**40": (D, _best_skill(hostile.absurd_obs_dim), "observation.dim must be"),
}


def test_the_table_is_long_enough():
  assert len(CASES) >= 40


@pytest.mark.parametrize("case", list(CASES))
def test_every_bad_input_is_one_line_exit_2_and_changes_nothing(trained, tmp_path, capsys, monkeypatch, case):
  entry, argv_of, says = CASES[case]
  monkeypatch.chdir(tmp_path)
  argv = argv_of(tmp_path, trained)
  before = hostile.tree(tmp_path), hostile.tree(trained[0].run_dir)
  capsys.readouterr()
  with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")  # each would be a line more on a user's stderr
    try:
      code = (skill_cli if entry == S else diayn_cli)(argv)
    except SystemExit as exited:  # argparse's usage errors
      code = exited.code
  err = capsys.readouterr().err
  assert code == 2, (case, err)
  assert err.endswith("\n") and err.count("\n") == 1 and err.startswith(entry), (case, err)
  assert says in err, (case, err)
  assert [str(w.message) for w in caught] == [], case
  assert (hostile.tree(tmp_path), hostile.tree(trained[0].run_dir)) == before, case
