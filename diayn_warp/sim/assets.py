"""MJCF sources: Gymnasium's shipped assets (read in place, never copied) and our own point_nav."""

from __future__ import annotations

import functools
import hashlib
import pathlib
import re


@functools.cache
def gymnasium_asset_dir() -> pathlib.Path:
  """The folder of MJCF files inside the installed gymnasium package."""
  import gymnasium  # local import: only needed when a Gymnasium model is built

  path = pathlib.Path(gymnasium.__file__).parent / "envs" / "mujoco" / "assets"
  if not path.is_dir():
    raise FileNotFoundError(f"gymnasium's MuJoCo assets are missing at {path}; reinstall gymnasium==1.4.*")
  return path


def gymnasium_xml(filename: str) -> str:
  """Text of one of gymnasium's MJCF files."""
  return (gymnasium_asset_dir() / filename).read_text()


_SETTOTALMASS = re.compile(r'\s+settotalmass="([^"]*)"')


def compile_model(xml: str):
  """The mujoco.MjModel of an MJCF text. A `settotalmass` compiler attribute (half_cheetah's, which
  MuJoCo deprecates with a warning at every compile) is applied to the compiled model instead, as
  MuJoCo's warning advises: mj_setTotalmass then mj_setConst, the same masses and inertias bit for
  bit (tests/test_sim.py). The text itself, which bundles hash, stays as it is."""
  import mujoco

  match = _SETTOTALMASS.search(xml)
  if match is None:
    return mujoco.MjModel.from_xml_string(xml)
  model = mujoco.MjModel.from_xml_string(xml[: match.start()] + xml[match.end() :])
  total = float(match.group(1))
  if total > 0:  # MuJoCo's own rule: a value <= 0 leaves the masses as they are
    mujoco.mj_setTotalmass(model, total)
    mujoco.mj_setConst(model, mujoco.MjData(model))
  return model


def humanoid_xml() -> str:
  """Gymnasium's humanoid.xml with its PGS solver switched to Newton.

  MuJoCo-Warp implements only the CG and Newton solvers; with Newton the dynamics match the PGS
  original only approximately (same model, different constraint solver).
  """
  text = gymnasium_xml("humanoid.xml")
  patched, count = re.subn(r'solver="PGS"', 'solver="Newton"', text)
  if count != 1:
    raise ValueError('gymnasium\'s humanoid.xml no longer declares solver="PGS"; update humanoid_xml()')
  return patched


POINT_NAV_HALF_SIZE = 4.0  # metres from the centre to each wall

# A point mass on a bounded plane. Velocity actuators make the action a target velocity (m/s);
# joint limits are the walls, so no contacts are needed and a physics step stays cheap on CPU.
# With kv*dt/m = 0.5 the velocity closes half the gap to the target each 0.1 s step.
POINT_NAV_XML = f"""
<mujoco model="point_nav">
  <option timestep="0.1" gravity="0 0 0" integrator="Euler">
    <flag contact="disable"/>
  </option>
  <visual><global offwidth="640" offheight="480"/></visual>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1=".9 .9 .9" rgb2=".75 .8 .85" width="256" height="256"/>
    <material name="grid" texture="grid" texrepeat="8 8"/>
  </asset>
  <worldbody>
    <light pos="0 0 8" dir="0 0 -1"/>
    <camera name="top" pos="0 0 12" xyaxes="1 0 0 0 1 0"/>
    <geom name="floor" type="plane" size="{POINT_NAV_HALF_SIZE} {POINT_NAV_HALF_SIZE} 0.1" material="grid"
          contype="0" conaffinity="0"/>
    <body name="point" pos="0 0 0.1">
      <joint name="x" type="slide" axis="1 0 0" limited="true" range="-{POINT_NAV_HALF_SIZE} {POINT_NAV_HALF_SIZE}"/>
      <joint name="y" type="slide" axis="0 1 0" limited="true" range="-{POINT_NAV_HALF_SIZE} {POINT_NAV_HALF_SIZE}"/>
      <geom name="point" type="sphere" size="0.15" mass="1" rgba=".85 .3 .2 1" contype="0" conaffinity="0"/>
    </body>
  </worldbody>
  <actuator>
    <velocity name="vx" joint="x" kv="5" ctrlrange="-1 1" ctrllimited="true"/>
    <velocity name="vy" joint="y" kv="5" ctrlrange="-1 1" ctrllimited="true"/>
  </actuator>
</mujoco>
"""


def point_nav_xml() -> str:
  return POINT_NAV_XML


def mjcf_sha256(xml: str) -> str:
  """Hash of the MJCF text, recorded in skill bundles so a policy meets the body it was trained on."""
  return hashlib.sha256(xml.encode()).hexdigest()


HURDLE_HEIGHT = 0.25
HURDLE_SPACING = 3.0
HURDLE_COUNT = 30  # at x = 3, 6, ..., 90 m


def cheetah_hurdle_xml(count: int = HURDLE_COUNT) -> str:
  """Gymnasium's half_cheetah.xml with 0.25 m boxes across the track every 3 m along +x."""
  text = gymnasium_xml("half_cheetah.xml")
  boxes = "".join(
    f'\n    <geom name="hurdle{i}" type="box" pos="{HURDLE_SPACING * (i + 1):.2f} 0 {HURDLE_HEIGHT / 2}" '
    f'size="0.05 1 {HURDLE_HEIGHT / 2}" conaffinity="1" condim="3" rgba="0.7 0.3 0.2 1"/>'
    for i in range(count)
  )
  anchor = '<geom conaffinity="1" condim="3" material="MatPlane" name="floor"'
  if anchor not in text:
    raise ValueError("gymnasium's half_cheetah.xml has no floor geom where expected; update cheetah_hurdle_xml()")
  start = text.index(anchor)
  end = text.index("/>", start) + 2
  return text[:end] + boxes + text[end:]
