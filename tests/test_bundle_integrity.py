"""What a bundle's sha256s cannot show: external data, weights that are another network or not finite, sizes and
dims past their limits, files that are not files; and the library's inputs that are not real, finite numbers."""

import os
import re
import subprocess
import sys

import pytest

from skill_library import BundleError, SkillLibrary
from tests import hostile


def test_a_policy_with_external_data_is_refused_even_though_its_hash_matches(trained, tmp_path):
  """It loaded, and an overwritten policy.data changed every action while `verify` said every file matched."""
  bundle = hostile.external_data(trained[1], tmp_path / "ext.skills")
  with pytest.raises(BundleError, match=r"^policy.onnx: keeps tensor '[\w.]+' in an external file; a bundle's models are "
                                        r"self-contained, so that their sha256s cover every weight: export the bundle again"):
    SkillLibrary.load(bundle)
  (bundle / "policy.data").write_bytes(bytes(len((bundle / "policy.data").read_bytes())))
  with pytest.raises(BundleError, match="in an external file"):
    SkillLibrary.load(bundle)


def test_absurd_dims_are_refused_before_anything_is_allocated(trained, tmp_path):
  """obs_dim 2**40 in a manifest the models agree with allocated a [1, 2**40] float32 buffer at load (a MemoryError
  traceback; verify=False skips the models' facts, as a consistent bundle would pass them)."""
  bundle = hostile.absurd_obs_dim(trained[1], tmp_path / "wide.skills")
  with pytest.raises(BundleError, match=r"^manifest.json: observation.dim must be an integer in \[1, 65536\] "
                                        r"\(got 1099511627776\); export"):
    SkillLibrary.load(bundle, verify=False)


def test_a_weights_file_past_the_size_limit_is_refused_before_it_is_read(trained, tmp_path, monkeypatch):
  """A folder bundle's files are held to the limits of a zip's members: a multi-GB weights file was read whole to
  be hashed. The file here is sparse (600 MiB that take no disk); reading it is what the check must not do."""
  import builtins

  bundle = hostile.huge_weights(trained[1], tmp_path / "huge.skills")
  opened = []
  real_open = builtins.open
  monkeypatch.setattr(builtins, "open", lambda file, *a, **k: opened.append(str(file)) or real_open(file, *a, **k))
  with pytest.raises(BundleError, match=r"^weights.safetensors: is 629145600 bytes, over the 536870912 limit of a bundle file$"):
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
