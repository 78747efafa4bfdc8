"""What the README and the docs promise a newcomer: two set-up commands, and run and test times
stated in one place with the commands that measured them."""

import pathlib
import re

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _section(text: str, heading: str) -> str:
  start = text.index(heading)
  rest = text[start + len(heading) :]
  end = re.search(r"^#{1,3} ", rest, re.M)
  return rest[: end.start()] if end else rest


def test_the_readme_keeps_exactly_two_set_up_commands():
  setup = _section((ROOT / "README.md").read_text(), "## Set-up")
  commands = [line.strip() for line in setup.splitlines() if line.startswith("    ")]
  assert commands == [
    "pip install torch==2.13.0 && pip install -e . && diayn-warp train",
    'pip install torch==2.13.0 && pip install -e ".[test]" && python -m pytest -q',
  ]
  assert commands[1] in (ROOT / ".ci" / "run").read_text()  # CI runs the README's test command


def test_run_and_test_times_are_stated_in_one_place_with_their_commands():
  """README said about 70 s for the default run, docs/results.md 31 s, a clean run took 80-104 s."""
  readme, results = (ROOT / "README.md").read_text(), (ROOT / "docs" / "results.md").read_text()
  duration = re.compile(r"about \d[\d.,]* ?(s|seconds|min|minutes)\b|\d+ s wall on an idle")
  assert not duration.search(_section(readme, "## Set-up")), (
    "a time in the README's set-up: state it in docs/benchmarks.md"
  )
  assert not duration.search(_section(results, "## CPU, point_nav")), (
    "the default run's time belongs in docs/benchmarks.md"
  )
  assert "docs/benchmarks.md#times-on-a-2-core-cpu" in readme
  times = _section((ROOT / "docs" / "benchmarks.md").read_text(), "## Times on a 2-core CPU")
  for command in ("diayn-warp train", "python -m pytest -q", "diayn-warp --help"):
    assert command in times, command
  assert re.search(r"20\d\d-\d\d-\d\d", times) and "2-core" in times
