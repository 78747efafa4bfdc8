"""Acting in every world: the actor's product in torch, the Gaussian draw and squash in a Warp kernel.

The noise comes from per-world uint32 RNG states on the device (as the skills' do), so a captured
collection step draws new noise on every replay and a checkpoint keeps the streams.
"""

from __future__ import annotations

import torch
import warp as wp

from diayn_warp.diayn import kernels
from diayn_warp.diayn.networks import Actor
from diayn_warp.sim.streams import launch_stream, warp_device


class ActionSampler:
  """a ~ pi(. | s, z) for `num_worlds` rows at once, written into a given [num_worlds, act_dim] array."""

  def __init__(self, actor: Actor, num_worlds: int, device: torch.device | str, seed: int, first_world: int = 0):
    """first_world: as the env's (EnvConfig): world i draws the noise of world first_world + i."""
    self.actor = actor
    self.device = torch.device(device)
    self._wp_device = warp_device(self.device)
    self._rng = wp.zeros(num_worlds, dtype=wp.uint32, device=self._wp_device)
    self.rng_state = wp.to_torch(self._rng)
    wp.launch(
      kernels.init_world_rng,
      num_worlds,
      inputs=[seed, kernels.ACTION_STREAM + first_world],
      outputs=[self._rng],
      device=self._wp_device,
    )

  @torch.no_grad()
  def launch(self, policy_obs: torch.Tensor, action_out: torch.Tensor) -> None:
    """Issue the draw on the current stream, writing `action_out` in place (capturable: no host sync)."""
    if action_out.shape != (self.rng_state.shape[0], self.actor.mean.out_features):
      raise ValueError(
        f"actions of shape {tuple(action_out.shape)}: expected "
        f"[{self.rng_state.shape[0]}, {self.actor.mean.out_features}] (worlds, action dims)"
      )
    actor = self.actor
    mean, raw_log_std = (t.float() for t in actor.raw_heads(actor.features(policy_obs)))
    wp.launch(
      kernels.sample_actions,
      self._rng.shape[0],
      inputs=[
        float(actor.log_std_min),
        float(actor.log_std_max),
        wp.from_torch(mean),
        wp.from_torch(raw_log_std),
        wp.from_torch(actor.action_scale),
        wp.from_torch(actor.action_bias),
      ],
      outputs=[self._rng, wp.from_torch(action_out)],
      device=self._wp_device,
      stream=launch_stream(self.device),
    )
