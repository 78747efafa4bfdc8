"""Fine-tune one skill on a task reward with SAC, or train SAC from scratch with the same budget.

From a skill: the actor (its skill input fixed to z), both critics and their targets start from
the bundle's weights.safetensors, and the policy acts from the first step; --fresh-critics starts
the critics from random weights, as the paper's fine-tuning script does. Neither is right for every
task (docs/results.md: on half_cheetah the bundle's critics pass a return of 1,000 within 12k env
steps where fresh ones stay below 25; on point_nav's goal they hold the skill where it was trained
to go, and fresh ones reach the goal). From scratch: random weights and random actions until
learning starts. Both write an evaluation curve (deterministic return on fresh episodes) to
RUN/finetune.jsonl or RUN/scratch.jsonl, the SAC weights at every evaluation to
RUN/finetune.safetensors or RUN/scratch.safetensors (what an interrupted run keeps), and at the end
the policy as ONNX, RUN/finetune_policy.onnx or RUN/scratch_policy.onnx (inputs obs and skill, as a
bundle's policy.onnx); RUN is a fresh folder under --out (OUT/finetune-TASK-DATE-TIME by default).
"""

from __future__ import annotations

import json
import pathlib
from collections.abc import Callable

import torch
import tqdm
from safetensors.torch import save_file

from diayn_warp import outputs
from diayn_warp.atomic import atomic_path
from diayn_warp.cli_configs import FinetuneConfig  # noqa: F401  (the command's config, importable without torch)
from diayn_warp.diayn.agent import DIAYNAgent
from diayn_warp.diayn.config import DiscriminatorConfig
from diayn_warp.diayn.features import FeatureSpec
from diayn_warp.diayn.replay import ReplayBuffer
from diayn_warp.diayn.skills import policy_input
from diayn_warp.interrupt import StopOnSignal
from diayn_warp.sim import resolve_device
from diayn_warp.sim.inputs import offset_seed
from diayn_warp.train.memory import check_fits, free_bytes
from diayn_warp.uses.best_skill import BestSkillConfig, best_skill
from diayn_warp.uses.frozen import FrozenSkills, load_agent_weights, training_config
from diayn_warp.uses.rollout import make_env, rollout
from diayn_warp.uses.tasks import Task, make_task, task_env_name


class _Policy:
  """The rollout interface over a SAC actor with a fixed skill input (and the task's observation)."""

  def __init__(self, agent: DIAYNAgent, agent_obs: Callable[[torch.Tensor], torch.Tensor]):
    self.agent, self.agent_obs = agent, agent_obs

  @torch.no_grad()
  def act(self, obs, skill, noise=0.0, generator=None):
    return self.agent.actor.deterministic(policy_input(self.agent_obs(obs), skill, self.agent.num_skills))


def finetune(cfg: FinetuneConfig) -> list[dict]:
  cfg.validate()
  device = resolve_device(cfg.device)
  name = "scratch" if cfg.from_scratch else "finetune"
  run = outputs.run_dir(cfg.out, cfg.run_name, f"{name}-{cfg.task}", cfg.overwrite)  # refused before any work
  cuda = device.startswith("cuda")
  steps = cfg.steps or (20_000_000 if cuda else 8_000)
  worlds = cfg.worlds or (4096 if cuda else 16)
  torch.manual_seed(cfg.seed)
  frozen = FrozenSkills.load(cfg.bundle, device)
  env_name = task_env_name(cfg.task, frozen.env_name)
  if cfg.skill is not None and not 0 <= cfg.skill < frozen.num_skills:
    raise ValueError(f"--skill must lie in [0, {frozen.num_skills}) (got {cfg.skill})")
  # The envs and the replay are sized and checked against the free memory before the best-skill search.
  env = make_env(frozen, worlds, device, env_name, cfg.seed)
  task = make_task(cfg.task, env)
  eval_env = make_env(frozen, cfg.eval_episodes, device, env_name, offset_seed(cfg.seed, 1), sized_by="--eval-episodes")
  eval_task = make_task(cfg.task, eval_env)

  trained = training_config(frozen.library)
  features = FeatureSpec.resolve(DiscriminatorConfig(), env.obs_names)

  # From scratch, SAC also sees the task's own observation (what the HRL meta-controller sees);
  # a skill's actor keeps the input it was trained on.
  def agent_obs(env_obs: torch.Tensor, of: Task) -> torch.Tensor:
    return of.augment(env_obs) if cfg.from_scratch else env_obs.clone()

  obs_dim = env.obs_dim + (task.obs_dim if cfg.from_scratch else 0)
  agent = DIAYNAgent(
    obs_dim,
    env.act_dim,
    frozen.num_skills,
    features,
    env.action_low,
    env.action_high,
    trained.sac,
    DiscriminatorConfig(hidden=trained.disc.hidden),
    env.torch_device,
  )
  if not cfg.from_scratch:
    loaded = ("actor",) if cfg.fresh_critics else ("actor", "critic", "critic_target")
    load_agent_weights(agent, frozen.library, loaded, env.torch_device)
  n_step = trained.sac.n_step  # the skills' SAC settings, n-step targets included
  rows = max(min(steps, cfg.buffer_size), n_step * worlds)  # one step of every world, and a chain's
  row_bytes = ReplayBuffer.bytes_per_row(obs_dim, features.dim, env.act_dim, store_reward=True)
  check_fits({"replay buffer": (rows * row_bytes, "--buffer-size or --steps")}, device, free_bytes(device))
  z = cfg.skill
  if z is None:
    print(f"finetune: {name} on {cfg.task}, writing to {run}", flush=True)
    z = best_skill(
      BestSkillConfig(cfg.bundle, cfg.task, device=device, seed=cfg.seed, progress=cfg.progress),
      path=run / "best_skill.json",
    )["best_skill"]
  else:
    print(f"finetune: {name} on {cfg.task}, writing to {run}", flush=True)
  chains = dict(n_step=n_step, stride=worlds)  # a world's next row is `worlds` rows on
  replay = ReplayBuffer(rows, obs_dim, features.dim, env.act_dim, env.torch_device, store_reward=True, **chains)
  skill = torch.full((worlds,), z, dtype=torch.long, device=env.torch_device)
  low = torch.as_tensor(env.action_low, device=env.torch_device)
  high = torch.as_tensor(env.action_high, device=env.torch_device)
  policy = _Policy(agent, lambda obs: agent_obs(obs, eval_task))
  eval_skill = torch.full((cfg.eval_episodes,), z, dtype=torch.long, device=env.torch_device)
  interval = cfg.eval_interval or max(steps // 8, worlds)
  run.mkdir(parents=True, exist_ok=True)
  curve_path, weights_path, policy_path = (
    run / f"{name}.jsonl",
    run / f"{name}.safetensors",
    run / f"{name}_policy.onnx",
  )
  for stale in (curve_path, weights_path, policy_path):  # a previous run's files must not sit beside this run's
    stale.unlink(missing_ok=True)
  # The policy's skill input must be this skill: from scratch, only its row of the first layer learns.
  critics = "fresh" if cfg.from_scratch or cfg.fresh_critics else "bundle"
  facts = {
    "task": cfg.task,
    "env": env_name,
    "skill": z,
    "from_scratch": cfg.from_scratch,
    "critics": critics,
    "obs": f"env observation ({env.obs_dim})" + (f" + task observation ({task.obs_dim})" if cfg.from_scratch else ""),
  }

  def evaluate(env_steps: int) -> dict:
    r = rollout(eval_env, policy, eval_skill, eval_task, eval_env.max_episode_steps, offset_seed(cfg.seed, 1))
    measures = {key: float(value.float().mean()) for key, value in r.metrics.items()}  # hurdles cleared...
    record = {
      "env_steps": env_steps,
      "eval_return": float(r.returns.mean()),
      "success": float(r.success.float().mean()),
      "skill": z,
      "from_scratch": cfg.from_scratch,
      "critics": critics,
      **measures,
    }
    with curve_path.open("a") as f:
      f.write(json.dumps(record) + "\n")
    _save_weights(agent, weights_path, {**facts, "env_steps": env_steps})
    return record

  curve = [evaluate(0)]
  env.reset(seed=cfg.seed)
  task.reset()
  env_steps, next_eval = 0, interval
  bar = tqdm.tqdm(total=steps, unit="step", unit_scale=True, disable=not cfg.progress, dynamic_ncols=True)
  with StopOnSignal() as stop, bar:  # Ctrl-C / SIGTERM: finish this step, evaluate and save
    while env_steps < steps and not stop.requested:
      obs = agent_obs(env.obs, task)
      if cfg.from_scratch and env_steps < cfg.learning_starts:
        action = low + (high - low) * torch.rand_like(env.action)
      else:
        action = agent.act(policy_input(obs, skill, frozen.num_skills))
      env.step(action)
      reward = task.reward()
      # For finished worlds the task part is already the next episode's (a small bias at time limits).
      next_obs = agent_obs(env.final_obs, task)
      replay.add(
        obs=obs,
        next_obs=next_obs,
        feat=obs[:, : env.obs_dim],
        next_feat=env.final_obs,
        action=action,
        skill=skill,
        terminated=env.terminated,
        truncated=env.truncated,
        valid=~env.unstable,
        reward=reward,
      )
      env_steps += worlds
      bar.update(min(worlds, steps - bar.n))
      if env_steps >= cfg.learning_starts and replay.can_sample(cfg.batch_size):
        for _ in range(cfg.updates_per_iteration):
          agent.update(replay.sample(cfg.batch_size), update_discriminator=False)
      if env_steps >= next_eval or env_steps >= steps:
        curve.append(evaluate(env_steps))
        bar.set_postfix(eval_return=f"{curve[-1]['eval_return']:.2f}")
        next_eval += interval
    if curve[-1]["env_steps"] != env_steps:  # stopped between evaluations
      curve.append(evaluate(env_steps))
    # Still under the handlers: a repeated signal can't leave a half-written temp file behind.
    from diayn_warp.bundle.graphs import PolicyGraph, export_onnx  # onnx and its exporter only when needed

    with atomic_path(policy_path) as tmp:
      export_onnx(
        PolicyGraph(agent.to("cpu")),
        (torch.zeros(2, obs_dim), torch.zeros(2, dtype=torch.int64)),
        ["obs", "skill"],
        ["action", "mean", "log_std"],
        tmp,
        {"diayn_warp.finetuned": {**facts, "env_steps": env_steps}},
      )
  kind = (
    "from scratch" if cfg.from_scratch else f"from skill {z}" + (" with fresh critics" if cfg.fresh_critics else "")
  )
  extra = "".join(f", {key.replace('_', ' ')} {curve[-1][key]:.2f}" for key in eval_task.metrics())
  print(
    f"{cfg.task} {kind}: eval return {curve[0]['eval_return']:.2f} at start -> {curve[-1]['eval_return']:.2f} "
    f"after {env_steps:,} env steps{extra}{'' if env_steps >= steps else ' (stopped early)'}; curve {curve_path}, "
    f"weights {weights_path}, policy {policy_path}"
  )
  return curve


def _save_weights(agent: DIAYNAgent, path: pathlib.Path, facts: dict) -> None:
  """actor.*, critic.*, critic_target.* as in a bundle's weights.safetensors (load_agent_weights reads them)."""
  tensors = agent.prefixed_tensors(("actor", "critic", "critic_target"))
  with atomic_path(path) as tmp:
    text = {key: value if isinstance(value, str) else json.dumps(value) for key, value in facts.items()}
    save_file(tensors, str(tmp), metadata={"format": "pt", **text})
