"""The observation layout of an env: one row per observation entry, read by the observe kernel."""

from __future__ import annotations

from typing import NamedTuple

import mujoco
import numpy as np

from diayn_warp.sim.types import EnvSpec, ObsBlock, ObsSource

_PER_BODY_WIDTH = {ObsSource.CFRC_EXT: 6, ObsSource.CINERT: 10, ObsSource.CVEL: 6}


class ObsEntry(NamedTuple):
  """One observation entry: where the observe kernel reads it and how it is clipped."""

  source: int  # an ObsSource
  index_a: int  # qpos / qvel index, or the body
  index_b: int  # the component within the body's block (0 for qpos / qvel)
  clip: float  # the symmetric bound (inf: none)
  name: str


def observation_layout(spec: EnvSpec, mjm: mujoco.MjModel, blocks: tuple[ObsBlock, ...]) -> list[ObsEntry]:
  """One ObsEntry per observation entry, in order."""
  rows = []
  for block in blocks:
    if block.source in _PER_BODY_WIDTH:
      for body in range(block.start, mjm.nbody):
        body_name = mujoco.mj_id2name(mjm, mujoco.mjtObj.mjOBJ_BODY, body) or f"body{body}"
        for k in range(_PER_BODY_WIDTH[block.source]):
          rows.append(ObsEntry(int(block.source), body, k, block.clip, f"{block.name}:{body_name}[{k}]"))
    else:
      size = mjm.nq if block.source == ObsSource.QPOS else mjm.nv
      for i in range(block.start, size):
        rows.append(
          ObsEntry(int(block.source), i, 0, block.clip, f"{block.name}[{i}]:{_dof_name(mjm, block.source, i)}")
        )
  return rows


def _dof_name(mjm: mujoco.MjModel, source: ObsSource, index: int) -> str:
  """Name of the joint that owns qpos/qvel entry `index` (with the component for free joints)."""
  adr = mjm.jnt_qposadr if source == ObsSource.QPOS else mjm.jnt_dofadr
  joint = int(np.searchsorted(adr, index, side="right") - 1)
  name = mujoco.mj_id2name(mjm, mujoco.mjtObj.mjOBJ_JOINT, joint) or f"joint{joint}"
  offset = index - int(adr[joint])
  return name if offset == 0 and mjm.jnt_type[joint] in (2, 3) else f"{name}.{offset}"
