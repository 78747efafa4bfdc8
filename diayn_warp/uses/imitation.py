"""Imitation by skill inference: z* = argmax_z sum_t log q(z|s_t), then roll out z*.

Expert trajectories are .npz files with `obs` [T, obs_dim] and `com_xy` [T, 2] (the discriminator
reads whichever its bundle was trained on), optionally `skill` (an integer label) and `env` (the
env's name, checked against the bundle's). `make_experts` writes scripted experts: held-out rollouts
of every skill with Gaussian action noise, labelled with the skill that produced them.
"""

from __future__ import annotations

import json
import pathlib
import zipfile

import numpy as np
import torch

from diayn_warp import outputs
from diayn_warp.atomic import atomic_path, write_text
from diayn_warp.cli_configs import ImitateConfig, MakeExpertsConfig  # noqa: F401  (the command's config, importable without torch)
from diayn_warp.sim import resolve_device
from diayn_warp.uses.frozen import FrozenSkills
from diayn_warp.uses.rollout import make_env, rollout
from diayn_warp.uses.tasks import Task


def _finite_as_float32(x: np.ndarray) -> bool:
  with np.errstate(over="ignore", invalid="ignore"):  # the cast's RuntimeWarning would be a second line of the error
    return bool(np.isfinite(x.astype(np.float32)).all())


def load_expert(path: str | pathlib.Path) -> dict[str, np.ndarray]:
  path = pathlib.Path(path)
  if not path.is_file():
    raise FileNotFoundError(f"{path}: no such expert trajectory (.npz with obs and com_xy)")
  not_npz = f"{path}: not an .npz of numeric arrays (expected obs [T, obs_dim] and com_xy [T, 2])"
  try:
    loaded = np.load(path, allow_pickle=False)
    if isinstance(loaded, np.ndarray):  # np.save's one bare array, not np.savez's named ones
      raise ValueError(f"{not_npz}; it holds one array of shape {loaded.shape}, as np.save writes: save with np.savez")
    with loaded:
      traj = {k: loaded[k] for k in loaded.files}
  except PermissionError as exc:
    raise ValueError(f"{path}: cannot be read ({exc.strerror.lower()})") from None
  except ValueError as exc:  # numpy's own text suggests allow_pickle, which is never needed here
    raise ValueError(str(exc) if str(exc).startswith(not_npz) else not_npz) from None
  except (OSError, zipfile.BadZipFile, EOFError):
    raise ValueError(not_npz) from None
  for key in ("obs", "com_xy"):
    if key not in traj:
      raise ValueError(f"{path}: missing array {key!r} (expected obs [T, obs_dim] and com_xy [T, 2])")
    if traj[key].ndim != 2:
      raise ValueError(f"{path}: {key} has shape {traj[key].shape} (expected obs [T, obs_dim] and com_xy [T, 2])")
    # Checked as float32, what the discriminator reads: 1e300 in a float64 file would become inf there.
    if traj[key].dtype.kind not in "fiu" or not _finite_as_float32(traj[key]):
      raise ValueError(
        f"{path}: {key} must hold finite numbers (it has dtype {traj[key].dtype}"
        f"{'' if traj[key].dtype.kind not in 'fiu' else ' and NaN, infinite or beyond-float32 entries'})"
      )
  if traj["com_xy"].shape[1] != 2:
    raise ValueError(
      f"{path}: com_xy has shape {traj['com_xy'].shape} (expected [T, 2], the x-y centre of mass per state)"
    )
  if len(traj["obs"]) < 1 or len(traj["com_xy"]) < 1:
    raise ValueError(
      f"{path}: an empty trajectory (obs {traj['obs'].shape}, com_xy {traj['com_xy'].shape}); T must be >= 1"
    )
  if len(traj["obs"]) != len(traj["com_xy"]):
    raise ValueError(
      f"{path}: obs has {len(traj['obs'])} states but com_xy {len(traj['com_xy'])}; both must hold the same T states"
    )
  if "skill" in traj and (traj["skill"].shape != () or traj["skill"].dtype.kind not in "iu"):
    raise ValueError(
      f"{path}: skill (the label of the skill that made it) must be one integer "
      f"(got dtype {traj['skill'].dtype}, shape {traj['skill'].shape}); drop it if the skill is unknown"
    )
  if "env" in traj and (traj["env"].shape != () or traj["env"].dtype.kind != "U"):
    raise ValueError(
      f"{path}: env (the env it was recorded on) must be one string (got dtype {traj['env'].dtype}, "
      f"shape {traj['env'].shape}); drop it if unknown"
    )
  return traj


def infer(
  skills: FrozenSkills, traj: dict[str, np.ndarray], path: str | pathlib.Path = "expert"
) -> tuple[int, np.ndarray, np.ndarray]:
  lib = skills.library
  if "env" in traj and str(traj["env"]) != skills.env_name:
    raise ValueError(
      f"{path}: recorded on env {str(traj['env'])!r}, but the skills were trained on {skills.env_name!r}; "
      "pass an expert of the bundle's env"
    )
  if traj["obs"].ndim != 2 or traj["obs"].shape[1] != lib.obs_dim:
    raise ValueError(
      f"{path}: obs has shape {traj['obs'].shape}, but this bundle's {skills.env_name!r} observations are "
      f"[T, {lib.obs_dim}]; is it an expert of another env?"
    )
  if "skill" in traj and not 0 <= int(traj["skill"]) < lib.num_skills:
    raise ValueError(
      f"{path}: skill label {int(traj['skill'])} is not one of this bundle's skills [0, {lib.num_skills})"
    )
  return lib.infer_skill(lib.features(obs=traj["obs"], com_xy=traj["com_xy"]))


def trajectory_distance(a_xy: np.ndarray, b_xy: np.ndarray) -> float:
  """Mean x-y distance between two trajectories over their common length (metres)."""
  t = min(len(a_xy), len(b_xy))
  return float(np.linalg.norm(a_xy[:t] - b_xy[:t], axis=-1).mean())


def expert_paths(expert: str) -> list[pathlib.Path]:
  """One .npz file, or every .npz file in a folder (sorted) but hidden ones: an interrupted writer's
  temp files (.NAME.XXXXXXXX.tmp.npz) are not experts."""
  path = pathlib.Path(expert)
  if path.is_dir():
    paths = sorted(p for p in path.glob("*.npz") if not p.name.startswith(".") and p.is_file())
    if not paths:
      raise FileNotFoundError(f"{path}: folder holds no expert .npz files (write some with diayn-warp make-experts)")
    return paths
  return [path]


def imitate(cfg: ImitateConfig) -> dict:
  """Infer the skill of each expert, roll out every inferred skill at once, compare the paths."""
  cfg.validate()
  device = resolve_device(cfg.device)
  out = (
    outputs.run_dir(cfg.out, cfg.run_name, f"imitate-{outputs.safe_stem(pathlib.Path(cfg.bundle).name)}", cfg.overwrite)
    / "imitation.json"
  )
  skills = FrozenSkills.load(cfg.bundle, device)
  paths = expert_paths(cfg.expert)
  trajs = [load_expert(p) for p in paths]
  inferred = [infer(skills, t, p) for p, t in zip(paths, trajs)]
  steps = max(len(t["obs"]) for t in trajs)
  env = make_env(
    skills,
    len(trajs),
    device,
    seed=cfg.seed,
    max_episode_steps=max(steps, 1),
    sized_by="fewer or shorter expert trajectories",
  )
  z = torch.tensor([i[0] for i in inferred], device=env.torch_device)
  print(f"imitate: {len(paths)} expert{'s' if len(paths) > 1 else ''}, writing to {out}", flush=True)
  result = rollout(env, skills, z, Task(env), steps, cfg.seed, progress="imitating" if cfg.progress else None)
  imitation_xy = result.com_xy.cpu().numpy()  # [steps, experts, 2]
  experts = []
  for w, (path, traj, (zw, scores, posterior)) in enumerate(zip(paths, trajs, inferred)):
    t = min(len(traj["com_xy"]), len(imitation_xy))
    top = np.argsort(posterior)[::-1][:5]
    experts.append(
      {
        "expert": str(path),
        "inferred_skill": zw,
        "expert_label": int(traj["skill"]) if "skill" in traj else None,
        "posterior_top5": [[int(k), float(posterior[k])] for k in top],
        "log_q_sum": scores.tolist(),
        "mean_xy_distance_m": trajectory_distance(traj["com_xy"], imitation_xy[:, w]),
        "final_xy_distance_m": float(np.linalg.norm(traj["com_xy"][t - 1] - imitation_xy[t - 1, w])),
      }
    )
  labelled = [e for e in experts if e["expert_label"] is not None]
  report = {
    "bundle": str(cfg.bundle),
    "experts": experts,
    "accuracy": float(np.mean([e["inferred_skill"] == e["expert_label"] for e in labelled])) if labelled else None,
    "mean_xy_distance_m": float(np.mean([e["mean_xy_distance_m"] for e in experts])),
    "mean_final_xy_distance_m": float(np.mean([e["final_xy_distance_m"] for e in experts])),
  }
  if len(experts) == 1:
    report.update(experts[0])
  write_text(out, json.dumps(report, indent=2))
  for e in experts if len(experts) <= 3 else []:
    label = "" if e["expert_label"] is None else f" (expert was skill {e['expert_label']})"
    print(
      f"{e['expert']}: inferred skill {e['inferred_skill']}{label}; posterior top 5: "
      + ", ".join(f"{k}: {p:.3f}" for k, p in e["posterior_top5"])
    )
  if report["accuracy"] is not None:
    print(
      f"inferred skill = generating skill for {sum(e['inferred_skill'] == e['expert_label'] for e in labelled)}"
      f"/{len(labelled)} experts (accuracy {report['accuracy']:.3f})"
    )
  print(
    f"imitation vs expert: mean x-y distance {report['mean_xy_distance_m']:.3f} m, "
    f"final {report['mean_final_xy_distance_m']:.3f} m over {len(experts)} experts; report {out}"
  )
  return report


def make_experts(cfg: MakeExpertsConfig) -> list[pathlib.Path]:
  cfg.validate()
  device = resolve_device(cfg.device)
  folder = pathlib.Path(cfg.out)
  earlier = sorted(folder.glob("expert_*.npz")) if folder.is_dir() else []
  if earlier and not cfg.overwrite:  # an imitation of the folder would read the old experts beside the new
    raise ValueError(
      f"{folder} already holds {len(earlier)} expert files; pass another --out, or --overwrite to replace them"
    )
  skills = FrozenSkills.load(cfg.bundle, device)
  k = skills.num_skills
  env = make_env(
    skills,
    k * cfg.episodes,
    device,
    seed=cfg.seed,
    max_episode_steps=cfg.steps,
    sized_by="--episodes (per skill) or --steps",
  )
  steps = env.max_episode_steps
  world_skill = torch.arange(k * cfg.episodes, device=env.torch_device) % k
  print(f"make-experts: {k} skills x {cfg.episodes} episodes, writing to {folder}", flush=True)
  result = rollout(
    env,
    skills,
    world_skill,
    Task(env),
    steps,
    cfg.seed,
    noise=cfg.noise,
    progress="rolling out experts" if cfg.progress else None,
  )
  for path in earlier:  # --overwrite: none of the earlier experts stays beside the new ones
    path.unlink(missing_ok=True)
  paths = []
  for w in range(k * cfg.episodes):
    n = int(result.lengths[w])
    path = folder / f"expert_{int(world_skill[w]):03d}_{w // k}.npz"
    with atomic_path(path) as tmp:
      with open(tmp, "wb") as f:
        np.savez(
          f,
          obs=result.obs[:n, w].cpu().numpy(),
          com_xy=result.com_xy[:n, w].cpu().numpy(),
          skill=int(world_skill[w]),
          env=skills.env_name,
        )
    paths.append(path)
  print(f"wrote {len(paths)} expert trajectories ({k} skills x {cfg.episodes}, action noise {cfg.noise}) to {folder}")
  return paths
