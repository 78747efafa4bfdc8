"""Hierarchical control: a meta-controller picks one of K frozen skills every k env steps.

The meta-controller is trained with PPO. Its action space is small and discrete (K skills), its
horizon short (episode length / k decisions) and its data cheap to make on-policy (thousands of
worlds step at once), which is where PPO is simple and stable; discrete SAC would add a replay
buffer and an entropy target to tune for no gain here. Truncated meta-episodes are treated as
ends (no bootstrap), a small bias for time-limited tasks.
"""

from __future__ import annotations

import json
import pathlib

import torch
import tqdm
from torch import nn

from diayn_warp import outputs
from diayn_warp.atomic import atomic_path, write_text
from diayn_warp.cli_configs import HRLConfig  # noqa: F401  (the command's config, importable without torch)
from diayn_warp.diayn.networks import mlp
from diayn_warp.interrupt import StopOnSignal
from diayn_warp.sim import resolve_device
from diayn_warp.uses.frozen import FrozenSkills
from diayn_warp.uses.rollout import make_env
from diayn_warp.uses.tasks import make_task, task_env_name


class MetaController(nn.Module):
  def __init__(self, obs_dim: int, num_skills: int, hidden):
    super().__init__()
    self.policy = mlp(obs_dim, hidden, num_skills)
    self.value = mlp(obs_dim, hidden, 1)

  def forward(self, obs: torch.Tensor) -> torch.Tensor:
    return self.policy(obs)


class HRLTrainer:
  def __init__(self, cfg: HRLConfig):
    cfg.validate()
    self.cfg = cfg
    device = resolve_device(cfg.device)
    self.run = outputs.run_dir(cfg.out, cfg.run_name, f"hrl-{cfg.task}", cfg.overwrite)  # refused before any work
    torch.manual_seed(cfg.seed)
    self.skills = FrozenSkills.load(cfg.bundle, device)
    worlds = cfg.worlds or (2048 if device.startswith("cuda") else 16)
    self.env = make_env(self.skills, worlds, device, task_env_name(cfg.task, self.skills.env_name), cfg.seed)
    self.task = make_task(cfg.task, self.env)
    self.decisions = -(-self.env.max_episode_steps // cfg.k)
    self.meta_obs_dim = self.env.obs_dim + self.task.obs_dim  # env observation + task state (e.g. waypoint offset)
    self.meta = MetaController(self.meta_obs_dim, self.skills.num_skills, cfg.hidden).to(self.env.torch_device)
    self.opt = torch.optim.Adam(self.meta.parameters(), lr=cfg.lr)

  @torch.no_grad()
  def episode(self, choose) -> dict[str, torch.Tensor]:
    """One meta-episode in every world; `choose(obs) -> skills` picks at each decision."""
    env, task, n = self.env, self.task, self.env.num_worlds
    env.reset()
    task.reset()
    dev = env.torch_device
    obs, skills, rewards, dones, valid = [], [], [], [], []
    alive = torch.ones(n, dtype=torch.bool, device=dev)
    success = torch.zeros(n, dtype=torch.bool, device=dev)
    metrics: dict[str, torch.Tensor] = {}  # the task's own measures (hurdles cleared...) at episode end
    for _ in range(self.decisions):
      o = task.augment(env.obs)
      z = choose(o)
      window = torch.zeros(n, device=dev)
      ended = torch.zeros(n, dtype=torch.bool, device=dev)
      for _ in range(self.cfg.k):
        env.step(self.skills.act(env.obs, z))
        counting = alive & ~ended  # worlds whose first episode is still running
        window += task.reward() * counting
        success |= task.final_success & counting
        task.keep_metrics(metrics, counting)
        ended |= env.done
      obs.append(o), skills.append(z), rewards.append(window), dones.append(ended | ~alive), valid.append(alive.clone())
      alive &= ~ended
    return {
      "obs": torch.stack(obs),
      "skill": torch.stack(skills),
      "reward": torch.stack(rewards),
      "done": torch.stack(dones),
      "valid": torch.stack(valid),
      "success": success,
      "metrics": metrics,
    }

  def _sample(self, obs: torch.Tensor) -> torch.Tensor:
    return torch.distributions.Categorical(logits=self.meta(obs)).sample()

  def update(self, batch: dict[str, torch.Tensor]) -> dict[str, float]:
    cfg = self.cfg
    obs, z, r, done = batch["obs"], batch["skill"], batch["reward"], batch["done"].float()
    # Decisions after a world's first episode ended are no data: they weigh nothing in the
    # advantages' statistics and the losses (on hopper or ant they can be most of the batch).
    valid = batch["valid"]
    count = int(valid.sum())
    weight = valid.float() / max(count, 1)
    with torch.no_grad():
      logp_old = torch.distributions.Categorical(logits=self.meta(obs)).log_prob(z)
      values = self.meta.value(obs).squeeze(-1)
      adv = torch.zeros_like(r)
      last = torch.zeros_like(r[0])
      for t in reversed(range(r.shape[0])):
        next_value = values[t + 1] if t + 1 < r.shape[0] else torch.zeros_like(last)
        delta = r[t] + cfg.gamma * next_value * (1 - done[t]) - values[t]
        last = delta + cfg.gamma * cfg.gae_lambda * (1 - done[t]) * last
        adv[t] = last
      returns = adv + values
      scale = adv[valid].std() if count > 1 else adv.new_ones(())  # one decision has no spread
      adv = (adv - adv[valid].mean()) / (scale + 1e-8)
    for _ in range(cfg.epochs):
      dist = torch.distributions.Categorical(logits=self.meta(obs))
      ratio = (dist.log_prob(z) - logp_old).exp()
      policy_loss = -(torch.min(ratio * adv, ratio.clamp(1 - cfg.clip, 1 + cfg.clip) * adv) * weight).sum()
      value_loss = ((self.meta.value(obs).squeeze(-1) - returns).pow(2) * weight).sum()
      entropy = (dist.entropy() * weight).sum()
      loss = policy_loss + 0.5 * value_loss - cfg.entropy * entropy
      self.opt.zero_grad(set_to_none=True)
      loss.backward()
      nn.utils.clip_grad_norm_(self.meta.parameters(), 1.0)
      self.opt.step()
    return {
      "policy_loss": float(policy_loss.detach()),
      "value_loss": float(value_loss.detach()),
      "entropy": float(entropy.detach()),
    }

  def evaluate(self) -> dict[str, float]:
    greedy = self.episode(lambda o: self.meta(o).argmax(-1))
    # The controller as it was trained, drawing its skills: on a sparse task the draws can reach
    # what the most likely skill in each state never does (ant_navigation, docs/results.md).
    sampled = self.episode(self._sample)
    k = self.skills.num_skills
    gen = torch.Generator(device=self.env.torch_device).manual_seed(self.cfg.seed + 1)
    random = self.episode(lambda o: torch.randint(0, k, (o.shape[0],), device=o.device, generator=gen))
    result = {}
    for who, run in zip(_CONTROLLERS, (greedy, sampled, random)):
      result[f"{who}_return"] = float(run["reward"].sum(0).mean())
      result[f"{who}_success"] = float(run["success"].float().mean())
      result.update({f"{who}_{key}": float(value.float().mean()) for key, value in run["metrics"].items()})
    return result

  def train(self) -> dict:
    cfg, run = self.cfg, self.run
    print(f"hrl: training a meta-controller on {cfg.task} in {run}", flush=True)
    run.mkdir(parents=True, exist_ok=True)
    curve = run / "curve.jsonl"
    for stale in (
      curve,
      run / "hrl.json",
      run / "meta_controller.onnx",
    ):  # a previous run's must not sit beside this one's
      stale.unlink(missing_ok=True)
    done = 0
    bar = tqdm.tqdm(total=cfg.iterations, unit="iteration", disable=not cfg.progress, dynamic_ncols=True)
    with StopOnSignal() as stop, bar:  # Ctrl-C: finish this iteration, then evaluate and save what was learnt
      while done < cfg.iterations and not stop.requested:
        batch = self.episode(self._sample)
        stats = self.update(batch)
        done += 1
        record = {
          "iteration": done,
          "return": float(batch["reward"].sum(0).mean()),
          "success": float(batch["success"].float().mean()),
          **stats,
        }
        with curve.open("a") as f:
          f.write(json.dumps(record) + "\n")
        bar.update()
        bar.set_postfix(ret=f"{record['return']:.2f}")
      bar.set_description("evaluating")
      result = {
        "task": cfg.task,
        "k": cfg.k,
        "worlds": self.env.num_worlds,
        "iterations": done,
        "interrupted": done < cfg.iterations,
        "algorithm": "PPO",
        **self.evaluate(),
      }
      self.save(run, result)
    if result["interrupted"]:
      print(f"interrupted after {done} of {cfg.iterations} iterations; meta-controller saved in {run}")
    parts = []
    for who, label in _CONTROLLERS.items():
      mine = {key[len(who) + 1 :]: value for key, value in result.items() if key.startswith(who + "_")}
      figures = [
        f"{key.replace('_', ' ')} {value:.2f}"
        for key, value in mine.items()
        if key != "success" or self.task.has_success
      ]
      parts.append(f"{label}: " + ", ".join(figures))
    print("; ".join(parts) + f"; written to {run}")
    return result

  def save(self, run: pathlib.Path, result: dict) -> None:
    """meta_controller.onnx (obs -> logits over skills) and hrl.json, which names the bundle it drives."""
    import onnx

    from diayn_warp.bundle.graphs import export_onnx

    meta = self.meta.to("cpu").eval()
    bundle = pathlib.Path(self.cfg.bundle).resolve()
    facts = {
      "diayn_warp.meta_controller": {
        "k": self.cfg.k,
        "num_skills": self.skills.num_skills,
        "task": self.cfg.task,
        "obs": f"env observation ({self.env.obs_dim}) + task observation ({self.task.obs_dim})",
      },
      "diayn_warp.bundle_manifest_sha256": _sha(self.skills.library.path / "manifest.json"),
    }
    with atomic_path(run / "meta_controller.onnx") as tmp:
      export_onnx(meta, (torch.zeros(2, self.meta_obs_dim),), ["obs"], ["logits"], tmp, facts)
    onnx.checker.check_model(str(run / "meta_controller.onnx"))
    self.meta.to(self.env.torch_device)
    write_text(run / "hrl.json", json.dumps({"bundle": str(bundle), **facts, "result": result}, indent=2))


# The evaluated skill choosers: result key prefix -> printed label.
_CONTROLLERS = {"meta": "meta-controller", "sampled": "sampling its skills", "random": "random skill chooser"}


def _sha(path: pathlib.Path) -> str:
  import hashlib

  return hashlib.sha256(path.read_bytes()).hexdigest()


def hrl(cfg: HRLConfig) -> dict:
  return HRLTrainer(cfg).train()
