"""SkillLibrary: run a frozen set of DIAYN skills with onnxruntime (no torch, no warp)."""

from __future__ import annotations

import os
import pathlib
import re
import threading
from collections.abc import Callable

import numpy as np
import onnxruntime as ort

from skill_library.bundle import UPGRADE, BundleError, check_files, check_onnx, first_line, open_bundle, read_manifest
from skill_library.weights import check_weights

THREADS_PER_CPU = 4  # onnxruntime starts every thread it is given: a huge count hangs, and past the cores none help


def _is_index(value) -> bool:
  """A Python or numpy integer, not a bool (True would read as skill 1)."""
  return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def real_array(value, name: str, reader: str = "the model") -> np.ndarray:
  """`value` as the float32 array a model reads, refused (naming `name`) unless it holds real, finite numbers
  that float32 holds: a string would be parsed, a complex number lose its imaginary part, and NaN, inf or 1e39
  (inf as float32) give NaN actions."""
  try:
    given = np.asarray(value)
  except ValueError as exc:  # a ragged list
    raise ValueError(f"{name} must be an array of numbers ({first_line(exc)})") from None
  if given.dtype.kind not in "biuf":
    raise TypeError(f"{name} must be real numbers (got {type(value).__name__} of dtype {given.dtype})")
  with np.errstate(over="ignore", invalid="ignore"):
    array = given.astype(np.float32, copy=False)
  finite = np.isfinite(array)
  if not finite.all():
    at = tuple(int(i) for i in np.argwhere(~finite)[0])
    if not np.isfinite(given[at]):
      raise ValueError(f"{name} must be finite (entry {at} is {given[at]})")
    raise ValueError(
      f"{name} must fit float32, which {reader} reads (entry {at} is {given[at]}, beyond "
      f"+-{np.finfo(np.float32).max:.4g})"
    )
  return array


def thread_count_problem(threads) -> str | None:
  """What is wrong with a thread count ("must be ..."), or None: the one rule for the threads argument,
  $SKILL_LIBRARY_THREADS and `skill-library run --threads`."""
  if not _is_index(threads) or threads < 1:
    return "must be an integer >= 1"
  cpus = os.cpu_count() or 1
  if threads > THREADS_PER_CPU * cpus:
    return (
      f"must be at most {THREADS_PER_CPU * cpus}, {THREADS_PER_CPU} x this machine's {cpus} CPUs "
      "(onnxruntime starts every thread it is given; more than the cores only slow it down)"
    )
  return None


def thread_count(threads: int | None) -> int:
  """threads, else $SKILL_LIBRARY_THREADS, else 1: one thread gives the lowest latency for a batch-1
  control loop; batched callers gain from more (docs/skill-library.md)."""
  name = "threads"
  if threads is None:
    raw = os.environ.get("SKILL_LIBRARY_THREADS", "1")
    try:
      threads = int(raw)
    except ValueError:
      raise ValueError(
        f"SKILL_LIBRARY_THREADS={raw!r} is not a thread count; set it to an integer >= 1 or unset it"
      ) from None
    name = "SKILL_LIBRARY_THREADS"
  problem = thread_count_problem(threads)
  if problem:
    raise ValueError(f"{name} {problem} (got {threads!r})")
  return int(threads)


def _session(path: pathlib.Path, threads: int) -> ort.InferenceSession:
  options = ort.SessionOptions()
  options.log_severity_level = 3
  options.intra_op_num_threads = threads
  options.inter_op_num_threads = 1
  try:
    return ort.InferenceSession(str(path), sess_options=options, providers=["CPUExecutionProvider"])
  except Exception as exc:
    text = first_line(exc)
    hint = f"; {UPGRADE}" if re.search(r"IR version|opset", text, re.IGNORECASE) else ""
    raise BundleError(f"{path.name}: onnxruntime cannot load it ({text}){hint}") from None


class _BoundBatchOne:
  """Batch-1 policy calls through preallocated, bound input and output buffers.

  Binding skips onnxruntime's per-call input conversion and output allocation, which is most of
  the cost of a call this small (about 48 -> 31 us on a 2-core EPYC).
  """

  def __init__(self, session: ort.InferenceSession, obs_dim: int, act_dim: int):
    self.obs = np.zeros((1, obs_dim), dtype=np.float32)
    self.skill = np.zeros(1, dtype=np.int64)
    self.outputs = {o.name: np.zeros((1, act_dim), dtype=np.float32) for o in session.get_outputs()}
    self.session = session
    self.lock = threading.Lock()
    self.binding = session.io_binding()
    self.binding.bind_cpu_input("obs", self.obs)
    self.binding.bind_cpu_input("skill", self.skill)
    for name, buf in self.outputs.items():
      self.binding.bind_output(name, "cpu", 0, np.float32, list(buf.shape), buf.ctypes.data)

  def act(self, obs, skill: int) -> np.ndarray:
    with self.lock:  # the buffers are shared: one call at a time
      self.obs[:] = obs
      self.skill[0] = skill
      self.session.run_with_iobinding(self.binding)
      return self.outputs["action"].copy()


class SkillLibrary:
  """A loaded, verified bundle: K frozen skills, their policy and their discriminator."""

  def __init__(
    self,
    folder: pathlib.Path,
    manifest: dict,
    tmp=None,
    source: str | os.PathLike | None = None,
    threads: int | None = None,
  ):
    self.path = folder  # the bundle's files (for a zip: where it was extracted)
    self.source = pathlib.Path(source) if source is not None else folder  # what was loaded: the folder or the zip
    self.manifest = manifest
    self._tmp = tmp  # keeps an extracted zip alive as long as the library
    self.num_skills = int(manifest["skills"]["count"])
    self.obs_dim = int(manifest["observation"]["dim"])
    self.act_dim = int(manifest["action"]["dim"])
    self.feat_dim = int(manifest["discriminator"]["input"]["dim"])
    self.action_low = np.asarray(manifest["action"]["low"], dtype=np.float32)
    self.action_high = np.asarray(manifest["action"]["high"], dtype=np.float32)
    self.log_prior = np.log(np.asarray(manifest["skills"]["prior"], dtype=np.float64))
    self.threads = thread_count(threads)
    self._policy = _session(folder / "policy.onnx", self.threads)
    self._disc = _session(folder / "discriminator.onnx", self.threads)
    self._one = _BoundBatchOne(self._policy, self.obs_dim, self.act_dim)

  @classmethod
  def load(cls, path: str | os.PathLike, verify: bool = True, threads: int | None = None) -> SkillLibrary:
    """Open NAME.skills/ or NAME.skills.zip; with verify, check hashes, ONNX validity and shapes.

    threads: onnxruntime's intra-op threads per model (default $SKILL_LIBRARY_THREADS, else 1).
    """
    threads = thread_count(threads)  # a bad count fails before any extraction
    folder, tmp = open_bundle(path)
    try:
      manifest = read_manifest(folder, path)
      if verify:
        check_files(folder, manifest)
        check_onnx(folder, manifest)
      lib = cls(folder, manifest, tmp, source=path, threads=threads)
      if verify:
        lib._check_weights()
      return lib
    except BaseException:
      if tmp is not None:
        tmp.cleanup()
      raise

  def verify(self) -> None:
    """Re-check every file against the manifest and the ONNX models against weights.safetensors (BundleError)."""
    check_files(self.path, self.manifest)
    check_onnx(self.path, self.manifest)
    self._check_weights()

  def _check_weights(self) -> None:
    def run_policy(obs, skill):
      outputs = ["action", "mean", "log_std"]
      return dict(zip(outputs, self._policy.run(outputs, {"obs": obs, "skill": skill})))

    def run_discriminator(features):
      return self._disc.run(["logits"], {"features": features})[0]

    check_weights(self.path, self.manifest, run_policy, run_discriminator)

  # ---------------------------------------------------------------------------------- policy
  def _inputs(self, obs, skill) -> tuple[np.ndarray, np.ndarray, bool]:
    obs = real_array(obs, "obs", "the policy")
    given_shape, single = obs.shape, obs.ndim == 1
    if single:
      obs = obs[None]
    if obs.ndim != 2 or obs.shape[1] != self.obs_dim or obs.shape[0] == 0:
      raise ValueError(
        f"obs must be [batch, {self.obs_dim}] (batch >= 1) or [{self.obs_dim}] (got shape {given_shape})"
      )
    if _is_index(skill):
      if not 0 <= skill < self.num_skills:
        raise ValueError(f"skill must lie in [0, {self.num_skills}) (got {skill})")
      return obs, np.full(obs.shape[0], skill, dtype=np.int64), single
    given = np.asarray(skill)
    if given.dtype.kind not in "iu":  # a float would be truncated to another skill, a bool read as 0 or 1
      raise TypeError(f"skill must be an integer or integers (got {type(skill).__name__} of dtype {given.dtype})")
    if given.ndim > 1:  # flattening [[0, 1], [2, 3]] would pair skills with observations by accident
      raise ValueError(f"skill must be one integer or [batch] integers (got shape {given.shape})")
    if given.size == 0:
      raise ValueError(f"got 0 skills for {obs.shape[0]} observations")
    if given.min() < 0 or given.max() >= self.num_skills:  # before the int64 cast, which wraps a large uint64
      raise ValueError(f"skill must lie in [0, {self.num_skills}) (got {given.min()}..{given.max()})")
    skill = given.astype(np.int64).reshape(-1)
    if skill.shape[0] == 1 and obs.shape[0] > 1:
      skill = np.repeat(skill, obs.shape[0])
    if skill.shape[0] != obs.shape[0]:
      raise ValueError(f"got {skill.shape[0]} skills for {obs.shape[0]} observations")
    return obs, skill, single

  def act(self, obs, skill) -> np.ndarray:
    """Deterministic action tanh(mean), scaled to the action bounds; obs [B, obs_dim] or [obs_dim]."""
    if _is_index(skill) and 0 <= skill < self.num_skills:
      shape = np.shape(obs)  # the control-loop case: one observation, one skill
      if shape in ((self.obs_dim,), (1, self.obs_dim)):
        one = self._one.act(real_array(obs, "obs", "the policy"), skill)
        return one[0] if len(shape) == 1 else one
    obs, skill, single = self._inputs(obs, skill)
    action = self._policy.run(["action"], {"obs": obs, "skill": skill})[0]
    return action[0] if single else action

  def distribution(self, obs, skill) -> tuple[np.ndarray, np.ndarray]:
    """Pre-tanh Gaussian mean and log-std of the skill's policy: [B, act_dim] each, or [act_dim] for one obs."""
    obs, skill, single = self._inputs(obs, skill)
    mean, log_std = self._policy.run(["mean", "log_std"], {"obs": obs, "skill": skill})
    return (mean[0], log_std[0]) if single else (mean, log_std)

  def sample(self, obs, skill, rng: np.random.Generator | int | None = None) -> np.ndarray:
    """A stochastic action, as the policy acted during training; rng: a Generator, a seed, or None (fresh entropy)."""
    if not isinstance(rng, np.random.Generator):
      if rng is not None and not _is_index(rng):
        raise TypeError(f"rng must be a numpy Generator, an integer seed or None (got {type(rng).__name__})")
      rng = np.random.default_rng(rng)
    mean, log_std = self.distribution(obs, skill)
    u = mean + np.exp(log_std) * rng.standard_normal(mean.shape).astype(np.float32)
    return self.action_low + (self.action_high - self.action_low) * (np.tanh(u) + 1) / 2

  def skill(self, k: int) -> Callable[[np.ndarray], np.ndarray]:
    """A policy for one frozen skill: obs -> action."""
    if not _is_index(k):
      raise TypeError(f"skill must be an integer (got {type(k).__name__} {k!r})")
    if not 0 <= k < self.num_skills:
      raise ValueError(f"skill must lie in [0, {self.num_skills}) (got {k})")
    return lambda obs: self.act(obs, int(k))

  # --------------------------------------------------------------------------- discriminator
  def features(self, obs=None, com_xy=None) -> np.ndarray:
    """Discriminator features from observations (or the x-y centre of mass, for DIAYN+prior)."""
    spec = self.manifest["discriminator"]["input"]
    if spec["kind"] == "xy":
      if com_xy is None:
        raise ValueError("this library's discriminator reads the x-y centre of mass: pass com_xy")
      return np.atleast_2d(real_array(com_xy, "com_xy", "the discriminator"))
    if obs is None:
      raise ValueError("pass obs")
    obs = np.atleast_2d(real_array(obs, "obs", "the discriminator"))
    if obs.ndim != 2 or obs.shape[1] != self.obs_dim:  # indices would cut another layout, or raise IndexError
      raise ValueError(f"obs must be [batch, {self.obs_dim}] or [{self.obs_dim}] (got shape {obs.shape})")
    return obs[:, spec["indices"]] if spec["kind"] == "indices" else obs

  def skill_logits(self, features) -> np.ndarray:
    """Discriminator logits [B, K] for features [B, feat_dim]."""
    return self._logits(features, "features")

  def _logits(self, features, name: str) -> np.ndarray:
    features = np.atleast_2d(real_array(features, name, "the discriminator"))
    if features.ndim != 2 or features.shape[1] != self.feat_dim or features.shape[0] == 0:
      raise ValueError(
        f"{name} must be [batch, {self.feat_dim}] (batch >= 1) or [{self.feat_dim}] (got shape {features.shape})"
      )
    return self._disc.run(["logits"], {"features": features})[0]

  def skill_posterior(self, features) -> np.ndarray:
    """q(z | features) [B, K]."""
    logits = self.skill_logits(features).astype(np.float64)
    logits -= logits.max(axis=1, keepdims=True)
    p = np.exp(logits)
    return p / p.sum(axis=1, keepdims=True)

  def infer_skill(self, trajectory) -> tuple[int, np.ndarray, np.ndarray]:
    """argmax_z sum_t log q(z | s_t) for features [T, feat_dim]; returns (z, scores [K], posterior [K]).

    The posterior treats the states as independent evidence: softmax(sum_t log q(z|s_t) - (T-1) log p(z)).
    """
    if np.shape(trajectory)[:1] == (0,):
      raise ValueError("an empty trajectory: infer_skill needs features of one state or more, [T >= 1, feat_dim]")
    logits = self._logits(trajectory, "trajectory").astype(np.float64)
    logq = logits - logits.max(axis=1, keepdims=True)
    logq -= np.log(np.exp(logq).sum(axis=1, keepdims=True))
    scores = logq.sum(axis=0)
    evidence = scores - (logq.shape[0] - 1) * self.log_prior
    posterior = np.exp(evidence - evidence.max())
    return int(np.argmax(scores)), scores, posterior / posterior.sum()

  def __repr__(self) -> str:
    env = self.manifest["env"]["name"]
    return f"SkillLibrary({env!r}, skills={self.num_skills}, obs_dim={self.obs_dim}, act_dim={self.act_dim})"
