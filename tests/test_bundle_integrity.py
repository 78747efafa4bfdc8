"""What a bundle's sha256s cannot show: external data, weights that are another network or not finite, sizes and
dims past their limits, files that are not files; and the library's inputs that are not real, finite numbers."""

import os
import re
import subprocess
import sys

import numpy as np
import pytest

from skill_library import BundleError, SkillLibrary
from skill_library.cli import main as skill_cli
from tests import hostile


def test_a_policy_with_external_data_is_refused_even_though_its_hash_matches(trained, tmp_path):
  """It loaded, and an overwritten policy.data changed every action while `verify` said every file matched."""
  bundle = hostile.external_data(trained[1], tmp_path / "ext.skills")
  with pytest.raises(
    BundleError,
    match=r"^policy.onnx: keeps tensor '[\w.]+' in an external file; a bundle's models are "
    r"self-contained, so that their sha256s cover every weight: export the bundle again",
  ):
    SkillLibrary.load(bundle)
  (bundle / "policy.data").write_bytes(bytes(len((bundle / "policy.data").read_bytes())))
  with pytest.raises(BundleError, match="in an external file"):
    SkillLibrary.load(bundle)


@pytest.mark.parametrize(
  "make, message",
  [
    (hostile.nan_weights, r"^weights.safetensors: tensor 'actor.mean.bias' holds NaN or infinite values; export"),
    (
      hostile.other_policy_weights,
      r"^policy.onnx and weights.safetensors are different networks: their action differ by "
      r"up to [\d.e-]+ on the same inputs; export the bundle again",
    ),
    (
      hostile.other_discriminator_weights,
      r"^discriminator.onnx and weights.safetensors are different networks: their "
      r"logits differ",
    ),
  ],
)
def test_weights_that_are_not_the_onnx_models_network_are_refused(trained, tmp_path, make, message):
  """best-skill and finetune read weights.safetensors, onnxruntime the ONNX models: a bundle whose two disagree (or
  whose weights are NaN) passed verify, acted with one network and was ranked with the other."""
  bundle = make(trained[1], tmp_path / "w.skills")
  with pytest.raises(BundleError, match=message):
    SkillLibrary.load(bundle)
  lib = SkillLibrary.load(bundle, verify=False)
  with pytest.raises(BundleError, match=message):
    lib.verify()


def test_the_weights_check_follows_the_models_clip_feature_kinds_and_log_std_range(trained, tmp_path):
  """The numpy pass is the ONNX graph's: a bundle as exported passes, whatever its clip, features and log-std range."""
  import torch

  from diayn_warp.bundle import write_bundle
  from diayn_warp.diayn import DIAYNAgent, DiscriminatorConfig, FeatureSpec, SACConfig
  from diayn_warp.train import TrainConfig
  from tests.run_configs import bundle_env_info

  torch.manual_seed(3)
  info = {
    **bundle_env_info(6, 3),
    "obs_clip": [None, 1.0, None, 0.5, None, 2.0],
    "action_low": [-0.4, 0.0, -2.0],
    "action_high": [0.4, 1.0, 2.0],
  }
  for disc in (
    DiscriminatorConfig(input="indices", indices=(1, 3), hidden=(16,)),
    DiscriminatorConfig(input="xy", hidden=(8, 8)),
  ):
    cfg = TrainConfig(
      env="half_cheetah", skills=5, sac=SACConfig(hidden=(16, 16), log_std_min=-3.0, log_std_max=1.0), disc=disc
    )
    agent = DIAYNAgent(
      6,
      3,
      5,
      FeatureSpec.resolve(disc, info["obs_names"]),
      np.array(info["action_low"]),
      np.array(info["action_high"]),
      cfg.sac,
      disc,
      "cpu",
    )
    with torch.no_grad():
      for p in agent.parameters():
        p.mul_(4)  # saturated tanh and clipped inputs, where a wrong clip or range would show
    lib = SkillLibrary.load(write_bundle(agent, info, cfg, {}, tmp_path / f"{disc.input}.skills"))
    lib.verify()


def test_absurd_dims_are_refused_before_anything_is_allocated(trained, tmp_path):
  """obs_dim 2**40 in a manifest the models agree with allocated a [1, 2**40] float32 buffer at load (a MemoryError
  traceback; verify=False skips the models' facts, as a consistent bundle would pass them)."""
  bundle = hostile.absurd_obs_dim(trained[1], tmp_path / "wide.skills")
  with pytest.raises(
    BundleError,
    match=r"^manifest.json: observation.dim must be an integer in \[1, 65536\] "
    r"\(got 1099511627776\); export",
  ):
    SkillLibrary.load(bundle, verify=False)


def test_a_weights_file_past_the_size_limit_is_refused_before_it_is_read(trained, tmp_path, monkeypatch):
  """A folder bundle's files are held to the limits of a zip's members: a multi-GB weights file was read whole to
  be hashed. The file here is sparse (600 MiB that take no disk); reading it is what the check must not do."""
  import builtins

  bundle = hostile.huge_weights(trained[1], tmp_path / "huge.skills")
  opened = []
  real_open = builtins.open
  monkeypatch.setattr(builtins, "open", lambda file, *a, **k: opened.append(str(file)) or real_open(file, *a, **k))
  with pytest.raises(
    BundleError, match=r"^weights.safetensors: is 629145600 bytes, over the 536870912 limit of a bundle file$"
  ):
    SkillLibrary.load(bundle)
  assert not any(name.endswith("weights.safetensors") for name in opened)


def test_a_bundle_that_is_not_a_file_or_a_folder_is_refused_without_reading_it(trained, tmp_path):
  """`verify /dev/zero` read forever and a FIFO blocked forever (run in a child, so that the old behaviour fails on
  its timeout instead of hanging the tests); a FIFO in place of a bundle's file is named as such."""
  os.mkfifo(tmp_path / "pipe.skills.zip")
  code = "import sys; from skill_library.cli import main; sys.exit(main(sys.argv[1:]))"
  for path, kind in (("/dev/zero", "a character device"), (str(tmp_path / "pipe.skills.zip"), "a named pipe")):
    proc = subprocess.run([sys.executable, "-c", code, "verify", path], capture_output=True, text=True, timeout=60)
    message = f"skill-library: error: {path}: is {kind}; a bundle is a NAME.skills folder or a NAME.skills.zip file\n"
    assert (proc.returncode, proc.stderr) == (2, message)
  for name in ("manifest.json", "weights.safetensors"):
    bundle = hostile.fifo_in_place_of(trained[1], tmp_path / f"{name}.skills", name)
    with pytest.raises(BundleError, match=f"^{re.escape(name)}: is a named pipe, not a regular file; export"):
      SkillLibrary.load(bundle)


def test_an_npy_whose_header_declares_a_huge_shape_is_refused_before_numpy_allocates_it(trained, tmp_path, capsys):
  """np.load allocated what the header declared: a MemoryError traceback for (2**40, 4), 4 GiB for (2**28, 4)."""
  for shape in ((2**40, 4), (2**28, 4), (2**62, 4)):
    path = hostile.npy_declaring(tmp_path / "huge.npy", shape)
    assert skill_cli(["run", str(trained[1]), "--skill", "0", "--obs", str(path)]) == 2
    err = capsys.readouterr().err
    declared = np.prod(shape, dtype=object) * 4
    assert err == (
      f"skill-library: error: {path}: its header declares shape {shape} of float32 ({declared:,} bytes), "
      "but the file holds 64 bytes of data; save it again with numpy.save\n"
    )
  os.mkfifo(tmp_path / "pipe.npy")
  assert skill_cli(["run", str(trained[1]), "--skill", "0", "--obs", str(tmp_path / "pipe.npy")]) == 2
  assert capsys.readouterr().err == (
    f"skill-library: error: {tmp_path / 'pipe.npy'}: is a named pipe; pass a .npy file (save one with numpy.save)\n"
  )


@pytest.mark.parametrize(
  "value, error, message",
  [
    (np.array([0.0, np.nan, 0.0, 0.0]), ValueError, r"must be finite \(entry \(1,\) is nan\)$"),
    ([[0.0, 0.0, -np.inf, 0.0]], ValueError, r"must be finite \(entry \(0, 2\) is -inf\)$"),
    (
      [0.0, 1e39, 0.0, 0.0],
      ValueError,
      r"must fit float32, which the (policy|discriminator) reads \(entry \(1,\) is 1e\+39",
    ),
    (np.array([1 + 2j, 0, 0, 0]), TypeError, r"must be real numbers \(got ndarray of dtype complex128\)$"),
    (np.array(["1", "2", "3", "4"]), TypeError, r"must be real numbers \(got ndarray of dtype <U1\)$"),
    ("1234", TypeError, r"must be real numbers \(got str of dtype <U4\)$"),
    ([0.0, None, 0.0, 0.0], TypeError, r"must be real numbers \(got list of dtype object\)$"),
  ],
)
def test_the_librarys_inputs_must_be_real_finite_numbers_and_errors_name_the_argument(trained, value, error, message):
  """act ran NaN to NaN actions, parsed strings and dropped imaginary parts (with a ComplexWarning); skill_logits
  and infer_skill alike. Each call names its own argument; the batch-1 fast path of act checks too."""
  lib = SkillLibrary.load(trained[1])
  calls = {
    "obs": [
      lambda v: lib.act(v, 1),
      lambda v: lib.act(v, np.array([1])),
      lambda v: lib.sample(v, 2, rng=0),
      lambda v: lib.features(obs=v),
    ],
    "features": [lib.skill_logits, lib.skill_posterior],
    "trajectory": [lib.infer_skill],
  }
  for name, functions in calls.items():
    for call in functions:
      with pytest.raises(error, match=f"^{name} {message}"):
        call(value)


def test_integer_skills_of_any_width_are_cast_to_the_policys_int64(trained):
  lib = SkillLibrary.load(trained[1])
  obs = np.random.default_rng(2).standard_normal((4, 4)).astype(np.float32)
  want = lib.act(obs, np.array([0, 1, 2, 3], dtype=np.int64))
  for dtype in (np.int32, np.int16, np.uint8, np.uint32):
    assert np.array_equal(lib.act(obs, np.array([0, 1, 2, 3], dtype=dtype)), want)
    assert np.array_equal(lib.act(obs[1], dtype(1)), want[1])
