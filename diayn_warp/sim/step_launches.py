"""The launches of a BatchedEnv's step and reset: physics, evaluation, reset, refresh, observation.

BatchedEnv's device half (batched_env.py holds the arrays, the capture and the public API): a mixin
over the env's attributes (its model, data and the Warp arrays `_allocate` makes), so the bodies it
captures stay methods of the env, `env._physics` among them, which tools/profile_collection.py
shadows on one env to time its collection without the physics.
"""

from __future__ import annotations

import mujoco_warp as mjw
import warp as wp

from diayn_warp.sim import kernels


class StepLaunches:
  """The Warp launches of BatchedEnv's step body and reset body, issued on the caller's stream and device."""

  def _physics(self) -> None:
    for _ in range(self.spec.frame_skip):
      mjw.step(self.model, self.data)
    if self.spec.needs_cfrc_ext:
      mjw.rne_postconstraint(self.model, self.data)

  def _forward(self) -> None:
    mjw.forward(self.model, self.data)

  def _refresh(self) -> None:
    """The forward-pass stages that observations and reference positions of reset worlds read.

    Positions, body frames and centres of mass (kinematics, com_pos) and, when the observation
    holds them, body velocities (com_vel). Collision, constraints and dynamics are not needed:
    the next mjw.step recomputes them from qpos/qvel, and a reset world's cfrc_ext and
    qfrc_actuator are zero (as after Gymnasium's reset, whose envs have motor actuators only).
    """
    mjw.kinematics(self.model, self.data)
    mjw.com_pos(self.model, self.data)
    if self._needs_cvel:
      mjw.com_vel(self.model, self.data)

  def _step_body(self) -> None:
    m, d = self.model, self.data
    wp.copy(d.ctrl, self._action)
    self._physics()
    self._any_done.zero_()
    wp.launch(
      kernels.evaluate_step,
      self.num_worlds,
      inputs=[
        m.body_mass,
        self.nbody,
        self.nq,
        self.nv,
        self.nu,
        self._params,
        d.qpos,
        d.qvel,
        d.qacc,
        d.xpos,
        d.xipos,
        d.cfrc_ext,
        d.nacon,
        d.ncollision,
        d.nefc,
        d.overflow,
        self._action,
        self._episode_step,
      ],
      outputs=[
        self._rewards["total"],
        self._rewards["forward"],
        self._rewards["ctrl"],
        self._rewards["contact"],
        self._rewards["healthy"],
        self._xy_velocity,
        self._prev_xy,
        self._com_xy,
        self._final_com_xy,
        self._terminated,
        self._truncated,
        self._unstable,
        self._done,
        self._episode_step,
        self._any_done,
        self._overflow_seen,
        self._peak_counts,
      ],
    )
    self._observe(self._final_obs, mask=None, zero_unstable=True)
    self._reset_body(conditional=True)

  def _reset_body(self, conditional: bool = False) -> None:
    """Reset worlds flagged in self._done, refresh their forward quantities, observe them."""
    m, d = self.model, self.data
    wp.launch(
      kernels.reset_worlds,
      self.num_worlds,
      inputs=[
        m.qpos0,
        self.nq,
        self.nv,
        self.nu,
        self.na,
        self.nbody,
        self._params,
        self._done,
      ],
      outputs=[
        self._rng,
        d.qpos,
        d.qvel,
        d.qacc,
        d.qacc_warmstart,
        d.qfrc_applied,
        d.ctrl,
        d.act,
        d.act_dot,
        d.xfrc_applied,
        d.cfrc_ext,
        d.qfrc_actuator,
        d.time,
        self._episode_step,
      ],
    )
    if conditional and self._conditional_forward:
      # Skip the refresh on steps where no world finished (a graph-side branch on CUDA).
      wp.capture_if(self._any_done, on_true=self._refresh)
    else:
      self._refresh()
    self._after_reset()
    self._observe(self._obs, mask=self._done, fallback=self._final_obs if conditional else self._obs)

  def _after_reset(self) -> None:
    """Reference x-y positions of the worlds in self._done, from their fresh forward pass."""
    m, d = self.model, self.data
    wp.launch(
      kernels.after_reset,
      self.num_worlds,
      inputs=[m.body_mass, self.nbody, self._params, d.qpos, d.xpos, d.xipos, self._done],
      outputs=[self._prev_xy, self._com_xy],
    )

  def _observe(
    self, out: wp.array, mask: wp.array | None, fallback: wp.array | None = None, zero_unstable: bool = False
  ) -> None:
    d = self.data
    wp.launch(
      kernels.observe,
      (self.num_worlds, self.obs_dim),
      inputs=[
        self._obs_source,
        self._obs_a,
        self._obs_b,
        self._obs_clip,
        d.qpos,
        d.qvel,
        d.cfrc_ext,
        d.cinert,
        d.cvel,
        d.qfrc_actuator,
        mask is not None,
        mask if mask is not None else self._done,
        fallback if fallback is not None else out,
        zero_unstable,
        self._unstable,
      ],
      outputs=[out],
    )

  def _seed_worlds(self, seed: int) -> None:
    """Seed the noise streams of the worlds whose `done` flag is set (those about to reset)."""
    wp.launch(
      kernels.init_rng,
      self.num_worlds,
      inputs=[seed, self.config.first_world, self._done],
      outputs=[self._rng],
      device=self._wp_device,
    )
