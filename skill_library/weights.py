"""weights.safetensors as a numpy forward pass, to check that it and the ONNX models are one network.

A bundle ships its policy twice: policy.onnx, which onnxruntime runs, and the actor in
weights.safetensors, which torch users (best-skill, finetune) rebuild. The sha256s show that neither
changed since export, not that they agree; `check_weights` runs both on the same inputs.
"""

from __future__ import annotations

import math
import pathlib
import re
from collections.abc import Callable

import numpy as np

from skill_library.bundle import _FIX, BundleError, first_line

# float32 onnxruntime against a float64 numpy pass: rounding stays near 1e-6 of the values; another
# network (a changed weight, another checkpoint's file) is off by far more.
TOLERANCE = 1e-4
_ROWS = 32  # inputs the check runs: skills 0..31 (cycled where K < 32), each with its own observation


def read_weights(folder: pathlib.Path) -> dict[str, np.ndarray]:
  """The tensors of weights.safetensors (check_files bounded its size), every floating one finite."""
  from safetensors.numpy import load_file

  try:
    weights = load_file(str(folder / "weights.safetensors"))
  except Exception as exc:  # safetensors' own error type, or numpy's for a dtype it has no name for
    raise BundleError(f"weights.safetensors: not a readable safetensors file ({first_line(exc)}); {_FIX}") from None
  for name in sorted(weights):
    tensor = weights[name]
    if tensor.dtype.kind == "f" and not np.isfinite(tensor).all():
      raise BundleError(f"weights.safetensors: tensor {name!r} holds NaN or infinite values; {_FIX}")
  return weights


def _layers(weights: dict[str, np.ndarray], prefix: str) -> list[tuple[str, np.ndarray, np.ndarray]]:
  """The Linear layers `prefix.I.weight` / `.bias` of an nn.Sequential, in order: (name, weight, bias)."""
  pattern = re.compile(re.escape(prefix) + r"\.(\d+)\.weight")
  found = sorted((int(m.group(1)), key) for key in weights if (m := pattern.fullmatch(key)))
  if not found:
    raise BundleError(f"weights.safetensors: no {prefix}.*.weight tensors; {_FIX}")
  return [(key, weights[key], _tensor(weights, key.removesuffix("weight") + "bias")) for _, key in found]


def _tensor(weights: dict[str, np.ndarray], key: str) -> np.ndarray:
  if key not in weights:
    raise BundleError(f"weights.safetensors: no tensor {key!r}; {_FIX}")
  return weights[key]


def _standardized(weights: dict[str, np.ndarray], prefix: str, x: np.ndarray, what: str, items: str) -> np.ndarray:
  """x standardized by the running statistics PREFIX_mean / PREFIX_var a network was trained with
  (networks.Actor.standardize, networks.Discriminator.forward); x as it is without them."""
  if f"{prefix}_mean" not in weights:
    return x
  mean, var = _tensor(weights, f"{prefix}_mean"), _tensor(weights, f"{prefix}_var")
  if mean.shape != (x.shape[1],) or var.shape != (x.shape[1],):
    raise BundleError(
      f"weights.safetensors: the {what} statistics have shapes {list(mean.shape)} and "
      f"{list(var.shape)}, not the {x.shape[1]} {items} the manifest states; {_FIX}"
    )
  return (x - mean) / np.sqrt(var.astype(np.float64) + 1e-8)


def _linear(name: str, weight: np.ndarray, bias: np.ndarray, x: np.ndarray) -> np.ndarray:
  if weight.ndim != 2 or weight.shape[1] != x.shape[1] or bias.shape != (weight.shape[0],):
    raise BundleError(
      f"weights.safetensors: {name} has shape {list(weight.shape)} (bias {list(bias.shape)}), which "
      f"does not take the {x.shape[1]} inputs the manifest implies; {_FIX}"
    )
  return x @ weight.T.astype(np.float64) + bias


def _clip_bound(manifest: dict, columns: list[int] | None = None) -> np.ndarray | None:
  """The env's observation clip, as the models apply it first (None: none stated)."""
  clip = manifest["observation"].get("clip")
  if clip is None:
    return None
  bound = np.array([math.inf if c is None else c for c in clip], dtype=np.float64)
  return bound if columns is None else bound[columns]


def policy(weights: dict[str, np.ndarray], manifest: dict, obs: np.ndarray, skill: np.ndarray) -> dict[str, np.ndarray]:
  """What policy.onnx computes (export.PolicyGraph), from the actor's tensors: action, mean and, where the manifest's
  training config states the log-std range, log_std."""
  obs = obs.astype(np.float64)
  bound = _clip_bound(manifest)
  if bound is not None:
    obs = np.clip(obs, -bound, bound)
  obs_dim, k = manifest["observation"]["dim"], manifest["skills"]["count"]
  obs = _standardized(weights, "actor.obs", obs, "policy's observation", "observations")  # sac.normalize_obs
  (name, weight, bias), *rest = _layers(weights, "actor.trunk")
  if weight.ndim != 2 or weight.shape[1] != obs_dim + k:
    raise BundleError(
      f"weights.safetensors: {name} has shape {list(weight.shape)}, but the policy's input is "
      f"{obs_dim} observations and {k} skills wide; {_FIX}"
    )
  # The skill's one-hot column of the first layer, as the ONNX graph's skill table holds it.
  h = np.maximum(_linear(name, weight[:, :obs_dim], bias, obs) + weight[:, obs_dim + skill].T, 0.0)
  for name, weight, bias in rest:
    h = np.maximum(_linear(name, weight, bias, h), 0.0)
  mean, raw = (
    _linear(f"actor.{head}.weight", _tensor(weights, f"actor.{head}.weight"), _tensor(weights, f"actor.{head}.bias"), h)
    for head in ("mean", "log_std")
  )
  low, high = (np.asarray(manifest["action"][end], dtype=np.float64) for end in ("low", "high"))
  out = {"action": np.tanh(mean) * (high - low) / 2 + (high + low) / 2, "mean": mean}
  sac = manifest["training"]["config"].get("sac")
  ends = [sac.get(key) for key in ("log_std_min", "log_std_max")] if isinstance(sac, dict) else []
  if len(ends) == 2 and all(isinstance(e, (int, float)) and not isinstance(e, bool) and math.isfinite(e) for e in ends):
    half = 0.5 * (ends[1] - ends[0])  # Actor.squash_log_std
    out["log_std"] = np.tanh(raw) * half + (ends[0] + half)
  return out


def discriminator(weights: dict[str, np.ndarray], manifest: dict, features: np.ndarray) -> np.ndarray:
  """What discriminator.onnx computes (export.DiscriminatorGraph): logits."""
  spec = manifest["discriminator"]["input"]
  h = features.astype(np.float64)
  columns = spec.get("indices") if spec["kind"] == "indices" else None
  bound = None if spec["kind"] == "xy" else _clip_bound(manifest, columns)
  if bound is not None:
    h = np.clip(h, -bound, bound)
  h = _standardized(weights, "discriminator.feature", h, "discriminator's feature", "features")  # disc.normalize
  *hidden, last = _layers(weights, "discriminator.net")
  for name, weight, bias in hidden:
    h = np.maximum(_linear(name, weight, bias, h), 0.0)
  logits = _linear(*last, h)
  if logits.shape[1] != manifest["skills"]["count"]:
    raise BundleError(
      f"weights.safetensors: {last[0]} gives {logits.shape[1]} logits for the manifest's "
      f"{manifest['skills']['count']} skills; {_FIX}"
    )
  return logits


def _compare(model: str, output: str, got: np.ndarray, want: np.ndarray) -> None:
  if not np.isfinite(got).all():
    raise BundleError(
      f"{model}: its {output} is not finite for finite inputs, where weights.safetensors gives finite values; {_FIX}"
    )
  gap = np.abs(got.astype(np.float64) - want)
  if not (gap <= TOLERANCE * (1 + np.abs(want))).all():
    raise BundleError(
      f"{model} and weights.safetensors are different networks: their {output} differ by up to "
      f"{gap.max():.3g} on the same inputs; {_FIX}"
    )


def check_weights(folder: pathlib.Path, manifest: dict, run_policy: Callable, run_discriminator: Callable) -> None:
  """weights.safetensors finite, and its actor and discriminator computing what the ONNX models do on the same
  inputs. run_policy(obs, skill) -> {output: array}, run_discriminator(features) -> logits: the ONNX models."""
  weights = read_weights(folder)
  rng = np.random.default_rng(0)
  obs_dim, k = manifest["observation"]["dim"], manifest["skills"]["count"]
  obs = (2 * rng.standard_normal((_ROWS, obs_dim))).astype(np.float32)
  skill = np.arange(_ROWS, dtype=np.int64) % k
  want = policy(weights, manifest, obs, skill)
  got = run_policy(obs, skill)
  for output in want:
    _compare("policy.onnx", output, got[output], want[output])
  spec = manifest["discriminator"]["input"]
  if spec["kind"] == "xy":
    features = (2 * rng.standard_normal((_ROWS, 2))).astype(np.float32)
  else:
    features = obs[:, spec["indices"]] if spec["kind"] == "indices" else obs
  _compare("discriminator.onnx", "logits", run_discriminator(features), discriminator(weights, manifest, features))
