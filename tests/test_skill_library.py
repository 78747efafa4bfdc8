"""Skill bundles read without torch: a torch-free round trip, sampling and inference, input checks, tampering, the CLI, Node.js."""

import hashlib
import json
import os
import pathlib
import re
import shutil
import subprocess
import sys
import warnings
import zipfile

import numpy as np
import pytest
import torch

from diayn_warp.bundle import write_bundle
from diayn_warp.diayn import DIAYNAgent, DiscriminatorConfig, FeatureSpec, SACConfig, policy_input
from diayn_warp.train import TrainConfig
from skill_library import BundleError, SkillLibrary
from skill_library.cli import main as skill_cli
from tests.run_configs import bundle_env_info as _env_info

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_features_refuse_observations_of_another_width(tmp_path):
  """Kind "indices" picked its columns out of any array at least that wide (a 9-wide one for 5 entries)."""
  cfg = TrainConfig(env="half_cheetah", skills=3, disc=DiscriminatorConfig(input="indices", indices=(1, 3)))
  agent = DIAYNAgent(
    5,
    2,
    3,
    FeatureSpec.resolve(cfg.disc, _env_info(5, 2)["obs_names"]),
    -np.ones(2),
    np.ones(2),
    SACConfig(),
    cfg.disc,
    "cpu",
  )
  lib = SkillLibrary.load(write_bundle(agent, _env_info(5, 2), cfg, {}, tmp_path / "idx.skills"))
  assert np.array_equal(lib.features(obs=np.arange(5.0)), [[1.0, 3.0]])
  for shape in ((2, 4), (1, 9), (2, 2, 5)):
    with pytest.raises(ValueError, match="^" + re.escape(f"obs must be [batch, 5] or [5] (got shape {shape})") + "$"):
      lib.features(obs=np.zeros(shape))


_NO_TORCH = """
import sys, importlib.abc
class Block(importlib.abc.MetaPathFinder):
  def find_spec(self, name, path, target=None):
    if name.split('.')[0] in ('torch', 'warp', 'mujoco_warp'):
      raise ImportError(f'{name} is blocked in this test')
sys.meta_path.insert(0, Block())
import numpy as np
from skill_library import SkillLibrary
lib = SkillLibrary.load(sys.argv[1])
obs = np.load(sys.argv[2])
np.save(sys.argv[3], np.stack([lib.act(obs, k) for k in range(lib.num_skills)]))
print(lib.infer_skill(obs)[0])
assert not any(m.split('.')[0] in ('torch', 'warp') for m in sys.modules)
"""


def test_round_trip_without_torch_or_warp(trained, tmp_path):
  result, bundle = trained
  from diayn_warp.bundle import agent_from_state
  from diayn_warp.train import checkpoint

  state = checkpoint.load(result.checkpoint, "cpu")
  agent = agent_from_state(state, TrainConfig.from_json(state["config"]), json.loads(state["env_info"]))
  obs = np.random.default_rng(0).uniform(-4, 4, (32, 4)).astype(np.float32)
  np.save(tmp_path / "obs.npy", obs)
  for source in (bundle, _zip(bundle, tmp_path / "tiny.skills.zip")):
    proc = subprocess.run(
      [sys.executable, "-c", _NO_TORCH, str(source), str(tmp_path / "obs.npy"), str(tmp_path / "act.npy")],
      capture_output=True,
      text=True,
      timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    actions = np.load(tmp_path / "act.npy")
    for k in range(4):
      with torch.no_grad():
        ref = agent.act(policy_input(torch.from_numpy(obs), torch.full((32,), k), 4), deterministic=True).numpy()
      assert np.abs(actions[k] - ref).max() <= 1e-5


def _zip(folder, out):
  with zipfile.ZipFile(out, "w") as zf:
    for p in sorted(folder.iterdir()):
      zf.write(p, arcname=p.name)
  return out


def test_sampling_and_skill_inference(trained):
  _, bundle = trained
  lib = SkillLibrary.load(bundle)
  obs = np.zeros((1000, 4), np.float32)
  samples = lib.sample(obs, 1, np.random.default_rng(0))
  assert samples.shape == (1000, 2) and np.all(np.abs(samples) <= 1.0)
  mean, log_std = lib.distribution(obs[:1], 1)
  spread = np.tanh(mean + np.exp(log_std) * np.random.default_rng(1).standard_normal((20000, 2))).std(0)
  assert np.allclose(samples.std(0), spread, rtol=0.1)  # same distribution as the formula in the manifest
  one = lib.skill(2)
  assert np.allclose(one(obs[0]), lib.act(obs[:1], 2)[0])
  z, scores, posterior = lib.infer_skill(obs[:10])
  assert z == int(np.argmax(scores)) and posterior.shape == (4,) and abs(posterior.sum() - 1) < 1e-9
  assert np.array_equal(lib.sample(obs[:3], 1, rng=7), lib.sample(obs[:3], 1, np.random.default_rng(7)))  # a seed
  # One observation gives one row, as act and sample do.
  single_mean, single_log_std = lib.distribution(obs[0], 1)
  assert single_mean.shape == single_log_std.shape == (2,) and lib.sample(obs[0], 1, rng=3).shape == (2,)
  assert np.array_equal(single_mean, mean[0]) and np.array_equal(single_log_std, log_std[0])


def test_skills_must_be_integers_and_batches_non_empty(trained):
  """A float skill would be truncated to another skill and True read as skill 1: refused, not run."""
  _, bundle = trained
  lib = SkillLibrary.load(bundle)
  obs = np.zeros(4, np.float32)
  assert np.array_equal(lib.act(obs, np.int64(2)), lib.act(obs, 2))
  for skill in (2.7, True, "3", [0.5, 1.9], np.array([True, False])):
    batch = obs if np.ndim(skill) == 0 else np.zeros((2, 4), np.float32)
    with pytest.raises(TypeError, match=r"^skill must be an integer or integers \(got "):
      lib.act(batch, skill)
  with pytest.raises(TypeError, match=r"^skill must be an integer \(got float 2.7\)$"):
    lib.skill(2.7)
  with pytest.raises(TypeError, match=r"^rng must be a numpy Generator, an integer seed or None \(got str\)$"):
    lib.sample(obs, 1, rng="seed")
  with pytest.raises(ValueError, match=r"^obs must be \[batch, 4\] \(batch >= 1\) or \[4\] \(got shape \(0, 4\)\)$"):
    lib.act(np.zeros((0, 4)), [])
  # The shape passed is named (not its batched form); a skill grid is not flattened; a large uint64 does not wrap to -1.
  with pytest.raises(ValueError, match=r"^obs must be \[batch, 4\] \(batch >= 1\) or \[4\] \(got shape \(3,\)\)$"):
    lib.act(np.zeros(3), np.array([0]))
  with pytest.raises(ValueError, match=r"^skill must be one integer or \[batch\] integers \(got shape \(2, 2\)\)$"):
    lib.act(np.zeros((4, 4)), np.array([[0, 1], [2, 3]]))
  with pytest.raises(
    ValueError, match=r"^skill must lie in \[0, 4\) \(got 18446744073709551615\.\.18446744073709551615\)$"
  ):
    lib.act(np.zeros((1, 4)), np.array([2**64 - 1], dtype=np.uint64))
  with pytest.raises(
    ValueError, match=r"^features must be \[batch, 4\] \(batch >= 1\) or \[4\] \(got shape \(2, 4, 4\)\)$"
  ):
    lib.skill_logits(np.zeros((2, 4, 4)))
  with pytest.raises(ValueError, match=r"^an empty trajectory: infer_skill needs features of one state or more"):
    lib.infer_skill(np.zeros((0, 4)))
  # Skill K is one past the last (the policy has no row for it): refused, one or in a batch, not an onnxruntime error.
  with pytest.raises(ValueError, match=r"^skill must lie in \[0, 4\) \(got 4\)$"):
    lib.act(obs, 4)
  with pytest.raises(ValueError, match=r"^skill must lie in \[0, 4\) \(got 0\.\.4\)$"):
    lib.act(np.zeros((2, 4), np.float32), np.array([0, 4]))
  assert SkillLibrary.load(bundle, threads=np.int64(2)).threads == 2


def test_act_takes_one_observation_or_a_batch_and_one_skill_or_one_per_row(trained):
  """One observation gives one action [act_dim], a batch one per row; one skill runs every row; and the batch-1 path's
  result is the caller's own array, not the buffer the next call writes."""
  lib = SkillLibrary.load(trained[1])
  obs = np.random.default_rng(1).uniform(-4, 4, (3, 4)).astype(np.float32)
  each = lib.act(obs, np.array([0, 1, 3]))
  assert lib.act(obs[0], 0).shape == (2,) and lib.act(obs[:1], 0).shape == (1, 2) and each.shape == (3, 2)
  assert np.array_equal(lib.act(obs, np.array([2])), lib.act(obs, 2))  # [1] skill for [3] observations
  first = lib.act(obs[0], 0)
  second = lib.act(obs[2], 3)
  assert not np.array_equal(first, second)
  assert np.abs(first - each[0]).max() <= 1e-6 and np.abs(second - each[2]).max() <= 1e-6


def _tamper(bundle, tmp_path, how):
  target = tmp_path / f"{how}.skills"
  shutil.copytree(bundle, target)
  if how == "changed_byte":
    raw = bytearray((target / "policy.onnx").read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    (target / "policy.onnx").write_bytes(bytes(raw))
  elif how == "missing_file":
    (target / "discriminator.onnx").unlink()
  elif how == "schema_version":
    m = json.loads((target / "manifest.json").read_text())
    m["schema_version"] = 99
    (target / "manifest.json").write_text(json.dumps(m))
  elif how == "no_skill_count":
    m = json.loads((target / "manifest.json").read_text())
    del m["skills"]["count"]
    (target / "manifest.json").write_text(json.dumps(m))
  elif how == "schema":
    m = json.loads((target / "manifest.json").read_text())
    m["schema"] = "other.skills"
    (target / "manifest.json").write_text(json.dumps(m))
  elif how == "no_manifest":
    (target / "manifest.json").unlink()
  return target


@pytest.mark.parametrize(
  "how, message",
  [
    ("changed_byte", r"policy.onnx: sha256 .* does not match the manifest"),
    ("missing_file", r"discriminator.onnx: missing from the bundle"),
    ("schema_version", r"manifest.json: schema_version 99 is not supported"),
    ("schema", r"^manifest.json: schema is 'other.skills', expected 'diayn-warp.skills'$"),
    ("no_skill_count", r"^manifest.json: missing skills.count; export the bundle again with diayn-warp export$"),
    (
      "no_manifest",
      r"^manifest.json: missing from .*no_manifest.skills; is it a bundle written by diayn-warp export\?$",
    ),
  ],
)
def test_tampered_bundles_are_refused(trained, tmp_path, how, message):
  with pytest.raises(BundleError, match=message):
    SkillLibrary.load(_tamper(trained[1], tmp_path, how))


def test_hostile_zips_are_refused(trained, tmp_path, monkeypatch):
  bundle = trained[1]
  climb = tmp_path / "climb.skills.zip"
  with zipfile.ZipFile(climb, "w") as zf:
    zf.writestr("../evil.txt", "x")
  with pytest.raises(BundleError, match=r"climbs out of the bundle with '\.\.'"):
    SkillLibrary.load(climb)
  link = tmp_path / "link.skills.zip"
  with zipfile.ZipFile(link, "w") as zf:
    info = zipfile.ZipInfo("manifest.json")
    info.external_attr = 0o120777 << 16
    zf.writestr(info, "/etc/passwd")
  with pytest.raises(BundleError, match="is a symbolic link"):
    SkillLibrary.load(link)
  absolute = tmp_path / "abs.skills.zip"
  with zipfile.ZipFile(absolute, "w") as zf:
    zf.writestr("/abs.txt", "x")
  with pytest.raises(BundleError, match="has an absolute path"):
    SkillLibrary.load(absolute)
  import skill_library.bundle as bundle_mod

  monkeypatch.setattr(bundle_mod, "MAX_MEMBER_BYTES", 1000)
  with pytest.raises(BundleError, match=r"member '[a-z]+\.onnx' is \d+ bytes, over the 1000 limit"):
    SkillLibrary.load(_zip(bundle, tmp_path / "big.skills.zip"))
  assert not (tmp_path.parent / "evil.txt").exists()
  monkeypatch.setattr(bundle_mod, "MAX_TOTAL_BYTES", 1000)  # members each under the limit of one, together over all's
  with zipfile.ZipFile(tmp_path / "sum.skills.zip", "w") as zf:
    zf.writestr("a.txt", "x" * 600)
    zf.writestr("b.txt", "x" * 600)
  with pytest.raises(BundleError, match=r"^sum.skills.zip: members add up to over 1000 bytes$"):
    SkillLibrary.load(tmp_path / "sum.skills.zip")
  monkeypatch.undo()
  with zipfile.ZipFile(tmp_path / "crowded.skills.zip", "w") as zf:
    for i in range(17):
      zf.writestr(f"f{i}.txt", "x")
  with pytest.raises(BundleError, match=r"^crowded.skills.zip: 17 members, more than the 16 a bundle may hold$"):
    SkillLibrary.load(tmp_path / "crowded.skills.zip")
  # A damaged member (one flipped byte of its compressed data) is a bundle error, not zipfile's.
  damaged = tmp_path / "crc.skills.zip"
  _zip(bundle, damaged)
  with zipfile.ZipFile(damaged) as zf:
    info = zf.getinfo("discriminator.onnx")
  raw = bytearray(damaged.read_bytes())
  raw[info.header_offset + 30 + len(info.filename) + info.compress_size // 2] ^= 0xFF
  damaged.write_bytes(bytes(raw))
  with pytest.raises(
    BundleError, match=r"^crc.skills.zip: member 'discriminator.onnx' cannot be extracted \(.*\); export"
  ):
    SkillLibrary.load(damaged)
  # A zip without a manifest is named as the user gave it, not as the temporary folder it went to.
  bare = tmp_path / "bare.skills.zip"
  with zipfile.ZipFile(bare, "w") as zf:
    zf.writestr("readme.txt", "x")
  with pytest.raises(BundleError, match=f"^manifest.json: missing from {bare}; "):
    SkillLibrary.load(bare)
  # Members zipfile or the file system refuse to extract, and one a second copy would override,
  # are bundle errors too (they were tracebacks, or the last copy silently won).
  odd = {"dot": ".", "long": "a" * 300, "twice": "policy.onnx"}
  for label, name in odd.items():
    path = tmp_path / f"{label}.skills.zip"
    with zipfile.ZipFile(path, "w") as zf:
      zf.writestr(name, "x")
      if label == "twice":
        with warnings.catch_warnings():
          warnings.simplefilter("ignore", UserWarning)  # zipfile's "Duplicate name": the point here
          zf.writestr(name, "y")
  with pytest.raises(BundleError, match=r"^dot.skills.zip: member '.' is not a file name$"):
    SkillLibrary.load(tmp_path / "dot.skills.zip")
  with pytest.raises(BundleError, match=r"^long.skills.zip: member name 'a+'\.\.\. is longer than a file name may be$"):
    SkillLibrary.load(tmp_path / "long.skills.zip")
  with pytest.raises(BundleError, match=r"^twice.skills.zip: member 'policy.onnx' appears twice$"):
    SkillLibrary.load(tmp_path / "twice.skills.zip")
  locked = tmp_path / "locked.skills.zip"
  with zipfile.ZipFile(locked, "w") as zf:
    zf.writestr("manifest.json", "{}")
  raw = bytearray(locked.read_bytes())
  raw[6] |= 0x1  # the encryption flag, in the local header (at 0) and the central directory's entry
  raw[raw.find(b"PK\x01\x02") + 8] |= 0x1
  locked.write_bytes(bytes(raw))
  with pytest.raises(BundleError, match=r"^locked.skills.zip: member 'manifest.json' is encrypted; bundles are not$"):
    SkillLibrary.load(locked)


def test_cli_inspect_verify_run(trained, tmp_path, capsys):
  _, bundle = trained
  assert skill_cli(["inspect", str(bundle)]) == 0
  out = capsys.readouterr().out
  assert "point_nav" in out and "K=4" in out and "skill  accuracy" in out
  assert {"skills      K=4, uniform prior", "obs / act   4 / 2   action bounds [-1, 1]"} <= set(out.splitlines())
  assert skill_cli(["inspect", str(_zip(bundle, tmp_path / "b.skills.zip"))]) == 0
  assert capsys.readouterr().out.splitlines()[0] == f"bundle      {tmp_path / 'b.skills.zip'}"  # not the extracted copy
  assert skill_cli(["verify", str(bundle)]) == 0
  assert capsys.readouterr().out.startswith("ok: ")
  np.save(tmp_path / "o.npy", np.zeros((3, 4), np.float32))
  assert skill_cli(["run", str(bundle), "--skill", "1", "--obs", str(tmp_path / "o.npy")]) == 0
  printed = np.loadtxt(capsys.readouterr().out.splitlines())
  assert printed.shape == (3, 2)
  assert np.allclose(printed, SkillLibrary.load(bundle).act(np.zeros((3, 4)), 1), atol=1e-6)
  assert skill_cli(["run", str(bundle), "--skill", "4", "--obs", str(tmp_path / "o.npy")]) == 2
  assert capsys.readouterr().err == "skill-library: error: skill must lie in [0, 4) (got 4)\n"
  assert skill_cli(["verify", str(_tamper(bundle, tmp_path, "missing_file"))]) == 2
  assert "discriminator.onnx: missing" in capsys.readouterr().err


def test_thread_count_is_an_argument_an_env_var_or_a_clear_error(trained, tmp_path, monkeypatch, capsys):
  _, bundle = trained
  obs = np.random.default_rng(0).standard_normal((4096, 4)).astype(np.float32)
  one = SkillLibrary.load(bundle)
  assert one.threads == 1
  three = SkillLibrary.load(bundle, threads=3)
  assert three.threads == 3
  assert np.allclose(three.act(obs, 2), one.act(obs, 2), atol=1e-6)  # same model, split over threads
  monkeypatch.setenv("SKILL_LIBRARY_THREADS", "2")
  assert SkillLibrary.load(bundle).threads == 2
  monkeypatch.setenv("SKILL_LIBRARY_THREADS", "many")
  with pytest.raises(
    ValueError, match=r"SKILL_LIBRARY_THREADS='many' is not a thread count; set it to an integer >= 1"
  ):
    SkillLibrary.load(bundle)
  for bad in (0, -2, 1.5):
    with pytest.raises(ValueError, match=r"threads must be an integer >= 1"):
      SkillLibrary.load(bundle, threads=bad)
  monkeypatch.delenv("SKILL_LIBRARY_THREADS")
  np.save(tmp_path / "o.npy", np.zeros((3, 4), np.float32))
  with pytest.raises(SystemExit) as exited:
    skill_cli(["run", str(bundle), "--skill", "1", "--obs", str(tmp_path / "o.npy"), "--threads", "0"])
  assert exited.value.code == 2
  assert capsys.readouterr().err.strip() == (
    "skill-library run: error: argument --threads: must be an integer >= 1, not '0' (see skill-library run --help)"
  )


NODE_DIR = ROOT / "examples" / "node"


@pytest.fixture(scope="module")
def node_example():
  """examples/node with onnxruntime-node installed (from npm, CPU binaries only) or a skip."""
  if shutil.which("node") is None:
    pytest.skip("node is not installed")
  if not (NODE_DIR / "node_modules" / "onnxruntime-node").exists():
    if shutil.which("npm") is None:
      pytest.skip("npm is not installed")
    try:
      # examples/node/README.md's command: the variable, not --onnxruntime-node-install=skip, which npm 11 warns about
      proc = subprocess.run(
        ["npm", "install", "--no-audit", "--no-fund"],
        cwd=NODE_DIR,
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "ONNXRUNTIME_NODE_INSTALL": "skip"},
      )
    except subprocess.TimeoutExpired:
      pytest.skip("npm install of onnxruntime-node timed out")
    if proc.returncode != 0:
      pytest.skip(f"npm install of onnxruntime-node failed: {proc.stderr.strip().splitlines()[-1:]}")
  return NODE_DIR


def test_node_program_matches_python(trained, tmp_path, node_example):
  _, bundle = trained
  obs = np.random.default_rng(3).uniform(-4, 4, (5, 4)).astype(np.float32)
  (tmp_path / "obs.json").write_text(json.dumps(obs.tolist()))
  proc = subprocess.run(
    ["node", str(node_example / "run_skill.js"), str(bundle), "2", str(tmp_path / "obs.json")],
    capture_output=True,
    text=True,
    timeout=120,
  )
  assert proc.returncode == 0, proc.stderr
  actions = np.array(json.loads(proc.stdout)["actions"])
  assert np.abs(actions - SkillLibrary.load(bundle).act(obs, 2)).max() <= 1e-6
  for skill in ("1.9", "2abc", "-1"):  # parseInt read the first two as skills 1 and 2
    proc = subprocess.run(
      ["node", str(node_example / "run_skill.js"), str(bundle), skill, str(tmp_path / "obs.json")],
      capture_output=True,
      text=True,
      timeout=120,
    )
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr == f"run_skill: error: skill must be a whole number in [0, 4) (got {skill})\n"
  # A string or null used to run as NaN (null actions, exit 0); a non-list was "rows.every is not a function".
  for rows in ([[0, 1, 2, "x"]], [[0, 1, 2, None]], {"obs": 1}, []):
    (tmp_path / "bad.json").write_text(json.dumps(rows))
    proc = subprocess.run(
      ["node", str(node_example / "run_skill.js"), str(bundle), "1", str(tmp_path / "bad.json")],
      capture_output=True,
      text=True,
      timeout=120,
    )
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr == (
      f"run_skill: error: {tmp_path / 'bad.json'}: expected a non-empty list of observations, "
      "each a list of 4 finite numbers\n"
    )


def test_node_program_refuses_a_skill_past_the_last_and_a_changed_policy(trained, tmp_path, node_example):
  """Skill K passes the whole-number check but is no skill (the policy's one-hot would be all zeros), and a
  policy.onnx that is not the one the manifest hashes is refused before onnxruntime reads it."""
  _, bundle = trained
  (tmp_path / "obs.json").write_text(json.dumps([[0.0, 0.0, 0.0, 0.0]]))
  run = ["node", str(node_example / "run_skill.js")]
  proc = subprocess.run(
    [*run, str(bundle), "4", str(tmp_path / "obs.json")], capture_output=True, text=True, timeout=120
  )
  assert (proc.returncode, proc.stdout) == (2, "")
  assert proc.stderr == "run_skill: error: skill must lie in [0, 4) (got 4)\n"
  changed = tmp_path / "changed.skills"
  shutil.copytree(bundle, changed)
  with (changed / "policy.onnx").open("ab") as f:
    f.write(b"\0")
  proc = subprocess.run(
    [*run, str(changed), "1", str(tmp_path / "obs.json")], capture_output=True, text=True, timeout=120
  )
  assert (proc.returncode, proc.stdout) == (2, "")
  assert proc.stderr == "run_skill: error: policy.onnx does not match its sha256 in manifest.json\n"


def test_a_model_newer_than_onnx_or_onnxruntime_names_the_upgrade_not_a_re_export(trained, tmp_path):
  """Exporting again writes the same IR version and opset: the fix for a reader too old to load them is an upgrade."""
  import onnx

  from skill_library.bundle import UPGRADE

  for field, value, verify, said in (
    ("ir_version", 99, True, "higher than the checker's"),
    ("ir_version", onnx.IR_VERSION + 1, False, "IR version"),
    ("opset", 99, True, "opset"),
  ):
    target = tmp_path / f"{field}{value}{verify}.skills"
    shutil.copytree(trained[1], target)
    model = onnx.load(str(target / "policy.onnx"))
    if field == "opset":
      model.opset_import[0].version = value
    else:
      model.ir_version = value
    (target / "policy.onnx").write_bytes(model.SerializeToString())
    m = json.loads((target / "manifest.json").read_text())
    m["files"]["policy.onnx"] = hashlib.sha256((target / "policy.onnx").read_bytes()).hexdigest()
    (target / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(BundleError) as raised:
      SkillLibrary.load(target, verify=verify)
    text = str(raised.value)
    assert text.startswith("policy.onnx: ") and said in text and text.endswith(UPGRADE) and "\n" not in text, text


def test_infer_skill_sums_log_posteriors_over_the_states(trained):
  """z* = argmax_z sum_t log q(z|s_t), checked against skill_posterior (an average of probabilities would differ)."""
  _, bundle = trained
  lib = SkillLibrary.load(bundle)
  feats = lib.features(obs=np.random.default_rng(0).normal(0, 2, (40, 4)).astype(np.float32))
  z, scores, posterior = lib.infer_skill(feats)
  expected = np.log(lib.skill_posterior(feats)).sum(0)
  assert np.allclose(scores, expected, atol=1e-6) and z == int(np.argmax(expected))
  both = expected - expected.max()  # a uniform prior: the posterior is softmax of the summed log q
  assert np.allclose(posterior, np.exp(both) / np.exp(both).sum(), atol=1e-9)


def test_infer_skill_takes_the_manifests_non_uniform_prior(trained, tmp_path):
  """posterior = softmax(sum_t log q(z|s_t) - (T-1) log p(z)) with the manifest's p(z): a uniform
  prior cancels in the softmax, so only a non-uniform one shows which prior (and how often) is used."""
  _, bundle = trained
  folder = shutil.copytree(bundle, tmp_path / "prior.skills")
  m = json.loads((folder / "manifest.json").read_text())
  prior = [0.4, 0.3, 0.2, 0.1]
  m["skills"]["prior"] = prior
  (folder / "manifest.json").write_text(json.dumps(m))
  lib = SkillLibrary.load(folder)
  assert np.allclose(lib.log_prior, np.log(prior))
  # three states near the start: a posterior far from one-hot, where the prior's weight shows
  feats = lib.features(obs=np.random.default_rng(0).normal(0, 0.5, (3, 4)).astype(np.float32))
  z, scores, posterior = lib.infer_skill(feats)
  evidence = np.log(lib.skill_posterior(feats)).sum(0) - 2 * np.log(prior)
  expected = np.exp(evidence - evidence.max())
  assert posterior.max() < 0.99 and np.allclose(posterior, expected / expected.sum(), atol=1e-9)
  assert z == int(np.argmax(scores))  # z* is the argmax of the summed log q, whatever the prior


def test_node_program_reads_the_input_dtypes_the_manifest_states(trained, tmp_path, node_example):
  """It fed float32 and int64 whatever the bundle said; a bundle stating others is refused, not misfed."""
  from tests import hostile

  (tmp_path / "obs.json").write_text(json.dumps([[0.0, 0.0, 0.0, 0.0]]))
  assert json.loads((trained[1] / "manifest.json").read_text())["policy"]["dtypes"]["skill"] == "int64"
  other = hostile.edited_manifest(
    trained[1], tmp_path / "int32.skills", lambda m: m["policy"]["dtypes"].update(skill="int32")
  )
  proc = subprocess.run(
    ["node", str(node_example / "run_skill.js"), str(other), "1", str(tmp_path / "obs.json")],
    capture_output=True,
    text=True,
    timeout=120,
  )
  assert (proc.returncode, proc.stdout) == (2, "")
  assert (
    proc.stderr
    == "run_skill: error: policy inputs of dtypes obs float32, skill int32: this program feeds float32 and int64\n"
  )
