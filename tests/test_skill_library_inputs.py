"""Bad inputs to skill bundles and to `skill-library`: one line naming the problem and the fix, exit code 2."""

import json
import os
import pathlib
import re
import shutil

import numpy as np
import pytest

from skill_library import SkillLibrary
from skill_library.cli import main as skill_cli


@pytest.mark.parametrize(
  "argv, message",
  [
    ([], "skill-library: error: the following arguments are required: command (see skill-library --help)"),
    (
      ["run", "x.skills", "--skill", "a", "--obs", "o.npy"],
      "skill-library run: error: argument --skill: invalid int value: 'a' (see skill-library run --help)",
    ),
    (
      ["run", "x.skills"],
      "skill-library run: error: the following arguments are required: --skill, --obs (see skill-library run --help)",
    ),
    (
      ["run", "x.skills", "--skil", "1", "--obs", "o.npy"],  # no abbreviations; the typo named before what it left out
      "skill-library run: error: unrecognized arguments: --skil (did you mean --skill?) (see skill-library run --help)",
    ),
    (
      ["run", "--skil=1", "--obs", "o.npy"],
      (
        "skill-library run: error: unrecognized arguments: --skil=1 (did you mean --skill?) "
        "(see skill-library run --help)"
      ),
    ),
    (
      ["run", "x.skills", "--skill", "1", "--ob", "o.npy", "--verbose"],
      (
        "skill-library run: error: unrecognized arguments: --ob (did you mean --obs?) --verbose "
        "(see skill-library run --help)"
      ),
    ),
    (
      ["verify", "x.skills", "extra"],
      "skill-library verify: error: unrecognized arguments: extra (see skill-library verify --help)",
    ),
    (["--bogus"], "skill-library: error: unrecognized arguments: --bogus (see skill-library --help)"),
    (
      ["run", "x.skills", "--bogus"],  # no suggestion: the dashes every option shares do not make it close to --obs
      "skill-library run: error: unrecognized arguments: --bogus (see skill-library run --help)",
    ),
    (
      ["verify", "--bogus", "x.skills"],
      "skill-library verify: error: unrecognized arguments: --bogus (see skill-library verify --help)",
    ),
  ],
)
def test_cli_usage_errors_are_one_line(argv, message, capsys):
  with pytest.raises(SystemExit) as exited:
    skill_cli(argv)
  assert exited.value.code == 2
  assert capsys.readouterr().err.splitlines() == [message]


# ------------------------------------------------------------------------------------- bad inputs: one line, exit 2
_FIX = "; export the bundle again with diayn-warp export$"


def _edited(bundle, tmp_path, edit):
  """A copy of the bundle whose manifest went through edit(manifest), which changes it in place or returns a new one."""
  target = tmp_path / "edited.skills"
  shutil.copytree(bundle, target)
  m = json.loads((target / "manifest.json").read_text())
  m = edit(m) or m
  (target / "manifest.json").write_text(json.dumps(m))
  return target


def _one_error(capsys) -> str:
  err = capsys.readouterr().err.splitlines()
  assert len(err) == 1, err
  return err[0]


_DELETE = object()


def _set(*path, value=_DELETE):
  """A manifest edit: the field at path set to value, or deleted without one."""

  def edit(m):
    for part in path[:-1]:
      m = m[part]
    if value is _DELETE:
      del m[path[-1]]
    else:
      m[path[-1]] = value

  return edit


def _drop(*path):
  return _set(*path)


def _indices(indices, dim):
  return lambda m: m["discriminator"]["input"].update(kind="indices", dim=dim, indices=indices)


# The trained bundle: point_nav, 4 obs, 2 actions, 4 skills, discriminator input "obs".
_BAD_MANIFESTS = {
  "top level a list": (lambda m: [m], r"the top level must be a JSON object \(got a list\)"),
  "schema_version true": (_set("schema_version", value=True), r"schema_version True is not supported"),
  "sha256 a number": (
    _set("files", "policy.onnx", value=5),
    r"files.policy.onnx must be a sha256 digest \(64 lowercase hex digits\) \(got 5\)",
  ),
  "no sha256": (_drop("files", "weights.safetensors"), r"missing files.weights.safetensors"),
  "no control_dt": (_drop("env", "control_dt"), r"missing env.control_dt"),
  "no disc.on": (_drop("discriminator", "on"), r"missing discriminator.on"),
  "no input kind": (_drop("discriminator", "input", "kind"), r"missing discriminator.input.kind"),
  "metrics a list": (_set("metrics", value=[1]), r"metrics must be an object \(got \[1\]\)"),
  "per_skill of numbers": (_set("metrics", "per_skill", value=[1]), r"metrics.per_skill must be a list of objects"),
  "prior a string": (
    _set("skills", "prior", value="abc"),
    r"skills.prior must be a list of 4 finite numbers > 0 that sum to 1 \(got 'abc'\)",
  ),
  "prior too short": (_set("skills", "prior", value=[0.5, 0.5]), r"skills.prior must be a list of 4 finite numbers"),
  "prior zero": (
    _set("skills", "prior", value=[0.5, 0.5, 0.0, 0.0]),
    r"skills.prior must be .* > 0 that sum to 1 \(got \[0.5",
  ),
  "prior not summing to 1": (
    _set("skills", "prior", value=[1.0, 1.0, 1.0, 1.0]),
    r"skills.prior must be a list of 4 finite numbers > 0 that sum to 1 \(got \[1.0, 1.0",
  ),
  "prior summing to 1.001": (
    _set("skills", "prior", value=[0.25, 0.25, 0.25, 0.251]),
    r"skills.prior must be .* that sum to 1 \(got \[0.25, 0.25, 0.25, 0.251\]\)",
  ),
  "low a string": (_set("action", "low", value="x"), r"action.low must be a list of 2 finite numbers \(got 'x'\)"),
  "low empty": (_set("action", "low", value=[]), r"action.low must be a list of 2 finite numbers \(got \[\]\)"),
  "low nan": (_set("action", "low", value=[float("nan"), -1.0]), r"action.low must be a list of 2 finite numbers"),
  "high below low": (
    _set("action", "high", value=[1.0, -2.0]),
    r"action.high must be a list of 2 finite numbers, each >= its action.low \(got \[1.0, -2.0\]\)",
  ),
  "count a bool": (
    _set("skills", "count", value=True),
    r"skills.count must be an integer in \[1, 65536\] \(got True\)",
  ),
  "obs dim a float": (
    _set("observation", "dim", value=4.0),
    r"observation.dim must be an integer in \[1, 65536\] \(got 4.0\)",
  ),
  "on unknown": (
    _set("discriminator", "on", value="later"),
    r"discriminator.on must be one of 'next_state', 'state' \(got 'later'\)",
  ),
  "kind unknown": (
    _set("discriminator", "input", "kind", value="pixels"),
    r"discriminator.input.kind must be one of 'obs', 'xy', 'indices'",
  ),
  "obs width": (
    _set("discriminator", "input", "dim", value=3),
    r"discriminator.input.dim must be 4, the width of input kind 'obs' \(got 3\)",
  ),
  "xy width": (
    _set("discriminator", "input", "kind", value="xy"),
    r"discriminator.input.dim must be 2, the width of input kind 'xy' \(got 4\)",
  ),
  "index out of range": (
    _indices([0, 9], 2),
    r"discriminator.input.indices must be a list of 2 integers in \[0, 4\) \(got \[0, 9\]\)",
  ),
  "index one past the last": (
    _indices([0, 4], 2),
    r"discriminator.input.indices must be a list of 2 integers in \[0, 4\) \(got \[0, 4\]\)",
  ),
  "indices too few": (_indices([0], 2), r"discriminator.input.indices must be a list of 2 integers in \[0, 4\)"),
  "no indices": (
    lambda m: _indices(None, 2)(m) or m["discriminator"]["input"].pop("indices"),
    r"missing discriminator.input.indices",
  ),
  "gym_id a number": (_set("env", "gym_id", value=5), r"env.gym_id must be a string or null \(got 5\)"),
  "include_xy a string": (_set("env", "include_xy", value="no"), r"env.include_xy must be true or false"),
  "no training config": (_drop("training", "config"), r"missing training.config"),
  "no env": (_drop("env"), r"missing env"),
}


@pytest.mark.parametrize("case", list(_BAD_MANIFESTS))
def test_bad_manifest_fields_are_one_line_errors(trained, tmp_path, capsys, case):
  edit, message = _BAD_MANIFESTS[case]
  bundle = _edited(trained[1], tmp_path, edit)
  for command in ("verify", "inspect"):
    assert skill_cli([command, str(bundle)]) == 2
    err = _one_error(capsys)
    assert re.match(f"^skill-library: error: manifest.json: {message}", err), err
    if "schema_version" not in case:
      assert re.search(_FIX, err), err


def test_good_manifest_variants_still_load(trained, tmp_path, capsys):
  """Metrics are optional and informative: nulls and non-numbers print as '-'; kind indices reads its indices."""
  rows = [
    {"skill": 0, "accuracy": 0.5, "x_velocity": None, "end_xy": None},
    {"skill": "one", "accuracy": "high", "x_velocity": 1.5, "end_xy": [1, "far"]},
  ]

  def edit(m):
    m["metrics"] = {"summary": {"eval/accuracy_normalized": None, "env_steps": "many"}, "per_skill": rows}
    m["env"]["gym_id"] = None

  assert skill_cli(["inspect", str(_edited(trained[1], tmp_path / "a", edit))]) == 0
  out = capsys.readouterr().out.splitlines()
  assert "training    - env steps; accuracy - (normalized -), I(S;Z) >= - nats" in out
  assert out[-2:] == ["    0     0.500           -  -", "    -         -       1.500  (1.00, -)"]
  assert skill_cli(["inspect", str(_edited(trained[1], tmp_path / "b", _drop("metrics")))]) == 0
  assert "skill  accuracy" not in capsys.readouterr().out
  assert SkillLibrary.load(_edited(trained[1], tmp_path / "c", _indices([3, 1], 2)), verify=False).feat_dim == 2
  assert (
    skill_cli(
      ["inspect", str(_edited(trained[1], tmp_path / "d", _set("skills", "prior", value=[0.1, 0.2, 0.3, 0.4])))]
    )
    == 0
  )
  assert "skills      K=4, prior p(z) from 0.1 to 0.4" in capsys.readouterr().out.splitlines()  # was always "uniform"


def test_manifests_json_cannot_read_and_edits_the_models_contradict_are_one_line(trained, tmp_path, capsys):
  """Deep nesting and a 5,000-digit integer were a RecursionError traceback and a bare ValueError; an
  edited manifest (its action bounds, which sample() reads) or a policy without sample()'s outputs
  passed verify."""
  import hashlib

  import onnx

  for label, text in {"deep": "[" * 100_000 + "]" * 100_000, "digits": '{"a": ' + "9" * 5000 + "}"}.items():
    target = tmp_path / f"{label}.skills"
    shutil.copytree(trained[1], target)
    (target / "manifest.json").write_text(text)
    assert skill_cli(["verify", str(target)]) == 2
    assert re.match(r"^skill-library: error: manifest.json: not valid JSON \(.+\)" + _FIX, _one_error(capsys))
  bounds = _edited(trained[1], tmp_path / "bounds", _set("action", "low", value=[0.0, 0.0]))
  assert skill_cli(["verify", str(bounds)]) == 2
  assert _one_error(capsys) == (
    "skill-library: error: policy.onnx: its diayn_warp.action_low [-1.0, -1.0] disagrees with "
    "manifest.json's [0.0, 0.0]; the manifest was changed: export the bundle again with "
    "diayn-warp export"
  )
  renamed = _edited(trained[1], tmp_path / "renamed", _set("env", "name", value="hopper"))  # the env they would run on
  assert skill_cli(["verify", str(renamed)]) == 2
  assert _one_error(capsys) == (
    "skill-library: error: policy.onnx: its diayn_warp.env 'point_nav' disagrees with "
    "manifest.json's 'hopper'; the manifest was changed: export the bundle again with "
    "diayn-warp export"
  )

  def edited_policy(name, edit_outputs):
    """A copy whose policy.onnx has its outputs edited, with the manifest's hash of it updated to match."""
    target = tmp_path / name / "edited.skills"

    def edit(m):
      model = onnx.load(str(target / "policy.onnx"))
      edit_outputs(model.graph.output)
      onnx.save(model, str(target / "policy.onnx"))
      m["files"]["policy.onnx"] = hashlib.sha256((target / "policy.onnx").read_bytes()).hexdigest()

    assert _edited(trained[1], tmp_path / name, edit) == target
    return target

  def drop_sampling_outputs(outputs):
    keep = [o for o in outputs if o.name == "action"]
    del outputs[:]
    outputs.extend(keep)

  assert skill_cli(["verify", str(edited_policy("no_mean", drop_sampling_outputs))]) == 2
  assert _one_error(capsys) == (
    "skill-library: error: policy.onnx: no output named 'mean' (has ['action']); export the bundle "
    "again with diayn-warp export"
  )

  def widen_action(outputs):
    next(o for o in outputs if o.name == "action").type.tensor_type.shape.dim[1].dim_value = 3

  assert skill_cli(["verify", str(edited_policy("wide", widen_action))]) == 2
  assert _one_error(capsys) == (
    "skill-library: error: policy.onnx: output 'action' has shape [None, 3], the manifest "
    "implies [None, 2]; export the bundle again with diayn-warp export"
  )


_NOT_NPY = r"not a .npy array file \(save one with numpy.save\)$"


@pytest.mark.parametrize(
  "content, message",
  [
    (b"", _NOT_NPY),
    ("/dev/null", r"is a character device; pass a .npy file \(save one with numpy.save\)$"),  # not a regular file
    (b"0.1 0.2 0.3 0.4\n", _NOT_NPY),  # text
    ({"obs": np.zeros(4)}, _NOT_NPY),  # .npz
    (b"\x93NUMPY", r"cannot read as .npy \("),  # the magic, then nothing: a truncated .npy
    (np.array(["a", "b", "c", "d"]), r"obs must be numbers \(got dtype <U1\)"),
    (np.array([{}], dtype=object), r"cannot read as .npy \(Object arrays cannot be loaded when allow_pickle=False\)$"),
    (np.array([[0.1, 0.2, 0.3, 0.4], [0.1, np.nan, 0.3, 0.4]]), r"obs must be finite \(entry \(1, 1\) is nan\)$"),
    (
      np.array([[0.1, 0.2, 1e39, 0.4]]),  # finite, but inf as the float32 the policy reads: NaN actions
      r"obs must fit float32, which the policy reads \(entry \(0, 2\) is 1e\+39, beyond \+-3.403e\+38\)$",
    ),
  ],
)
def test_cli_run_refuses_bad_obs_files(trained, tmp_path, capsys, content, message):
  path = content if isinstance(content, str) else str(tmp_path / "obs.npy")
  if isinstance(content, bytes):
    pathlib.Path(path).write_bytes(content)
  elif not isinstance(content, str):
    with open(path, "wb") as f:  # a file, not a name: savez would append .npz to one
      if isinstance(content, dict):
        np.savez(f, **content)
      else:
        np.save(f, content, allow_pickle=True)
  assert skill_cli(["run", str(trained[1]), "--skill", "0", "--obs", path]) == 2
  assert re.match(f"^skill-library: error: {re.escape(path)}: {message}", _one_error(capsys))


def test_cli_run_into_a_closed_pipe_stops_quietly(trained, tmp_path):
  """`skill-library run ... | head -1` was a BrokenPipeError traceback and exit 1."""
  import subprocess
  import sys

  np.save(tmp_path / "many.npy", np.zeros((100_000, 4), np.float32))
  proc = subprocess.Popen(
    [
      sys.executable,
      "-m",
      "skill_library.cli",
      "run",
      str(trained[1]),
      "--skill",
      "1",
      "--obs",
      str(tmp_path / "many.npy"),
    ],
    stdout=subprocess.PIPE,
    stderr=subprocess.PIPE,
  )
  first = proc.stdout.readline()
  proc.stdout.close()  # what head does after its line
  assert proc.wait(timeout=120) == 141 and proc.stderr.read() == b""
  assert len(first.split()) == 2


def test_first_line_of_an_exception_without_a_message(trained, tmp_path, capsys, monkeypatch):
  import onnx
  import onnxruntime

  from skill_library.bundle import first_line

  assert first_line(ValueError()) == "ValueError" and first_line(ValueError("a\nb")) == "a"
  assert first_line(RuntimeError("\n  \n")) == "RuntimeError"

  def fail(*args, **kwargs):
    raise RuntimeError()

  monkeypatch.setattr(onnxruntime, "InferenceSession", fail)
  assert skill_cli(["inspect", str(trained[1])]) == 2
  assert _one_error(capsys) == "skill-library: error: policy.onnx: onnxruntime cannot load it (RuntimeError)"
  monkeypatch.setattr(onnx.checker, "check_model", fail)
  assert skill_cli(["verify", str(trained[1])]) == 2
  assert _one_error(capsys) == (
    "skill-library: error: policy.onnx: not a valid ONNX model (RuntimeError); export the bundle "
    "again with diayn-warp export"
  )


def test_thread_count_has_a_ceiling(trained, tmp_path, capsys, monkeypatch):
  bundle = trained[1]
  monkeypatch.setattr(os, "cpu_count", lambda: 2)
  assert SkillLibrary.load(bundle, threads=8).threads == 8
  limit = "must be at most 8, 4 x this machine's 2 CPUs (onnxruntime starts every thread it is given"
  with pytest.raises(ValueError, match=re.escape(f"threads {limit}") + r".*\(got 9\)$"):
    SkillLibrary.load(bundle, threads=9)
  monkeypatch.setenv("SKILL_LIBRARY_THREADS", "99999999")
  with pytest.raises(ValueError, match=re.escape(f"SKILL_LIBRARY_THREADS {limit}") + r".*\(got 99999999\)$"):
    SkillLibrary.load(bundle)
  monkeypatch.delenv("SKILL_LIBRARY_THREADS")
  np.save(tmp_path / "o.npy", np.zeros((3, 4), np.float32))
  with pytest.raises(SystemExit) as exited:
    skill_cli(["run", str(bundle), "--skill", "1", "--obs", str(tmp_path / "o.npy"), "--threads", "99999999"])
  assert exited.value.code == 2
  err = _one_error(capsys)
  assert err.startswith(f"skill-library run: error: argument --threads: {limit}") and "not '99999999'" in err


def test_cli_help_is_the_strict_parsers(capsys):
  """The unknown-option pass makes nothing required; --help still shows what is."""
  with pytest.raises(SystemExit) as exited:
    skill_cli(["run", "--help"])
  assert exited.value.code == 0
  assert capsys.readouterr().out.startswith(
    "usage: skill-library run [-h] --skill SKILL --obs OBS [--threads THREADS] path"
  )
