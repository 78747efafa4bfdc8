"""Start-up: --help and usage errors answer before torch, warp or mujoco are imported (their time is
a benchmark figure in docs/benchmarks.md, "Start-up", not a timed test)."""

import json
import subprocess
import sys

_PROBE = r"""
import contextlib, io, json, sys
from diayn_warp.cli import main
codes = {}
for argv in (["--help"], ["train", "--help"], ["hrl", "--help"], ["trian"], ["hrl", "--bogus"], ["train", "--steps", "x"],
             ["best-skill"], ["render", "--width", "3.5", "B"]):
  out, err = io.StringIO(), io.StringIO()
  with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
    try:
      code = main(argv)
    except SystemExit as exc:
      code = exc.code
  codes[" ".join(argv)] = [code, len(err.getvalue().strip().splitlines())]
heavy = [name for name in ("torch", "warp", "mujoco", "mujoco_warp", "gymnasium", "onnxruntime") if name in sys.modules]
print(json.dumps({"codes": codes, "heavy": heavy}))
"""


def test_help_and_usage_errors_import_no_torch_warp_or_mujoco():
  proc = subprocess.run([sys.executable, "-c", _PROBE], capture_output=True, text=True, timeout=120)
  assert proc.returncode == 0, proc.stderr
  result = json.loads(proc.stdout.strip().splitlines()[-1])
  assert result["heavy"] == []
  for argv, (code, err_lines) in result["codes"].items():
    if argv.endswith("--help"):
      assert code == 0 and err_lines == 0, argv
    else:
      assert code == 2 and err_lines == 1, (argv, code, err_lines)
