import pytest
import warp as wp

from diayn_warp import cpu_threads
from diayn_warp.viz.gl import NoGLError, choose_backend

# torch's CPU threads as the commands set them beside Warp's single-threaded kernels
# (DIAYN_WARP_TORCH_THREADS, else 1): on a busy 2-core machine torch's default of one per core
# made the suite many times slower.
cpu_threads.use_for("cpu")


# Module-load timings from Warp's kernel cache drown test output; keep warnings.
wp.config.quiet = True
wp.config.log_level = wp.LOG_WARNING

# mujoco picks its offscreen GL backend at import: choose one now (OSMesa on CPU) if installed.
try:
  GL_BACKEND = choose_backend()
except NoGLError:
  GL_BACKEND = None

# After the GL backend (importing the sim imports mujoco): MuJoCo's warnings (Gymnasium's own
# half_cheetah in the parity tests) to the log, not to MUJOCO_LOG.TXT in the working directory.
from diayn_warp.sim import quiet  # noqa: E402

quiet.route_mujoco_warnings()

# pytest-xdist (--dist loadgroup, pyproject.toml) spreads single tests over its workers; the tests of
# one group stay on one worker, so a costly shared fixture is built once: the six-skill run behind
# three files, the two-rank session, and each file's module fixture.
_XDIST_GROUPS = {"test_diayn": "six_skills", "test_hrl": "six_skills", "test_uses": "six_skills"}
_XDIST_GROUPS.update(
  {name: name for name in ("test_distributed", "test_export", "test_sim", "test_skill_library", "test_viz")}
)


def pytest_collection_modifyitems(items):
  for item in items:
    group = _XDIST_GROUPS.get(item.module.__name__.rpartition(".")[2])
    if group is not None:
      item.add_marker(pytest.mark.xdist_group(group))


@pytest.fixture(scope="session")
def trained(tmp_path_factory):
  """A tiny point_nav run trained on the CPU (4 skills) and its exported bundle: (RunResult, bundle path)."""
  from diayn_warp.bundle import export
  from diayn_warp.diayn import DiscriminatorConfig, SACConfig
  from diayn_warp.train import TrainConfig, train

  out = tmp_path_factory.mktemp("runs")
  cfg = TrainConfig(
    env="point_nav",
    device="cpu",
    out=str(out),
    run_name="tiny",
    skills=4,
    steps=1_600,
    learning_starts=400,
    batch_size=64,
    log_interval=800,
    eval_steps=20,
    eval_episodes_per_skill=1,
    progress=False,
    sac=SACConfig(hidden=(64, 64)),
    disc=DiscriminatorConfig(hidden=(64, 64)),
  )
  result = train(cfg)
  bundle = export(result.run_dir, result.run_dir / "library.skills")
  return result, bundle


@pytest.fixture(scope="session")
def six_skills(tmp_path_factory):
  """Six point_nav skills trained for 9,600 env steps (the CPU defaults otherwise), the same agent's
  evaluation before its first step, and the run's bundle: (untrained record, RunResult, bundle path).
  One run for the learning tests (test_diayn) and the uses' tests, which read the bundle."""
  from diayn_warp.bundle import export
  from diayn_warp.train import Runner
  from tests.run_configs import six_skills_config

  out = tmp_path_factory.mktemp("uses")
  runner = Runner(six_skills_config(out, "pn"))
  untrained = runner.evaluator.run()  # its own env and deterministic actions: the run is unchanged by it
  result = runner.train()
  return untrained, result, export(result.run_dir, out / "pn.skills")


@pytest.fixture(scope="session")
def bundle(six_skills):
  """The six skills' bundle, trained to normalized accuracy >= 0.9 (as test_diayn asserts)."""
  return six_skills[2]


@pytest.fixture
def unscoped_warp_launches(monkeypatch):
  """Names of the Warp kernels launched with no device, no stream and outside any wp.ScopedDevice.

  Such a launch runs on Warp's default device: the CPU here, but cuda:0 on a machine with a GPU,
  whatever device the arrays are on (an error for a CPU env there, or for one on cuda:1). CPU tests
  see no difference in the results, so they check where each launch was scoped instead."""
  depth, unscoped = [0], []

  class Tracked(wp.ScopedDevice):
    def __enter__(self):
      depth[0] += 1
      return super().__enter__()

    def __exit__(self, *exc):
      depth[0] -= 1
      return super().__exit__(*exc)

  launch = wp.launch

  def tracked_launch(kernel, *args, **kwargs):
    device, stream = (kwargs.get(key, args[i] if len(args) > i else None) for key, i in (("device", 5), ("stream", 6)))
    if not depth[0] and device is None and stream is None:
      unscoped.append(getattr(kernel, "key", str(kernel)))
    return launch(kernel, *args, **kwargs)

  monkeypatch.setattr(wp, "ScopedDevice", Tracked)
  monkeypatch.setattr(wp, "launch", tracked_launch)
  return unscoped
