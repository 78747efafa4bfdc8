"""Types of the simulation layer: what an environment is, declaratively.

An :class:`EnvSpec` holds everything that makes a batched env behave like its Gymnasium v5 twin:
the MJCF, frame_skip, observation layout, reset noise, health rules and task-reward weights. The
kernels in :mod:`diayn_warp.sim.kernels` read these numbers; nothing env-specific lives in code.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from collections.abc import Callable


class ObsSource(enum.IntEnum):
  """Where one observation entry is read from (MuJoCo data field)."""

  QPOS = 0
  QVEL = 1
  CFRC_EXT = 2  # per body, 6 components
  CINERT = 3  # per body, 10 components
  CVEL = 4  # per body, 6 components
  QFRC_ACTUATOR = 5


class NoiseKind(enum.IntEnum):
  """Distribution of the reset noise added to the initial state."""

  UNIFORM = 0  # U(-scale, scale)
  NORMAL = 1  # scale * N(0, 1)


class PositionSource(enum.IntEnum):
  """What the forward reward differentiates to get the x-y velocity."""

  QPOS = 0  # qpos[0] (and qpos[1] when planar_xy) - half_cheetah, hopper, walker2d, point_nav
  BODY_XPOS = 1  # xpos of the main body - ant
  MASS_CENTER = 2  # mass-weighted xipos - humanoid


@dataclasses.dataclass(frozen=True)
class ObsBlock:
  """A contiguous run of observation entries taken from one data field.

  For per-dof fields (qpos, qvel, qfrc_actuator) ``start`` is the first index kept; for per-body
  fields (cfrc_ext, cinert, cvel) it is the first body kept and every component is kept.
  """

  source: ObsSource
  start: int
  name: str
  clip: float = math.inf  # symmetric clip applied to every entry


@dataclasses.dataclass(frozen=True)
class HealthSpec:
  """Gymnasium v5 "is_healthy" rules; a rule with index -1 is off."""

  z_index: int = -1  # qpos index of the torso height
  z_range: tuple[float, float] = (-math.inf, math.inf)
  angle_index: int = -1  # qpos index of the torso pitch
  angle_range: tuple[float, float] = (-math.inf, math.inf)
  state_start: int = -1  # state_vector()[state_start:] must lie inside state_range
  state_range: tuple[float, float] = (-math.inf, math.inf)
  require_finite: bool = False  # ant: the whole state vector must be finite
  inclusive: bool = False  # ant uses <=, the others strict <
  terminate_when_unhealthy: bool = True


@dataclasses.dataclass(frozen=True)
class RewardSpec:
  """Weights of the Gymnasium v5 task-reward terms."""

  forward_weight: float = 1.0
  ctrl_cost_weight: float = 0.1
  healthy_reward: float = 0.0
  contact_cost_weight: float = 0.0
  contact_force_clip: float = math.inf  # ant clips cfrc_ext to [-1, 1] before squaring
  contact_cost_max: float = math.inf  # humanoid caps the contact cost at 10
  position_source: PositionSource = PositionSource.QPOS
  main_body: int = 1  # for BODY_XPOS


class MovingMeasure(enum.Enum):
  """What an evaluation measures of a skill to call it moving."""

  X_VELOCITY = "x_velocity"  # |mean x-velocity| over its rollouts (m/s): runners on a track
  END_DISTANCE = "end_distance"  # mean distance of its rollouts' ends from their starts (m): robots on a plane


@dataclasses.dataclass(frozen=True)
class MovingRule:
  """A skill counts as moving when its measure reaches the threshold."""

  measure: MovingMeasure
  threshold: float

  def describe(self) -> str:
    if self.measure is MovingMeasure.X_VELOCITY:
      return f"|mean x-velocity| >= {self.threshold:g} m/s"
    return f"end distance >= {self.threshold:g} m"


@dataclasses.dataclass(frozen=True)
class EnvSpec:
  """A registered environment: an MJCF plus its Gymnasium v5 semantics."""

  name: str
  load_xml: Callable[[], str]  # returns MJCF text
  frame_skip: int
  obs_blocks_fn: Callable[[bool], tuple[ObsBlock, ...]]  # include_xy -> layout
  reset_noise_scale: float
  qvel_noise: NoiseKind
  health: HealthSpec
  reward: RewardSpec
  nconmax: int  # contacts per world
  njmax: int  # constraint rows per world
  has_plane: bool = True  # x-y coverage makes sense
  planar_xy: bool = False  # qpos[0:2] are x and y (point_nav)
  gym_id: str | None = None  # the Gymnasium twin, for parity tests
  max_episode_steps: int = 1000  # Gymnasium v5's TimeLimit
  include_xy_default: bool = False
  needs_cfrc_ext: bool = False  # run rne_postconstraint after the physics steps
  # When an evaluated skill counts as moving (eval/moving_skills); the default suits a robot on a plane.
  moving: MovingRule = MovingRule(MovingMeasure.END_DISTANCE, 2.0)
  description: str = ""


class SimulationOverflowError(RuntimeError):
  """Contacts or constraint rows exceeded what was allocated per world."""


class UnknownEnvError(ValueError):
  """An env name that is not in the registry."""
