"""Command-line parsing with tyro, its parse errors as one line each (the house rule for bad input).

tyro parses. A command line it refuses (it draws a box and exits 2) is worded here in one line, from
the command line and the config it is for: an unknown command or option (with the nearest spelling),
a value that does not parse, a missing value or argument. One these words do not cover gets the
first line of tyro's box. Either way the exit code is 2 and there is no traceback.
"""

from __future__ import annotations

import contextlib
import dataclasses
import difflib
import io
import re
import sys
import types
import typing

import tyro

from diayn_warp.checks import flag

# Numbers whose 'auto' (as other SAC tools spell it, ent_coef='auto') is a switch of its own here.
_AUTO_SWITCHES = {"--sac.alpha": "--sac.autotune-alpha"}


class ParseError(Exception):
  """A command line tyro rejected, as one line."""


def parse(
  commands: dict[str, type],
  args: list[str] | None,
  prog: str,
  description: str,
  groups: dict[type, dict[str, tuple[str, tuple[str, ...]]]] | None = None,
  default=None,
):
  """The config of the chosen subcommand (args[0]); raises ParseError (one line) for a command line
  tyro refuses. `default`: a config of that subcommand whose values stand for the flags not given.

  tyro parses a view of each config (cli_view): one default per flag, and the fields `groups` names
  for a config shown under a heading of their own, flags unchanged."""
  args, groups = list(sys.argv[1:] if args is None else args), groups or {}
  views = {name: cli_view(config, groups.get(config, {})) for name, config in commands.items()}
  if default is None:
    run = lambda: tyro.extras.subcommand_cli_from_dict(views, args=args, prog=prog, description=description)  # noqa: E731
  else:
    view = views[args[0]]
    run = lambda: tyro.cli(view, args=args[1:], prog=f"{prog} {args[0]}", default=to_view(view, default))  # noqa: E731
  told = io.StringIO()  # what tyro prints to stderr: its error box, or warnings to pass on
  try:
    with contextlib.redirect_stderr(told):
      parsed = run()
  except SystemExit as exc:
    if exc.code in (0, None):  # --help
      sys.stderr.write(told.getvalue())
      raise
    where = f"{prog} {args[0]}" if args and args[0] in commands else prog
    raise ParseError(f"{_line(commands, prog, args) or _first_line(told.getvalue())} (see {where} --help)") from None
  sys.stderr.write(told.getvalue())
  return from_view(parsed)


def field_docs(config: type) -> dict[str, str]:
  """The docstrings under a dataclass's fields (what tyro shows as their help), by field name."""
  import ast
  import inspect
  import textwrap

  docs = {}
  for klass in reversed(config.__mro__):
    if not dataclasses.is_dataclass(klass):
      continue
    try:
      tree = ast.parse(textwrap.dedent(inspect.getsource(klass)))
    except (OSError, TypeError, SyntaxError):  # pragma: no cover - no source: no help
      continue
    body = tree.body[0].body
    for node, after in zip(body, body[1:]):
      if (
        isinstance(node, ast.AnnAssign)
        and isinstance(node.target, ast.Name)
        and isinstance(after, ast.Expr)
        and isinstance(after.value, ast.Constant)
        and isinstance(after.value.value, str)
      ):
        docs[node.target.id] = inspect.cleandoc(after.value.value)
  return docs


_METAVARS = {int: "INT", float: "FLOAT", str: "STR"}


def cli_view(config: type, groups: dict[str, tuple[str, tuple[str, ...]]] | None = None) -> type:
  """A dataclass tyro parses in place of `config`: each field's help its docstring, where the
  default is None (the docstring says what applies) no second "(default: None)" and no "{None}|"
  in the metavar; the fields of each group (name -> (heading text, fields)) in a nested dataclass
  whose flags keep their names (tyro.conf.OmitArgPrefixes), shown after the others. from_view
  turns a parsed view back into the config, to_view a config into a view."""
  groups = groups or {}
  hints = typing.get_type_hints(config, include_extras=True)
  docs = field_docs(config)
  grouped = {name: group for group, (_, names) in groups.items() for name in names}
  top, inner = [], {group: [] for group in groups}
  for field in dataclasses.fields(config):
    hint, doc = hints[field.name], docs.get(field.name, "")
    if dataclasses.is_dataclass(_plain(hint)):
      view = cli_view(_plain(hint))
      default = field.default_factory() if field.default_factory is not dataclasses.MISSING else field.default
      spec = (
        field.name,
        view,
        dataclasses.field(default_factory=lambda view=view, default=default: to_view(view, default)),
      )
    else:
      arg = dict(help=doc) if doc else {}
      # The docstring's own "default: ..." stands where tyro's "(default: None)" or "(default: )"
      # would (tyro joins help and hint with a space: an empty hint would leave one at the end).
      head, said, rest = doc.rpartition("default:")
      if said and head.strip():
        arg.update(help=head.rstrip(), help_behavior_hint=said + rest)
      elif field.default is None:
        arg["help_behavior_hint"] = "(unset by default)"
      if field.default is None:
        plain = [_plain(t) for t in typing.get_args(hint) if t is not type(None)]  # Annotated[int, Limit]
        if len(plain) == 1 and plain[0] in _METAVARS:
          arg["metavar"] = _METAVARS[plain[0]]
        elif len(plain) == 1 and typing.get_origin(plain[0]) is tuple and Ellipsis not in typing.get_args(plain[0]):
          arg["metavar"] = " ".join(_METAVARS.get(t, "VALUE") for t in typing.get_args(plain[0]))  # "INT INT"
      default = {"default": field.default} if field.default is not dataclasses.MISSING else {}
      if field.default_factory is not dataclasses.MISSING:
        default = {"default_factory": field.default_factory}
      spec = (field.name, typing.Annotated[hint, tyro.conf.arg(**arg)], dataclasses.field(**default))
    (inner[grouped[field.name]] if field.name in grouped else top).append(spec)
  for group, (heading, _) in groups.items():
    view = dataclasses.make_dataclass(f"{config.__name__}_{group}", inner[group])
    view.__doc__ = heading
    top.append((group, typing.Annotated[view, tyro.conf.OmitArgPrefixes], dataclasses.field(default_factory=view)))
  view = dataclasses.make_dataclass(config.__name__, top)
  view.__doc__, view._config, view._groups = config.__doc__, config, dict(groups)
  return view


def to_view(view: type, config) -> object:
  """The view (of cli_view) that stands for `config`."""
  values = {}
  for field in dataclasses.fields(view):
    kind = _plain(field.type)
    if field.name in view._groups:
      values[field.name] = kind(**{f.name: getattr(config, f.name) for f in dataclasses.fields(kind)})
    elif hasattr(kind, "_config"):
      values[field.name] = to_view(kind, getattr(config, field.name))
    else:
      values[field.name] = getattr(config, field.name)
  return view(**values)


def from_view(parsed):
  """The config a parsed view stands for (nested views and groups included)."""
  config, groups = parsed._config, parsed._groups
  values = {}
  for field in dataclasses.fields(parsed):
    value = getattr(parsed, field.name)
    if field.name in groups:
      values.update({f.name: getattr(value, f.name) for f in dataclasses.fields(value)})
    elif hasattr(type(value), "_config"):
      values[field.name] = from_view(value)
    else:
      values[field.name] = value
  return config(**values)


_WORDS = {int: ("an integer", "integers"), float: ("a number", "numbers"), str: ("a string", "strings")}


@dataclasses.dataclass
class _Option:
  """A field as the command line spells it (its flag, or a positional's metavar) and the values it takes."""

  spelled: str
  item: object  # the type of one value
  many: bool  # a tuple: any number of values
  optional: bool  # None is a value too
  required: bool
  positional: bool

  def __post_init__(self):
    literal = typing.get_origin(self.item) is typing.Literal
    self.choices = (
      ["True", "False"] if self.item is bool else [str(c) for c in typing.get_args(self.item)] if literal else None
    )
    self.switch = self.item is bool and not (self.many or self.optional)

  def takes(self, token: str) -> bool:
    if self.optional and token == "None":
      return True
    if self.choices is not None:
      return token in self.choices
    try:
      (self.item if self.item in (int, float) else str)(token)
    except ValueError:
      return False
    return True

  def what(self) -> str:
    if self.choices is not None:
      return f"one of {', '.join(self.choices + ['None'] * self.optional)}"
    one, several = _WORDS.get(self.item, _WORDS[str])
    return several if self.many else one


def _plain(hint):
  return typing.get_args(hint)[0] if typing.get_origin(hint) is typing.Annotated else hint


def _options(config: type, prefix: str = "") -> list[_Option]:
  """The options and positionals tyro makes of a config dataclass (nested ones as --outer.inner), in field order."""
  options = []
  hints = typing.get_type_hints(config, include_extras=True)
  for field in dataclasses.fields(config):
    hint, inner = hints[field.name], _plain(hints[field.name])
    if dataclasses.is_dataclass(inner):
      options += _options(inner, f"{prefix}{field.name}.")
      continue
    markers = typing.get_args(hint)[1:] if hint is not inner else ()
    parts = typing.get_args(inner) if typing.get_origin(inner) in (typing.Union, types.UnionType) else (inner,)
    kind = _plain(next(part for part in parts if part is not type(None)))  # Annotated[int, Limit] | None
    many = typing.get_origin(kind) is tuple
    positional = any(m is tyro.conf.Positional or getattr(m, "__name__", "") == "Positional" for m in markers)
    metavar = next((m.metavar for m in markers if getattr(m, "metavar", None)), field.name.upper())
    required = field.default is dataclasses.MISSING and field.default_factory is dataclasses.MISSING
    options.append(
      _Option(
        metavar if positional else flag(prefix + field.name),
        typing.get_args(kind)[0] if many else kind,
        many,
        type(None) in parts,
        required,
        positional,
      )
    )
  return options


def _flags_of(config: type) -> set[str]:
  """The --flags tyro makes of a config dataclass: nested ones as --outer.inner, switches with their --no- forms."""
  named = [o for o in _options(config) if not o.positional]
  return {o.spelled for o in named} | {_switch_forms(o.spelled)[1] for o in named if o.switch}


def _canonical(name: str) -> str:
  """An option as its flag is spelled: tyro takes - or _ in names (--eval_steps)."""
  return name[:2] + name[2:].replace("_", "-")


def _flag_like(token: str) -> bool:
  """Whether tyro reads the token as an option, not a value (a negative number is a value)."""
  rest = token[1:]
  number = rest[:1].isdigit() or rest[:1] == "." or rest.lower() in ("inf", "infinity", "nan")
  return token.startswith("-") and rest != "" and (rest.startswith("-") or not number)


def _line(commands: dict[str, type], prog: str, args: list[str]) -> str | None:
  """The one line for a command line tyro refused; None where these words have none for it."""
  if not args:
    return f"no command given; choose one of {', '.join(commands)}"
  command = args[0]
  if command not in commands:
    later = next((a for a in args if a in commands), None)
    if command.startswith("-") and later is not None:  # `--out a.skills export RUN`
      return f"options go after the command: {prog} {later} {command} ..."
    close = difflib.get_close_matches(command, list(commands), n=1)
    hint = f"did you mean {close[0]}? " if close else ""
    return f"unknown command {command!r}; {hint}the commands are {', '.join(commands)}"
  options = _options(commands[command])
  named = {o.spelled: o for o in options if not o.positional}
  named.update({_switch_forms(o.spelled)[1]: o for o in options if o.switch})
  positionals = [o for o in options if o.positional]
  unknown, extra, switched, given, placed, tokens, i = [], [], [], {}, 0, args[1:], 0
  while i < len(tokens):
    token, before = tokens[i], named.get(_canonical(tokens[i - 1])) if i else None
    i += 1
    if token in ("-h", "--help"):
      continue
    if not _flag_like(token):
      if placed < len(positionals):
        given[positionals[placed].spelled], placed = [token], placed + 1
      elif before is not None and before.switch:  # `--progress yes`: tyro passes on the value
        switched.append((_canonical(tokens[i - 2]), token))
      else:
        extra.append(token)
      continue
    name, eq, value = token.partition("=")
    option = named.get(_canonical(name))
    if option is None:
      unknown.append(token)
    elif option.switch:
      if eq:
        switched.append((_canonical(name), value))
    else:
      values = [value] if eq else []
      while i < len(tokens) and not _flag_like(tokens[i]) and (option.many or not (eq or values)):
        values.append(tokens[i])
        i += 1
      given.pop(option.spelled, None)  # the last one counts, in its place
      given[option.spelled] = values
  missing = [o.spelled for o in options if o.required and o.spelled not in given]
  needs = [
    spelled
    for spelled, values in given.items()
    if spelled in named and (values == [""] or values == [] and not named[spelled].many)
  ]
  words = []
  if unknown:
    words.append(_unknown(command, unknown, named, args))
  elif switched:
    switch, value = switched[0]
    on, off = _switch_forms(switch)
    words.append(f"{switch} is a switch and takes no value (got {value!r}); use {on} or {off}")
  elif extra:
    words.append(f"unknown argument{'s' if len(extra) > 1 else ''} for {command}: {', '.join(extra)}")
  if needs:
    words.append(f"{needs[0]} needs a value")
  elif missing:  # behind an unknown option (the likelier mistake), the first thing missing
    words.append(f"missing {' and '.join(missing[:1] if words else missing)}")
  if words:
    return "; ".join(words)
  for spelled, values in given.items():
    option = named.get(spelled)
    bad = [v for v in values if option is not None and not option.takes(v)]
    if not bad:
      continue
    if len(values) > 1 and len(bad) < len(values):  # name the culprits of a list ('3 x': x)
      return f"{spelled} takes {option.what()}, not {' '.join(bad)!r} (in {' '.join(values)!r})"
    auto = _AUTO_SWITCHES.get(spelled) if [v.lower() for v in values] == ["auto"] else None
    return f"{spelled} takes {option.what()}, not {' '.join(values)!r}" + (f"; to tune it, pass {auto}" if auto else "")
  return None


def _unknown(command: str, tokens: list[str], named: dict[str, _Option], args: list[str]) -> str:
  words = []
  for token in tokens:
    hint = _hint(token, set(named))
    auto = _AUTO_SWITCHES.get(hint.removeprefix("did you mean ").rstrip("?"))
    if auto and [t.lower() for t in values_of(args, token.split("=", 1)[0])] == ["auto"]:
      hint = f"to tune it, pass {auto}"  # `--alpha auto`, as other SAC tools spell it
    words.append(f"{token} ({hint})" if hint else token)
  return f"unknown option{'s' if len(tokens) > 1 else ''} for {command}: {', '.join(words)}"


def _first_line(box: str) -> str:
  """The first line of what tyro's error box says, below its title."""
  lines = [
    line
    for line in (raw.strip(" │╭╮╰╯─") for raw in re.sub(r"\x1b\[[0-9;]*m", "", box).splitlines())
    if line.strip("-─")
  ]
  return lines[1] if len(lines) > 1 else lines[0] if lines else "the command line was refused"


def values_of(args: list[str], spelled: str) -> list[str]:
  """The tokens the user gave after the last `spelled` flag (or `spelled=`): argparse keeps the last."""
  for i in reversed(range(len(args))):
    token = args[i]
    if token.startswith(spelled + "="):
      return [token.split("=", 1)[1]]
    if token == spelled:
      values = []
      for value in args[i + 1 :]:
        if value.startswith("--"):
          break
        values.append(value)
      return values
  return []


def _hint(token: str, known: set[str]) -> str:
  """'did you mean --x?', or for a group name alone ('--sac') how to spell its flags; '' if none is close."""
  name = token.split("=", 1)[0].lstrip("-")
  if any(option.startswith(f"--{name}.") for option in known):
    return f"a group: use --{name}.NAME"
  # without the shared dashes, which make unrelated short flags look close
  close = difflib.get_close_matches(name, [option[2:] for option in known], n=1, cutoff=0.7)
  return f"did you mean --{close[0]}?" if close else ""


def _switch_forms(switch: str) -> tuple[str, str]:
  """(on, off) spellings of a switch from either: --b / --no-b, --a.b / --a.no-b (tyro's)."""
  group, _, leaf = switch[2:].rpartition(".")
  name = (f"{group}." if group else "") + leaf.removeprefix("no-")
  return flag(name), flag(name, False)
