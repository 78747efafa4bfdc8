"""The ONNX side of a skill bundle: the policy and discriminator as exportable modules, and their export.

Both graphs clip observation entries as the env did, so a caller that computes observations from
MuJoCo state gets what the trained networks saw. `export_onnx` writes a scrubbed, checked model.
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import pathlib
import re
import warnings

import onnx
import torch
from torch import nn

from diayn_warp.diayn.agent import DIAYNAgent
from skill_library import schema

_ABS_PATH = re.compile(rb"(/(home|root|tmp|usr|work|opt|Users|private)/|site-packages|[A-Za-z]:\\\\)")


def _bounds(clip: list[float | None]) -> torch.Tensor | None:
  """A [dim] float32 tensor of bounds (inf where none), or None where no entry is clipped."""
  if all(c is None for c in clip):
    return None
  return torch.tensor([float("inf") if c is None else float(c) for c in clip], dtype=torch.float32)


class _Clamp(nn.Module):
  """clamp(x, -bound, bound) per column, as the env's observe kernel applies it (Max and Min in the graph)."""

  def __init__(self, bound: torch.Tensor):
    super().__init__()
    self.register_buffer("bound", bound)

  def forward(self, x: torch.Tensor) -> torch.Tensor:
    return torch.minimum(torch.maximum(x, -self.bound), self.bound)


class DiscriminatorGraph(nn.Module):
  """features -> logits, clipping observation features as the env did before the discriminator saw them."""

  def __init__(self, agent: DIAYNAgent, clip: list[float | None]):
    super().__init__()
    feat = agent.features
    bound = None if feat.kind == "xy" else _bounds([clip[i] for i in (feat.indices or range(agent.obs_dim))])
    self.clamp = _Clamp(bound) if bound is not None else nn.Identity()
    self.discriminator = agent.discriminator

  def forward(self, features: torch.Tensor) -> torch.Tensor:
    return self.discriminator(self.clamp(features))


class PolicyGraph(nn.Module):
  """(obs, skill) -> deterministic action, plus the Gaussian's pre-tanh mean and log-std.

  Observation entries the env clips (hopper's velocities, ant's contact forces) are clipped first,
  so a caller that computes the observation from MuJoCo state gets the action the trained policy
  would take.

  The first layer's one-hot columns are folded into a [K, H] table that the skill indexes
  (obs @ W_obs + table[z] equals concat(obs, one_hot(z)) @ W + b), which removes the one-hot
  ops and a third of the first layer's work from the graph.
  """

  def __init__(self, agent: DIAYNAgent, clip: list[float | None] | None = None):
    super().__init__()
    actor, obs_dim = agent.actor, agent.obs_dim
    bound = _bounds(clip or [None] * obs_dim)
    self.clamp = _Clamp(bound) if bound is not None else nn.Identity()
    self.standardize = bool(actor.normalize_obs)  # the actor's running statistics, frozen into the graph
    if self.standardize:
      self.register_buffer("obs_mean", actor.obs_mean.detach().clone())
      self.register_buffer("obs_inv_std", torch.rsqrt(actor.obs_var + actor.VAR_EPS).detach().clone())
    first = actor.trunk[0]
    self.obs_layer = nn.Linear(obs_dim, first.out_features, bias=False)
    with torch.no_grad():
      self.obs_layer.weight.copy_(first.weight[:, :obs_dim])
    self.register_buffer("skill_table", (first.weight[:, obs_dim:].T + first.bias).detach().clone())
    self.rest = actor.trunk[1:]
    self.actor = actor  # for its heads; the trunk's first layer is replaced above
    # Symmetric unit bounds (most envs) need no rescaling: two graph nodes fewer per call.
    self.rescale = not (bool((actor.action_scale == 1).all()) and bool((actor.action_bias == 0).all()))

  def forward(self, obs: torch.Tensor, skill: torch.Tensor):
    # addmm exports as one Gemm whose C input is the skill's row (no separate Add node)
    obs = self.clamp(obs)
    if self.standardize:
      obs = (obs - self.obs_mean) * self.obs_inv_std
    first = torch.addmm(nn.functional.embedding(skill, self.skill_table), obs, self.obs_layer.weight.T)
    mean, log_std = self.actor.heads(self.rest(first))
    action = torch.tanh(mean)
    if self.rescale:
      action = action * self.actor.action_scale + self.actor.action_bias
    return action, mean, log_std


def export_onnx(module: nn.Module, args: tuple, inputs: list[str], outputs: list[str], path: pathlib.Path, meta: dict):
  """Export to an in-memory model (the exporter's own writes would fail in its own words on a full disk), scrub
  it, and write it to `path`."""
  batch = torch.export.Dim("batch", min=1)
  # The exporter narrates its passes on stdout/stderr and through logging; keep the CLI quiet.
  quiet = [logging.getLogger(name) for name in ("onnxscript", "onnx_ir", "torch.onnx")]
  levels = [q.level for q in quiet]
  for q in quiet:
    q.setLevel(logging.ERROR)
  with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
    warnings.simplefilter("ignore")
    program = torch.onnx.export(
      module.eval(),
      args,
      None,
      input_names=inputs,
      output_names=outputs,
      dynamic_shapes={name: {0: batch} for name in inputs},
      opset_version=schema.OPSET,
      dynamo=True,
    )
  for q, level in zip(quiet, levels):
    q.setLevel(level)
  model = program.model_proto
  _scrub(model)
  model.ir_version = min(model.ir_version, schema.IR_VERSION)
  for key, value in meta.items():
    model.metadata_props.add(key=key, value=json.dumps(value))
  onnx.checker.check_model(model, full_check=True)
  raw = model.SerializeToString()
  if _ABS_PATH.search(raw):
    raise RuntimeError(f"{path.name}: a local file path survived scrubbing; refusing to write it")
  path.write_bytes(raw)


def _scrub(model: onnx.ModelProto) -> None:
  """Drop exporter debug info (stack traces, source paths, node names of the python module)."""
  del model.metadata_props[:]
  model.doc_string = ""
  model.producer_name, model.producer_version = "diayn-warp", ""

  def graph(g):
    g.doc_string = ""
    del g.metadata_props[:]
    for v in (*g.input, *g.output, *g.value_info):
      v.doc_string = ""
      del v.metadata_props[:]
    for init in g.initializer:
      del init.metadata_props[:]
    for node in g.node:
      node.doc_string = ""
      del node.metadata_props[:]
      for attr in node.attribute:
        if attr.g.node:
          graph(attr.g)
        for sub in attr.graphs:
          graph(sub)

  graph(model.graph)
  for fn in model.functions:
    fn.doc_string = ""
    del fn.metadata_props[:]
    for node in fn.node:
      node.doc_string = ""
      del node.metadata_props[:]
