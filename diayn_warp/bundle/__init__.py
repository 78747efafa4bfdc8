"""Skill bundles on the torch side: writing them (`write_bundle`, `export`; bundle/writer.py), their
ONNX graphs (bundle/graphs.py), and loading them back as torch modules (bundle/load.py). The
format's facts live in `skill_library.schema`, which the torch-free reader imports too.

The names below load their submodule on first use, so that loading weights does not import onnx.
"""

import importlib

_WHERE = {
  "DiscriminatorGraph": "graphs",
  "PolicyGraph": "graphs",
  "export_onnx": "graphs",
  "agent_from_state": "load",
  "load_agent_weights": "load",
  "load_prefixed": "load",
  "load_weights": "load",
  "training_config": "load",
  "canonical_safetensors": "writer",
  "check_bundle_out": "writer",
  "export": "writer",
  "obs_clip": "writer",
  "write_bundle": "writer",
}
__all__ = sorted(_WHERE)


def __getattr__(name: str):
  if name not in _WHERE:
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
  return getattr(importlib.import_module(f"{__name__}.{_WHERE[name]}"), name)
