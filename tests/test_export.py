"""Skill bundle export: ONNX parity with torch, action bounds, the observation clip, portable files, replacing bundles."""

import hashlib
import json
import os
import pathlib
import shutil
import stat
import zipfile

import numpy as np
import pytest
import torch

from diayn_warp.bundle import write_bundle
from diayn_warp.diayn import DIAYNAgent, DiscriminatorConfig, FeatureSpec, SACConfig, policy_input
from diayn_warp.train import TrainConfig
from skill_library import BundleError, SkillLibrary
from tests import hostile
from tests.run_configs import bundle_env_info as _env_info

ROOT = pathlib.Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def untrained(tmp_path_factory):
  """An untrained half_cheetah-sized agent (17 obs, 6 actions, 50 skills, 2 x 300) and its bundle."""
  torch.manual_seed(0)
  cfg = TrainConfig(env="half_cheetah", skills=50)
  features = FeatureSpec.resolve(cfg.disc, _env_info(17, 6)["obs_names"])
  agent = DIAYNAgent(17, 6, 50, features, -np.ones(6), np.ones(6), SACConfig(), DiscriminatorConfig(), "cpu")
  path = write_bundle(agent, _env_info(17, 6), cfg, {}, tmp_path_factory.mktemp("b") / "cheetah.skills")
  return agent, path


@pytest.mark.parametrize("batch", [1, 4096])
def test_onnx_matches_torch(untrained, batch):
  agent, path = untrained
  lib = SkillLibrary.load(path)
  gen = torch.Generator().manual_seed(batch)
  obs = torch.randn(batch, 17, generator=gen) * 3
  skill = torch.randint(0, 50, (batch,), generator=gen)
  with torch.no_grad():
    x = policy_input(obs, skill, 50)
    mean, log_std = agent.actor.distribution_params(x)
    action = agent.actor.deterministic(x)
    logits = agent.discriminator(obs)
  got_mean, got_log_std = lib.distribution(obs.numpy(), skill.numpy())
  assert np.abs(lib.act(obs.numpy(), skill.numpy()) - action.numpy()).max() <= 1e-5
  assert np.abs(got_mean - mean.numpy()).max() <= 1e-5
  assert np.abs(got_log_std - log_std.numpy()).max() <= 1e-5
  assert np.abs(lib.skill_logits(obs.numpy()) - logits.numpy()).max() <= 1e-5


@pytest.mark.parametrize("low, high", [([-0.4, -0.4, 0.0], [0.4, 0.8, 2.0]), ([-0.4] * 3, [0.4] * 3)])
def test_onnx_rescales_to_non_unit_action_bounds(tmp_path, low, high):
  """Unit bounds export without the rescale nodes; other bounds keep them (humanoid: +-0.4, scale 0.4 and offset 0).
  sample() follows the manifest's formula within the same bounds."""
  torch.manual_seed(1)
  low, high = np.array(low), np.array(high)
  info = {**_env_info(5, 3), "action_low": low.tolist(), "action_high": high.tolist()}
  cfg = TrainConfig(env="half_cheetah", skills=4)
  agent = DIAYNAgent(
    5, 3, 4, FeatureSpec.resolve(cfg.disc, info["obs_names"]), low, high, SACConfig(), DiscriminatorConfig(), "cpu"
  )
  lib = SkillLibrary.load(write_bundle(agent, info, cfg, {}, tmp_path / "bounds.skills"))
  obs, skill = torch.randn(64, 5) * 3, torch.arange(64) % 4
  with torch.no_grad():
    expected = agent.actor.deterministic(policy_input(obs, skill, 4)).numpy()
  got = lib.act(obs.numpy(), skill.numpy())
  assert np.abs(got - expected).max() <= 1e-5
  assert (got >= low - 1e-6).all() and (got <= high + 1e-6).all() and got[:, 2].min() >= low[2]
  mean, log_std = lib.distribution(obs.numpy(), skill.numpy())
  eps = np.random.default_rng(5).standard_normal(mean.shape).astype(np.float32)
  formula = low + (high - low) * (np.tanh(mean + np.exp(log_std) * eps) + 1) / 2  # as the manifest's policy.sampling
  assert np.abs(lib.sample(obs.numpy(), skill.numpy(), rng=5) - formula).max() <= 1e-5


_HOPPER_OBS = [
  "qpos[1]:rootz",
  "qpos[2]:rooty",
  "qpos[3]:thigh_joint",
  "qpos[4]:leg_joint",
  "qpos[5]:foot_joint",
  "qvel[0]:rootx",
  "qvel[1]:rootz",
  "qvel[2]:rooty",
  "qvel[3]:thigh_joint",
  "qvel[4]:leg_joint",
  "qvel[5]:foot_joint",
]


@pytest.mark.parametrize("recorded", [True, False])  # by describe(), or (older checkpoints) from the registry
def test_the_envs_observation_clip_is_stated_and_baked_into_both_models(tmp_path, recorded):
  """hopper clips its velocities to +-10 before the networks see them: a caller feeding raw MuJoCo
  values used to get another action (ant's contact forces, clipped to +-1: up to 2.0 apart)."""
  torch.manual_seed(2)
  clip = [None] * 5 + [10.0] * 6
  info = {
    **_env_info(11, 3),
    "name": "hopper",
    "gym_id": "Hopper-v5",
    "obs_names": _HOPPER_OBS,
    **({"obs_clip": clip} if recorded else {}),
  }
  cfg = TrainConfig(env="hopper", skills=4, disc=DiscriminatorConfig(input="indices", indices=(0, 7, 8)))
  features = FeatureSpec.resolve(cfg.disc, _HOPPER_OBS)
  agent = DIAYNAgent(11, 3, 4, features, -np.ones(3), np.ones(3), SACConfig(), cfg.disc, "cpu")
  with torch.no_grad():
    for p in agent.parameters():
      p.mul_(3)
  path = write_bundle(agent, info, cfg, {}, tmp_path / "hopper.skills")
  lib = SkillLibrary.load(path)
  assert lib.manifest["observation"]["clip"] == clip
  obs = np.random.default_rng(0).standard_normal((64, 11)).astype(np.float32) * 50
  seen = np.clip(obs, -np.array([np.inf] * 5 + [10.0] * 6), np.array([np.inf] * 5 + [10.0] * 6)).astype(np.float32)
  skill = np.arange(64) % 4
  with torch.no_grad():
    x = policy_input(torch.from_numpy(seen), torch.from_numpy(skill), 4)
    expected = agent.actor.deterministic(x).numpy()
    logits = agent.discriminator(torch.from_numpy(seen[:, [0, 7, 8]])).numpy()
  assert np.abs(lib.act(obs, skill) - expected).max() <= 1e-5
  assert np.abs(lib.act(obs[3], 3) - expected[3]).max() <= 1e-5  # the bound batch-one path
  assert np.abs(lib.skill_logits(lib.features(obs=obs)) - logits).max() <= 1e-5 * np.abs(logits).max()  # float32
  # The clip is one of the facts baked into the models: an edited manifest is refused.
  m = json.loads((path / "manifest.json").read_text())
  m["observation"]["clip"] = [None] * 11
  (path / "manifest.json").write_text(json.dumps(m))
  with pytest.raises(BundleError, match=r"^policy.onnx: its diayn_warp.obs_clip .* disagrees with manifest.json's"):
    SkillLibrary.load(path)
  m["observation"]["clip"] = [0.0] * 11
  (path / "manifest.json").write_text(json.dumps(m))
  with pytest.raises(
    BundleError, match=r"^manifest.json: observation.clip must be a list of 11 finite numbers > 0 or nulls"
  ):
    SkillLibrary.load(path)
  m["observation"]["clip"], m["observation"]["names"] = clip, ["x"]
  (path / "manifest.json").write_text(json.dumps(m))
  with pytest.raises(
    BundleError, match=r"^manifest.json: observation.names must be a list of 11 strings \(got \['x'\]\)"
  ):
    SkillLibrary.load(path)


def test_onnx_files_are_self_contained_and_portable(untrained):
  import onnx

  _, path = untrained
  for name in ("policy.onnx", "discriminator.onnx"):
    raw = (path / name).read_bytes()
    model = onnx.load_from_string(raw)
    assert model.opset_import[0].version >= 18 and model.ir_version <= 10
    assert not any(t.data_location == onnx.TensorProto.EXTERNAL for t in model.graph.initializer)
    for needle in (str(ROOT), os.path.expanduser("~"), "site-packages", "/tmp/"):
      assert needle.encode() not in raw, f"{name} embeds {needle}"
    meta = {p.key: json.loads(p.value) for p in model.metadata_props}
    assert meta["diayn_warp.num_skills"] == 50 and meta["diayn_warp.obs_dim"] == 17
    assert meta["diayn_warp.discriminator"]["on"] == "next_state"
  manifest = json.loads((path / "manifest.json").read_text())
  for name, digest in manifest["files"].items():
    assert hashlib.sha256((path / name).read_bytes()).hexdigest() == digest
  assert manifest["skills"]["prior"] == pytest.approx([0.02] * 50)
  assert set(manifest["versions"]) >= {"mujoco", "mujoco_warp", "warp", "torch"}


def test_written_files_get_the_umask_mode_not_mkstemps_0600(untrained, tmp_path):
  import os

  from diayn_warp.atomic import write_text

  umask = os.umask(0)
  os.umask(umask)
  write_text(tmp_path / "facts.json", "{}")
  assert stat.S_IMODE((tmp_path / "facts.json").stat().st_mode) == 0o666 & ~umask
  bundle = untrained[1]
  assert stat.S_IMODE(bundle.stat().st_mode) == 0o777 & ~umask
  for f in bundle.iterdir():
    assert stat.S_IMODE(f.stat().st_mode) == 0o666 & ~umask, f.name


def test_export_cli_writes_zip(trained, tmp_path):
  from diayn_warp.cli import main
  from diayn_warp.train import checkpoint

  result, _ = trained
  assert main(["export", str(result.run_dir), "--out", str(tmp_path / "x.skills.zip")]) == 0
  assert SkillLibrary.load(tmp_path / "x.skills.zip").num_skills == 4
  assert main(["export", str(tmp_path / "nothing"), "--out", str(tmp_path / "y.skills")]) == 2
  state = checkpoint.load(result.checkpoint, "cpu")  # the manifest states how long the skills trained
  training = SkillLibrary.load(tmp_path / "x.skills.zip").manifest["training"]
  assert (training["env_steps"], training["updates"]) == (state["env_steps"], state["updates"]) == (1_600, 152)


def test_export_replaces_only_a_bundle_of_the_same_form(trained, tmp_path, capsys):
  from diayn_warp.cli import main

  result, _ = trained
  run = str(result.run_dir)
  keep = tmp_path / "notes.skills"
  keep.mkdir()
  (keep / "data.txt").write_text("mine")
  (tmp_path / "text.skills.zip").write_text("not a zip")
  refused = {
    str(keep): "exists and is not a .skills bundle directory; remove it or choose another path",
    str(tmp_path / "text.skills.zip"): "exists and is not a .skills.zip bundle; remove it or choose another path",
    str(tmp_path / "e6.bundle"): "a bundle path ends in .skills (a directory) or .skills.zip (one file)",
    str(tmp_path / ".skills"): "a bundle path ends in .skills (a directory) or .skills.zip (one file)",  # no NAME
    run: "a bundle path ends in .skills",
  }
  for out, message in refused.items():
    assert main(["export", run, "--out", out]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"diayn-warp: error: --out {out}: ") and message in err and "\n" not in err
  assert (keep / "data.txt").read_text() == "mine" and (result.run_dir / "checkpoints").is_dir()
  # A run directory named like a bundle is still not replaced by its own export.
  named = tmp_path / "run.skills"
  shutil.copytree(result.run_dir, named)
  assert main(["export", str(named), "--out", str(named)]) == 2
  assert "would replace the source" in capsys.readouterr().err and (named / "checkpoints").is_dir()
  inner = named / result.checkpoint.relative_to(result.run_dir)  # nor by an export of a checkpoint inside it
  assert main(["export", str(inner), "--out", str(named)]) == 2
  assert "would replace the source" in capsys.readouterr().err and inner.is_file()
  assert main(["export", str(named), "--out", str(tmp_path / "from_named.skills")]) == 0  # a run, not a bundle
  # Bundles are replaced, in either form; and a bundle may go inside the run directory.
  inside = result.run_dir / "again.skills"
  try:
    for out in (tmp_path / "x.skills", tmp_path / "x.skills.zip", inside):
      assert main(["export", run, "--out", str(out)]) == 0
      assert main(["export", run, "--out", str(out)]) == 0
      assert SkillLibrary.load(out).num_skills == 4
    # The replaced bundles went: no copy set aside beside them.
    assert sorted(p.name for p in tmp_path.iterdir()) == [
      "from_named.skills",
      "notes.skills",
      "run.skills",
      "text.skills.zip",
      "x.skills",
      "x.skills.zip",
    ]
    assert not list(result.run_dir.glob(".again.skills*"))
  finally:
    shutil.rmtree(inside, ignore_errors=True)  # the run is shared: a second bundle in it changes other tests' messages


def test_an_interrupted_re_export_keeps_the_old_bundle_at_its_path(trained, tmp_path, monkeypatch):
  """Replacing a bundle directory takes two renames; a signal between them used to leave none."""
  import os

  import diayn_warp.bundle.writer as export_module

  result, _ = trained
  out = tmp_path / "lib.skills"
  export_module.export(result.run_dir, out)
  before = (out / "manifest.json").read_bytes()
  renames = []

  def rename_then_ctrl_c(src, dst):
    renames.append(dst)
    if len(renames) == 2:  # the old bundle is aside, the new one not yet in place
      raise KeyboardInterrupt
    os.rename(src, dst)

  monkeypatch.setattr(export_module.os, "replace", rename_then_ctrl_c)
  with pytest.raises(KeyboardInterrupt):
    export_module.export(result.run_dir, out)
  monkeypatch.undo()
  assert (out / "manifest.json").read_bytes() == before and SkillLibrary.load(out).num_skills == 4
  assert sorted(p.name for p in tmp_path.iterdir()) == ["lib.skills"]


def test_a_re_export_to_a_zip_that_fails_half_way_keeps_the_old_zip(trained, tmp_path, monkeypatch):
  """The zip is written beside its path and renamed into place: a full disk part-way left half a zip."""
  import zipfile

  import diayn_warp.bundle.writer as export_module

  result, bundle = trained
  out = tmp_path / "lib.skills.zip"
  with zipfile.ZipFile(out, "w") as zf:  # the bundle of an earlier export
    for f in sorted(bundle.iterdir()):
      zf.write(f, arcname=f.name)
  before = out.read_bytes()
  write = zipfile.ZipFile.write

  def disk_full_after_one_member(self, *args, **kwargs):
    if len(self.filelist) == 1:
      raise OSError(28, "No space left on device")
    return write(self, *args, **kwargs)

  monkeypatch.setattr(zipfile.ZipFile, "write", disk_full_after_one_member)
  with pytest.raises(OSError, match="No space left on device"):
    export_module.export(result.run_dir, out)
  monkeypatch.undo()
  assert out.read_bytes() == before and SkillLibrary.load(out).num_skills == 4
  assert sorted(p.name for p in tmp_path.iterdir()) == ["lib.skills.zip"]  # and no temporary file or folder left


def test_an_xy_bundle_loads_and_its_discriminator_reads_the_centre_of_mass(tmp_path):
  """DIAYN+prior (--disc.input xy): the discriminator reads the x-y centre of mass, which is no observation entry, so
  the input states no indices (read_manifest checks indices for kind "indices" only) and no observation clip."""
  torch.manual_seed(4)
  cfg = TrainConfig(
    env="half_cheetah", skills=3, sac=SACConfig(hidden=(32, 32)), disc=DiscriminatorConfig(input="xy", hidden=(32, 32))
  )
  agent = DIAYNAgent(
    5,
    2,
    3,
    FeatureSpec.resolve(cfg.disc, _env_info(5, 2)["obs_names"]),
    -np.ones(2),
    np.ones(2),
    cfg.sac,
    cfg.disc,
    "cpu",
  )
  lib = SkillLibrary.load(write_bundle(agent, _env_info(5, 2), cfg, {}, tmp_path / "xy.skills"))
  assert lib.manifest["discriminator"]["input"]["kind"] == "xy" and lib.feat_dim == 2
  com_xy = np.array([[0.5, -1.0], [30.0, 4.0]], np.float32)
  with torch.no_grad():
    logits = agent.discriminator(torch.from_numpy(com_xy)).numpy()
  assert np.abs(lib.skill_logits(lib.features(com_xy=com_xy)) - logits).max() <= 1e-5
  with pytest.raises(ValueError, match=r"^this library's discriminator reads the x-y centre of mass: pass com_xy$"):
    lib.features(obs=np.zeros(5))


def test_an_old_bundle_exported_again_gains_the_clip_and_keeps_its_skills(tmp_path):
  """A bundle written before observation.clip existed states no clip and applies none:
  `diayn-warp export OLD.skills --out NEW` writes it again from its own weights, clip included."""
  import onnx
  from safetensors.numpy import load_file

  from diayn_warp.cli import main

  torch.manual_seed(2)
  info = {
    **_env_info(11, 3),
    "name": "hopper",
    "gym_id": "Hopper-v5",
    "obs_names": _HOPPER_OBS,
    "obs_clip": [None] * 11,
  }
  cfg = TrainConfig(env="hopper", skills=4, disc=DiscriminatorConfig(input="indices", indices=(0, 7, 8)))
  agent = DIAYNAgent(
    11, 3, 4, FeatureSpec.resolve(cfg.disc, _HOPPER_OBS), -np.ones(3), np.ones(3), SACConfig(), cfg.disc, "cpu"
  )
  record = {
    "eval/accuracy": 0.5,
    "eval/per_skill_accuracy": [0.1, 0.2, 0.3, 0.4],
    "eval/per_skill_x_velocity": [1.0] * 4,
    "eval/per_skill_end_xy": [[0.0, 1.0]] * 4,
    "eval/per_skill_end_distance": [1.0, 2.0, 3.0, 4.0],
  }
  old = write_bundle(agent, info, cfg, record, tmp_path / "old.skills", {"env_steps": 1000, "updates": 10})
  m = json.loads((old / "manifest.json").read_text())
  del m["observation"]["clip"]  # as written before the field: in neither the manifest nor the models
  for name in ("policy.onnx", "discriminator.onnx"):
    model = onnx.load(str(old / name))
    kept = [p for p in model.metadata_props if p.key != "diayn_warp.obs_clip"]
    del model.metadata_props[:]
    model.metadata_props.extend(kept)
    (old / name).write_bytes(model.SerializeToString())
    m["files"][name] = hashlib.sha256((old / name).read_bytes()).hexdigest()
  (old / "manifest.json").write_text(json.dumps(m))
  before = SkillLibrary.load(old)
  assert main(["export", str(old), "--out", str(tmp_path / "new.skills.zip")]) == 0
  assert main(["export", str(tmp_path / "new.skills.zip"), "--out", str(tmp_path / "again.skills")]) == 0  # a zip too
  after = SkillLibrary.load(tmp_path / "new.skills.zip")
  bound = np.array([np.inf] * 5 + [10.0] * 6, np.float32)
  assert after.manifest["observation"]["clip"] == [None] * 5 + [10.0] * 6
  raw = np.random.default_rng(0).standard_normal((32, 11)).astype(np.float32) * 50
  skill = np.arange(32) % 4
  assert np.abs(after.act(raw, skill) - before.act(np.clip(raw, -bound, bound), skill)).max() <= 1e-6
  assert np.abs(after.act(raw / 50, skill) - before.act(raw / 50, skill)).max() <= 1e-6  # within the bounds: alike
  for key in ("metrics", "training", "discriminator", "action", "env"):
    assert after.manifest[key] == before.manifest[key], key
  assert [row["end_distance"] for row in after.manifest["metrics"]["per_skill"]] == [1.0, 2.0, 3.0, 4.0]
  old_weights, new_weights = (
    load_file(str(old / "weights.safetensors")),
    load_file(str(after.path / "weights.safetensors")),
  )
  assert old_weights.keys() == new_weights.keys() and all(
    np.array_equal(old_weights[k], new_weights[k]) for k in old_weights
  )


def test_a_normalized_discriminator_exports_its_statistics(tmp_path):
  """disc.normalize: the running statistics travel in discriminator.onnx and weights.safetensors;
  the ONNX logits and the torch-side loader's are the trained agent's."""
  from diayn_warp.uses.frozen import FrozenSkills

  torch.manual_seed(2)
  disc = DiscriminatorConfig(hidden=(32,), normalize=True)
  cfg = TrainConfig(env="half_cheetah", skills=4, disc=disc, sac=SACConfig(hidden=(32,)))
  features = FeatureSpec.resolve(disc, _env_info(5, 3)["obs_names"])
  agent = DIAYNAgent(5, 3, 4, features, -np.ones(3), np.ones(3), cfg.sac, disc, "cpu")
  for _ in range(1000):
    agent.discriminator.observe(torch.randn(64, 5) * 0.02 + 3.0, torch.full((64,), 1 / 64))
  path = write_bundle(agent, _env_info(5, 3), cfg, {}, tmp_path / "n.skills")
  obs = torch.randn(16, 5) * 0.02 + 3.0
  with torch.no_grad():
    logits = agent.discriminator(obs)
    loaded = FrozenSkills.load(path, "cpu").discriminator(obs)
  assert float(agent.discriminator.feature_var.max()) < 1e-3  # far from the identity's 1
  assert np.abs(SkillLibrary.load(path).skill_logits(obs.numpy()) - logits.numpy()).max() <= 1e-4
  assert torch.allclose(loaded, logits, atol=1e-6)


def _stub_onnx(module, args, inputs, outputs, path, meta):
  path.write_bytes(b"onnx")  # the weights file is what these tests read; the ONNX export takes seconds


def test_weights_safetensors_is_the_same_bytes_for_the_same_networks(untrained, tmp_path, monkeypatch):
  """safetensors writes its metadata map in hash order, which changed between exports of one checkpoint (and
  between calls in one process): the bytes, and their sha256 in the manifest, differed."""
  from safetensors import safe_open

  import diayn_warp.bundle.writer as export_module

  agent, _ = untrained
  monkeypatch.setattr(export_module, "export_onnx", _stub_onnx)
  cfg = TrainConfig(env="half_cheetah", skills=50)
  written = [
    (write_bundle(agent, _env_info(17, 6), cfg, {}, tmp_path / f"{i}.skills") / "weights.safetensors").read_bytes()
    for i in range(8)
  ]
  assert all(raw == written[0] for raw in written)
  size = int.from_bytes(written[0][:8], "little")
  assert list(json.loads(written[0][8 : 8 + size])["__metadata__"]) == ["format", "schema"]  # sorted, as written
  with safe_open(str(tmp_path / "0.skills" / "weights.safetensors"), framework="numpy") as f:
    assert f.metadata() == {"format": "pt", "schema": "diayn-warp.skills"}
    assert np.array_equal(f.get_tensor("actor.mean.weight"), agent.actor.mean.weight.detach().numpy())


def test_the_manifest_states_the_models_input_and_output_dtypes_and_the_reader_holds_the_models_to_them(
  untrained, tmp_path
):
  """Another language needs them to build its tensors (float32 observations, int64 skills)."""
  import onnx

  _, path = untrained
  manifest = json.loads((path / "manifest.json").read_text())
  assert manifest["policy"]["dtypes"] == {
    "obs": "float32",
    "skill": "int64",
    "action": "float32",
    "mean": "float32",
    "log_std": "float32",
  }
  assert manifest["discriminator"]["dtypes"] == {"features": "float32", "logits": "float32"}
  for name, model in (
    ("policy.onnx", onnx.load(str(path / "policy.onnx"))),
    ("discriminator.onnx", onnx.load(str(path / "discriminator.onnx"))),
  ):
    stated = manifest["policy" if name == "policy.onnx" else "discriminator"]["dtypes"]
    for value in (*model.graph.input, *model.graph.output):
      assert onnx.helper.tensor_dtype_to_np_dtype(value.type.tensor_type.elem_type).name == stated[value.name]
  edited = hostile.edited_manifest(
    path, tmp_path / "int32.skills", lambda m: m["policy"]["dtypes"].update(skill="int32")
  )
  with pytest.raises(
    BundleError, match=r"^manifest.json: policy.dtypes must be \{'obs': 'float32', 'skill': 'int64', "
  ):
    SkillLibrary.load(edited)
  retyped = hostile.copy(path, tmp_path / "double.skills")
  model = onnx.load(str(retyped / "discriminator.onnx"))
  model.graph.output[0].type.tensor_type.elem_type = onnx.TensorProto.DOUBLE
  onnx.save(model, str(retyped / "discriminator.onnx"))
  with pytest.raises(
    BundleError, match=r"^discriminator.onnx: output 'logits' is float64, where a bundle's is float32; export"
  ):
    SkillLibrary.load(hostile.rehash(retyped, "discriminator.onnx"))


def test_an_export_never_replaces_a_folder_or_zip_holding_anything_but_a_bundles_files(trained, tmp_path, capsys):
  """`export RUN --out mine.skills` onto a folder with a manifest.json and the user's own files exited 0, and the
  other files were gone. What an export replaces is exactly a bundle it wrote; the rest is refused, left as it was."""
  from diayn_warp.cli import main

  result, bundle = trained
  theirs = tmp_path / "mine.skills"
  theirs.mkdir()
  (theirs / "manifest.json").write_text('{"mine": true}')
  (theirs / "notes.txt").write_text("my notes")
  beside = hostile.copy(bundle, tmp_path / "beside.skills")
  (beside / "README.md").write_text("read me")
  (beside / "plots").mkdir()
  foreign = hostile.copy(bundle, tmp_path / "foreign.skills")
  (foreign / "manifest.json").write_text('{"schema": "someone-else"}')
  linked = tmp_path / "link.skills"
  linked.symlink_to(bundle)
  zipped = tmp_path / "extra.skills.zip"
  with zipfile.ZipFile(zipped, "w") as zf:
    for f in sorted(bundle.iterdir()):
      zf.write(f, arcname=f.name)
    zf.writestr("thesis.pdf", "mine")
  refused = {
    theirs: (
      "holds notes.txt besides a bundle's files (manifest.json, policy.onnx, discriminator.onnx, "
      "weights.safetensors), and an export replaces it whole; remove it or choose another path"
    ),
    beside: "holds README.md, plots besides a bundle's files",
    foreign: "has a manifest.json that is not a diayn-warp.skills bundle's; remove it",
    linked: "is a symbolic link; pass the bundle's own path; remove it",
    zipped: "holds thesis.pdf besides a bundle's members",
  }
  before = hostile.tree(tmp_path)
  for out, message in refused.items():
    assert main(["export", str(result.run_dir), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"diayn-warp: error: --out {out}: {message}") and err.count("\n") == 1, err
  assert hostile.tree(tmp_path) == before
  # A bundle as an export wrote it, in either form, is replaced (and only its own files removed).
  for out in (hostile.copy(bundle, tmp_path / "ours.skills"), tmp_path / "ours.skills.zip"):
    assert main(["export", str(result.run_dir), "--out", str(out)]) == 0
    assert main(["export", str(result.run_dir), "--out", str(out)]) == 0
    assert SkillLibrary.load(out).num_skills == 4


def test_a_killed_exports_staging_folder_is_removed_by_the_next_export_and_a_live_ones_is_not(trained, tmp_path):
  """A kill during an export left `.export-*` beside the bundle for good."""
  import fcntl

  from diayn_warp.bundle import export

  result, _ = trained

  def staging(name, files=("policy.onnx",)):
    folder = tmp_path / name
    (folder / "bundle").mkdir(parents=True)
    (folder / ".lock").write_text("")
    for f in files:
      (folder / "bundle" / f).write_bytes(b"x")
    return folder

  stale = staging(".export-abc_1234")
  live = staging(".export-live5678")
  theirs = staging(".export-notes123", files=("notes.txt",))  # the name, not the layout
  named = tmp_path / ".export-photos"  # not tempfile's 8 characters
  named.mkdir()
  with open(live / ".lock") as held:
    fcntl.flock(held, fcntl.LOCK_EX)  # as the export that made it holds it
    export(result.run_dir, tmp_path / "new.skills")
    assert sorted(p.name for p in tmp_path.iterdir()) == [
      ".export-live5678",
      ".export-notes123",
      ".export-photos",
      "new.skills",
    ]
  assert not stale.exists() and live.is_dir() and (theirs / "bundle" / "notes.txt").exists() and named.is_dir()


def test_an_export_onto_a_full_disk_names_the_bundle_it_was_writing(trained, tmp_path, capsys):
  """A write past the disk's room (here: past RLIMIT_FSIZE, which fails the same writes with EFBIG) named no path,
  or was a traceback from the serialiser; the staging folder is removed and an old bundle kept."""
  import resource
  import signal

  from diayn_warp.cli import main

  result, bundle = trained
  old = hostile.copy(bundle, tmp_path / "kept.skills")
  before = sorted(p.name for p in tmp_path.iterdir())
  soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
  previous = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # else the kernel stops the process
  try:
    for out in (tmp_path / "full.skills", tmp_path / "full.skills.zip", old):
      resource.setrlimit(resource.RLIMIT_FSIZE, (16 * 1024, hard))
      try:
        code = main(["export", str(result.run_dir), "--out", str(out)])
      finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
      assert code == 2
      assert capsys.readouterr().err == (
        f"diayn-warp: error: cannot use {out}: file too large; raise the file size limit "
        "(ulimit -f), or choose a path on another disk\n"
      )
  finally:
    signal.signal(signal.SIGXFSZ, previous)
  assert sorted(p.name for p in tmp_path.iterdir()) == before and SkillLibrary.load(old).num_skills == 4


def test_a_policy_trained_with_normalized_observations_exports_its_statistics(tmp_path):
  """--sac.normalize-obs: the actor standardizes s by running statistics; the ONNX graph and the
  numpy check of skill_library (run at export) apply the same frozen statistics."""
  torch.manual_seed(2)
  info = _env_info(5, 3)
  cfg = TrainConfig(env="half_cheetah", skills=4, sac=SACConfig(normalize_obs=True))
  agent = DIAYNAgent(
    5,
    3,
    4,
    FeatureSpec.resolve(cfg.disc, info["obs_names"]),
    -np.ones(3),
    np.ones(3),
    cfg.sac,
    DiscriminatorConfig(),
    "cpu",
  )
  # Observations of x-y-like scale: the first step's statistics are taken whole, later ones move slowly.
  first = torch.randn(256, 5) * torch.tensor([50.0, 20.0, 1.0, 1.0, 0.1]) + 10.0
  agent.actor.observe(first)
  torch.testing.assert_close(agent.actor.obs_mean, first.mean(0))
  torch.testing.assert_close(agent.actor.obs_var, first.var(0, unbiased=False))
  agent.actor.observe(torch.zeros(256, 5))
  torch.testing.assert_close(agent.actor.obs_mean, first.mean(0) * (1 - agent.actor.STATS_RATE))
  obs, skill = first[:64], torch.arange(64) % 4
  x = policy_input(obs, skill, 4)
  standardized = (obs - agent.actor.obs_mean) / torch.sqrt(agent.actor.obs_var + agent.actor.VAR_EPS)
  torch.testing.assert_close(agent.actor.standardize(x)[:, :5], standardized)
  lib = SkillLibrary.load(write_bundle(agent, info, cfg, {}, tmp_path / "normalized.skills"))
  with torch.no_grad():
    expected = agent.actor.deterministic(x).numpy()
  assert np.abs(lib.act(obs.numpy(), skill.numpy()) - expected).max() <= 1e-5
