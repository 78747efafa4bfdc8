"""The command line's parsing: one-line parse errors, the flags tyro makes, help text for every option."""

import re

import pytest

from diayn_warp.cli import main
from tests.cli_errors import one_line_error as _one_line_error


def test_help_needs_no_gl_backend():
  for command in ("render", "report"):
    with pytest.raises(SystemExit) as exit_:
      main([command, "--help"])
    assert exit_.value.code == 0


@pytest.mark.parametrize(
  "argv, message",
  [
    (
      ["trian"],
      "unknown command 'trian'; did you mean train? the commands are train, export, best-skill, finetune, "
      "hrl, imitate, make-experts, render, report, bench-env (see diayn-warp --help)",
    ),
    (
      [],
      "no command given; choose one of train, export, best-skill, finetune, hrl, imitate, make-experts, render, "
      "report, bench-env (see diayn-warp --help)",
    ),
    (
      ["train", "--wrolds", "3"],
      "unknown option for train: --wrolds (did you mean --worlds?) (see diayn-warp train --help)",
    ),
    (
      ["train", "--no-exprot"],
      "unknown option for train: --no-exprot (did you mean --no-export?) (see diayn-warp train --help)",
    ),
    (
      ["train", "--sac.lrr=3"],
      "unknown option for train: --sac.lrr=3 (did you mean --sac.lr?) (see diayn-warp train --help)",
    ),
    (
      ["export", "run", "--out", "a.skills", "--sac.lr", "3"],
      "unknown option for export: --sac.lr (see diayn-warp export --help)",
    ),
    (["train", "--worlds", "abc"], "--worlds takes an integer, not 'abc' (see diayn-warp train --help)"),
    (["train", "--sac.lr=fast"], "--sac.lr takes a number, not 'fast' (see diayn-warp train --help)"),
    (
      ["train", "--sac.hidden", "3", "x"],
      "--sac.hidden takes integers, not 'x' (in '3 x') (see diayn-warp train --help)",
    ),
    (["train", "--sac.hidden", "a", "b"], "--sac.hidden takes integers, not 'a b' (see diayn-warp train --help)"),
    (["train", "--worlds"], "--worlds needs a value (see diayn-warp train --help)"),
    (
      ["train", "--sac.update-order", "bogus"],
      "--sac.update-order takes one of simultaneous, sequential, not 'bogus' (see diayn-warp train --help)",
    ),
    (["export"], "missing RUN|CHECKPOINT|BUNDLE and --out (see diayn-warp export --help)"),
    (["hrl", "--task", "point_nav_goal"], "missing BUNDLE (see diayn-warp hrl --help)"),
    (["report"], "missing RUN (see diayn-warp report --help)"),
    # an unknown flag behind a missing argument is named first
    (
      ["best-skill", "b.skills", "--tsk", "run"],
      "unknown option for best-skill: --tsk (did you mean --task?); missing --task (see diayn-warp best-skill --help)",
    ),
    (
      ["export", "--bogus"],
      "unknown option for export: --bogus; missing RUN|CHECKPOINT|BUNDLE (see diayn-warp export --help)",
    ),
    (
      ["train", "--seed", "1", "--seed", "abc"],
      "--seed takes an integer, not 'abc' (see diayn-warp train --help)",
    ),  # the last counts
    (["train", "--seed="], "--seed needs a value (see diayn-warp train --help)"),
    (
      ["train", "--progress", "yes"],
      "--progress is a switch and takes no value (got 'yes'); use --progress or "
      "--no-progress (see diayn-warp train --help)",
    ),
    (
      ["train", "--sac.autotune-alpha=yes"],
      "--sac.autotune-alpha is a switch and takes no value (got 'yes'); use "
      "--sac.autotune-alpha or --sac.no-autotune-alpha (see diayn-warp train --help)",
    ),
    (["--seed", "1", "train"], "options go after the command: diayn-warp train --seed ... (see diayn-warp --help)"),
    (
      ["--out", "a.skills", "export", "run"],
      "options go after the command: diayn-warp export --out ... (see diayn-warp --help)",
    ),
    (["train", "--bogus"], "unknown option for train: --bogus (see diayn-warp train --help)"),  # no far-fetched guess
    (
      ["train", "--sac.alpha", "auto"],
      "--sac.alpha takes a number, not 'auto'; to tune it, pass --sac.autotune-alpha (see diayn-warp train --help)",
    ),
    (
      ["train", "--alpha", "auto"],
      "unknown option for train: --alpha (to tune it, pass --sac.autotune-alpha) (see diayn-warp train --help)",
    ),
    (["train", "--sac"], "unknown option for train: --sac (a group: use --sac.NAME) (see diayn-warp train --help)"),
    (
      ["train", "--sac.alpha", "Auto"],
      "--sac.alpha takes a number, not 'Auto'; to tune it, pass --sac.autotune-alpha (see diayn-warp train --help)",
    ),
    (
      ["train", "--wrolds", "3", "--bogus"],
      "unknown options for train: --wrolds (did you mean --worlds?), --bogus (see diayn-warp train --help)",
    ),
    # a switch before an unknown flag: the flag is not the switch's value
    (
      ["train", "--progress", "--wrolds", "3"],
      "unknown option for train: --wrolds (did you mean --worlds?) (see diayn-warp train --help)",
    ),
    (
      ["train", "--sac.hidden", "3", "1.5"],
      "--sac.hidden takes integers, not '1.5' (in '3 1.5') (see diayn-warp train --help)",
    ),
    (
      ["export", "--out=a.skills", "--bogus"],
      "unknown option for export: --bogus; missing RUN|CHECKPOINT|BUNDLE (see diayn-warp export --help)",
    ),
  ],
)
def test_parse_errors_are_one_line_with_the_fix(argv, message, capsys, tmp_path, monkeypatch):
  assert _one_line_error(capsys, argv, tmp_path, monkeypatch) == message


def test_a_refusal_without_words_of_ours_is_tyros_own_message_in_one_line(capsys, tmp_path, monkeypatch):
  from diayn_warp import cli_parse

  monkeypatch.setattr(cli_parse, "_line", lambda *args: None)  # a refusal these words do not cover
  line = _one_line_error(capsys, ["train", "--worlds", "abc"], tmp_path, monkeypatch)
  assert line.startswith("Error parsing --worlds: ") and line.endswith("(see diayn-warp train --help)"), line


def test_cli_parse_uses_no_private_tyro_module():
  import ast
  import inspect

  from diayn_warp import cli, cli_parse

  for module in (cli, cli_parse):
    tree = ast.parse(inspect.getsource(module))
    names = [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
    names += [
      f"{n.module}.{a.name}" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module for a in n.names
    ]
    assert not [name for name in names if name.startswith("tyro") and "._" in name], module.__name__


def test_the_flags_we_suggest_are_the_flags_tyro_makes():
  import warnings

  import tyro

  if not hasattr(tyro.extras, "get_parser"):
    pytest.skip("this tyro has no get_parser to list its flags")
  from diayn_warp.cli import _commands
  from diayn_warp.cli_parse import _flags_of

  for name, config in _commands().items():
    with warnings.catch_warnings():
      warnings.simplefilter("ignore", DeprecationWarning)  # get_parser is deprecated; fine for a check
      parser = tyro.extras.get_parser(config)
    made = {flag for action in parser._actions for flag in action.option_strings} - {"-h", "--help"}
    assert _flags_of(config) == made, name


def test_every_option_of_every_command_has_help_text():
  import dataclasses
  import inspect

  from diayn_warp.cli import _commands
  from diayn_warp.diayn import DiscriminatorConfig, SACConfig

  undocumented = []
  for config in [*_commands().values(), SACConfig, DiscriminatorConfig]:
    lines = inspect.getsource(config).splitlines()
    for field in dataclasses.fields(config):
      at = next(i for i, line in enumerate(lines) if re.match(rf"  {field.name}\s*:", line))
      group = field.default_factory is not dataclasses.MISSING  # --sac.* and --disc.*: checked as their own classes
      if not group and not lines[at + 1].strip().startswith('"""'):
        undocumented.append(f"{config.__name__}.{field.name}")
  assert undocumented == []


def test_the_train_help_states_the_device_presets():
  import inspect

  from diayn_warp.train.config import _PRESETS, TrainConfig

  source = inspect.getsource(TrainConfig)
  for name in _PRESETS["cpu"]:
    doc = re.search(rf'  {name}: .*\n  """(.*?)"""', source).group(1).replace(",", "")
    assert f"{_PRESETS['cuda'][name]} on CUDA" in doc and f"{_PRESETS['cpu'][name]} on CPU" in doc, name


def _help(capsys, argv) -> str:
  with pytest.raises(SystemExit) as exit_:
    main(argv)
  assert exit_.value.code == 0
  return re.sub(r"\x1b\[[0-9;]*m", "", capsys.readouterr().out)


@pytest.mark.parametrize(
  "command",
  ["train", "export", "best-skill", "finetune", "hrl", "imitate", "make-experts", "render", "report", "bench-env"],
)
def test_every_flag_shows_one_default(command, capsys):
  """A field whose default is None said its real default and then tyro's '(default: None)'."""
  text = _help(capsys, [command, "--help"])
  assert "(default: None)" not in text and "{None}|" not in text
  for piece in re.split(r"\s(?=--[a-z])", " ".join(text.split())):  # one flag's help, or part of it
    assert not ("(default:" in piece and re.search(r"[^(]default:", piece)), f"two defaults: {piece}"


def test_train_help_shows_the_common_flags_first_and_the_performance_switches_apart(capsys):
  lines = _help(capsys, ["train", "--help"]).splitlines()
  first_screen = "\n".join(lines[:40])
  for common in ("--env", "--skills", "--worlds", "--steps", "--device", "--out", "--run-name", "--resume"):
    assert common in first_screen, common
  # a flag's own line starts with it (help text that names a flag is indented past the flag column)
  flags = lambda part: {m.group(1).rstrip(",") for m in map(re.compile(r"^[│ ]{0,2}(--[a-z][^ ]*)").match, part) if m}  # noqa: E731
  start = next(i for i, line in enumerate(lines) if "performance options" in line)
  main_box = flags(lines[: next(i for i, line in enumerate(lines) if "sac options" in line)])
  performance = flags(lines[start:])
  assert performance == {
    "--cuda-graphs",
    "--env-graph",
    "--tf32",
    "--bf16",
    "--compile-update",
    "--compile-autotune",
    "--cublaslt",
    "--torch-threads",
  }
  assert not performance & main_box and {"--env", "--steps", "--resume"} <= main_box


def test_the_grouped_switches_keep_their_flags_and_fields():
  from diayn_warp.cli import _PERFORMANCE, _commands
  from diayn_warp.cli_parse import parse
  from diayn_warp.train.config import TrainConfig

  commands = _commands()
  config = parse(
    commands,
    ["train", "--bf16", "--no-cuda-graphs", "--torch-threads", "3", "--sac.lr", "0.001", "--skills", "4"],
    "diayn-warp",
    "",
    groups={TrainConfig: {"performance": _PERFORMANCE}},
  )
  assert type(config) is TrainConfig and config.bf16 and not config.cuda_graphs and config.torch_threads == 3
  assert config.sac.lr == 0.001 and config.skills == 4 and config.steps is None and config.env_graph
  assert (
    parse(commands, ["train"], "diayn-warp", "", groups={TrainConfig: {"performance": _PERFORMANCE}}) == TrainConfig()
  )


def test_a_limit_declared_beside_a_field_is_checked_and_kept_out_of_the_help():
  import dataclasses
  from typing import Annotated

  from diayn_warp.checks import Limit, check_limits
  from diayn_warp.train import TrainConfig

  @dataclasses.dataclass
  class Config:
    count: Annotated[int, Limit(low=1)] | None = None
    rate: Annotated[float, Limit(low=0, high=1, high_open=True)] = 0.5

  check_limits(Config())  # None: a default applies later
  with pytest.raises(ValueError, match=r"^--count must be >= 1 \(got 0\)$"):
    check_limits(Config(count=0))
  with pytest.raises(ValueError, match=r"^--x.rate must be in \[0, 1\) \(got nan\)$"):
    check_limits(Config(rate=float("nan")), "x.")
  # A config built in Python is refused as the command line's is.
  with pytest.raises(ValueError, match=r"^--keep-checkpoints must be >= 1 \(got 0\)$"):
    TrainConfig(keep_checkpoints=0, device="cpu").resolved()
