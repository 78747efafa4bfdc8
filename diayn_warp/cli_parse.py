"""Command-line parsing with tyro, its parse errors as one line each (the house rule for bad input).

tyro draws a multi-line box for a bad flag. Where this tyro has its parse-error hook
(`tyro._errors.on_parse_error`, 1.0 on, marked unstable by tyro), the hook turns the common cases
into one line naming the problem and the fix; any other case, or a tyro without the hook, keeps
tyro's box. Either way the exit code is 2 and there is no traceback.
"""

from __future__ import annotations

import dataclasses
import difflib
import typing

import tyro

from diayn_warp.checks import flag

# Numbers whose 'auto' (as other SAC tools spell it, ent_coef='auto') is a switch of its own here.
_AUTO_SWITCHES = {"--sac.alpha": "--sac.autotune-alpha"}


class ParseError(Exception):
  """A command line tyro rejected, as one line."""


def parse(commands: dict[str, type], args: list[str] | None, prog: str, description: str,
          groups: dict[type, dict[str, tuple[str, tuple[str, ...]]]] | None = None):  # fmt: skip
  """The config of the chosen subcommand; raises ParseError (one line) for the parse errors it words.

  tyro parses a view of each config (cli_view): one default per flag, and the fields `groups` names
  for a config shown under a heading of their own, flags unchanged."""
  groups = groups or {}
  views = {name: cli_view(config, groups.get(config, {})) for name, config in commands.items()}
  try:
    from tyro import _errors
  except ImportError:  # pragma: no cover - a tyro without the hook: its own boxes
    _errors = None
  if _errors is None or not hasattr(_errors, "on_parse_error"):  # pragma: no cover
    parsed = tyro.extras.subcommand_cli_from_dict(views, args=args, prog=prog, description=description)
  else:
    words = _ErrorWords(commands, prog, list(args or []))
    with _errors.on_parse_error(words):
      parsed = tyro.extras.subcommand_cli_from_dict(views, args=args, prog=prog, description=description)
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
      if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and isinstance(after, ast.Expr)
          and isinstance(after.value, ast.Constant) and isinstance(after.value.value, str)):  # fmt: skip
        docs[node.target.id] = inspect.cleandoc(after.value.value)
  return docs


_METAVARS = {int: "INT", float: "FLOAT", str: "STR"}


def cli_view(config: type, groups: dict[str, tuple[str, tuple[str, ...]]] | None = None) -> type:
  """A dataclass tyro parses in place of `config`: each field's help its docstring, where the
  default is None (the docstring says what applies) no second "(default: None)" and no "{None}|"
  in the metavar; the fields of each group (name -> (heading text, fields)) in a nested dataclass
  whose flags keep their names (tyro.conf.OmitArgPrefixes), shown after the others. from_view
  turns a parsed view back into the config."""
  groups = groups or {}
  hints = typing.get_type_hints(config, include_extras=True)
  docs = field_docs(config)
  grouped = {name: group for group, (_, names) in groups.items() for name in names}
  top, inner = [], {group: [] for group in groups}
  for field in dataclasses.fields(config):
    hint, doc = hints[field.name], docs.get(field.name, "")
    inner_type = typing.get_args(hint)[0] if typing.get_origin(hint) is typing.Annotated else hint
    if dataclasses.is_dataclass(inner_type):
      view = cli_view(inner_type)
      default = field.default_factory() if field.default_factory is not dataclasses.MISSING else field.default
      spec = (
        field.name,
        view,
        dataclasses.field(default_factory=lambda view=view, default=default: _to_view(view, default)),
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
        plain = [t for t in typing.get_args(hint) if t is not type(None)]
        if len(plain) == 1 and plain[0] in _METAVARS:
          arg["metavar"] = _METAVARS[plain[0]]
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


def _to_view(view: type, config) -> object:
  return view(**{f.name: getattr(config, f.name) for f in dataclasses.fields(config)})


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


class _ErrorWords:
  """The hook: raises ParseError with one line for the events it knows, returns None for the rest."""

  def __init__(self, commands: dict[str, type], prog: str, args: list[str]):
    self.commands, self.prog, self.args = commands, prog, args

  def __call__(self, event) -> None:
    try:
      line = self._line(event)
    except Exception:  # tyro's event fields may change in any release: then its own box
      return None
    if line is not None:
      raise ParseError(f"{line} (see {self._help()})")

  def _line(self, event) -> str | None:
    from tyro import _errors

    if isinstance(event, _errors.UnrecognizedArgs):
      return self._unrecognized(event.tokens)
    if isinstance(event, _errors.MissingSubcommand):
      return f"no command given; choose one of {', '.join(self.commands)}"
    if isinstance(event, _errors.InvalidChoice):
      return f"{_flag(event.argument)} takes one of {', '.join(map(str, event.choices))}, not {event.value!r}"
    if isinstance(event, (_errors.MissingArgs, _errors.BadValue)):
      misplaced = self._option_before_command()
      if misplaced:  # `--out a.skills export RUN`: the flag went to the top level, so the command lacks it
        return misplaced
      unknown = self._unknown_flags()
      if isinstance(event, _errors.MissingArgs):
        line = f"missing {' and '.join(_flag(arg_ctx.arg) for arg_ctx in event.missing_arguments)}"
      elif event.offending_value is None:
        spelled = _flag(event.argument)
        line = f"{spelled} needs a value" if spelled.startswith("-") else f"missing {spelled}"  # a positional
      else:
        line = f"{_flag(event.argument)} cannot be set on the command line (got {event.offending_value!r})"
      # an unknown flag is the likelier mistake: name it first ('export --bogus' is not a missing source)
      return f"{self._unrecognized(unknown)}; {line}" if unknown else line
    if isinstance(event, _errors.InstantiationFailure) and event.argument is not None:
      spelled = _flag(event.argument)
      given = self._values_of(spelled)
      if not given or given == [""]:
        return f"{spelled} needs a value"
      kind = _metavar(event.argument)
      bad = [token for token in given if not _parses_as(token, event.argument)]
      if len(given) > 1 and 0 < len(bad) < len(given):  # name the culprits of a list ('3 x': x)
        return f"{spelled} takes {kind}, not {' '.join(bad)!r} (in {' '.join(given)!r})"
      auto = _AUTO_SWITCHES.get(spelled) if [t.lower() for t in given] == ["auto"] else None
      return f"{spelled} takes {kind}, not {' '.join(given)!r}" + (f"; to tune it, pass {auto}" if auto else "")
    return None

  def _unknown_flags(self) -> list[str]:
    """Flags on the command line that its command lacks: behind a missing argument, they are the
    likelier mistake (tyro reads 'export --bogus' as a source that lacks its value)."""
    command = self._command()
    if command is None:
      return []
    known = _flags_of(self.commands[command]) | {"-h", "--help"}
    return [t for t in self.args[1:] if t.startswith("-") and t.split("=", 1)[0] not in known]

  def _option_before_command(self) -> str | None:
    """The line for a command line that starts with an option and names its command later."""
    later = next((a for a in self.args if a in self.commands), None)
    if self.args and self.args[0].startswith("-") and later is not None:
      return f"options go after the command: {self.prog} {later} {self.args[0]} ..."
    return None

  def _unrecognized(self, tokens: list[str]) -> str:
    command = self._command()
    if command is None:
      token = tokens[0]
      misplaced = self._option_before_command()
      if misplaced and token == self.args[0]:
        return misplaced
      close = difflib.get_close_matches(token, list(self.commands), n=1)
      hint = f"did you mean {close[0]}? " if close else ""
      return f"unknown command {token!r}; {hint}the commands are {', '.join(self.commands)}"
    known = _flags_of(self.commands[command])
    switches = {name for name in known if set(_switch_forms(name)) <= known}
    for token in tokens:  # a value after a switch, `--progress yes` or `--progress=yes`: tyro passes on the value
      before = self._token_before(token)
      if not token.startswith("-") and before in switches:
        on, off = _switch_forms(before)
        return f"{before} is a switch and takes no value (got {token!r}); use {on} or {off}"
    flags = [t for t in tokens if t.startswith("-")]
    words = []
    for token in flags or tokens:
      hint = _hint(token, known) if token.startswith("-") else ""
      auto = _AUTO_SWITCHES.get(hint.removeprefix("did you mean ").rstrip("?"))
      if auto and [t.lower() for t in values_of(self.args, token.split("=", 1)[0])] == ["auto"]:
        hint = f"to tune it, pass {auto}"  # `--alpha auto`, as other SAC tools spell it
      words.append(f"{token} ({hint})" if hint else token)
    what = "option" if flags else "argument"
    return f"unknown {what}{'s' if len(flags or tokens) > 1 else ''} for {command}: {', '.join(words)}"

  def _token_before(self, token: str) -> str | None:
    """The flag that `token` followed, as `--flag token` or `--flag=token`."""
    for i, arg in enumerate(self.args):
      if arg == token and i > 0:
        return self.args[i - 1]
      if arg.startswith("-") and arg.endswith("=" + token):
        return arg.split("=", 1)[0]
    return None

  def _command(self) -> str | None:
    return self.args[0] if self.args and self.args[0] in self.commands else None

  def _help(self) -> str:
    command = self._command()
    return f"{self.prog} {command} --help" if command else f"{self.prog} --help"

  def _values_of(self, spelled: str) -> list[str]:
    return values_of(self.args, spelled)


def fields_given(args: list[str]) -> set[str]:
  """The config fields a command line sets, as dotted field names: `--sac.lr 1e-3 --no-export
  --eval_steps=5` -> {"sac.lr", "export", "eval_steps"} (tyro takes - or _ in names)."""
  fields = set()
  for token in args:
    if token.startswith("--") and len(token) > 2:
      group, _, leaf = token[2:].split("=", 1)[0].rpartition(".")
      leaf = leaf[3:] if leaf.startswith(("no-", "no_")) else leaf
      fields.add(((f"{group}." if group else "") + leaf).replace("-", "_"))
  return fields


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


def _flag(argument) -> str:
  """The argument as the user spells it: its flags, or if positional its metavar (its name in
  capitals where the metavar is only a type)."""
  lowered = getattr(argument, "lowered", None)
  flags = list(getattr(lowered, "name_or_flags", None) or ())
  if flags and flags[0].startswith("-"):
    return "/".join(flags)
  metavar = str(getattr(lowered, "metavar", None) or "")
  if metavar and metavar not in ("STR", "INT", "FLOAT"):
    return metavar
  name = argument.display_name() if hasattr(argument, "display_name") else "argument"
  return name.upper()


def _metavar_of(argument) -> str:
  return str(getattr(getattr(argument, "lowered", None), "metavar", None) or "")


def _metavar(argument) -> str:
  metavar = _metavar_of(argument)
  for token, one, several in (
    ("INT", "an integer", "integers"),
    ("FLOAT", "a number", "numbers"),
    ("STR", "a string", "strings"),
  ):
    if token in metavar:
      return several if "..." in metavar else one
  return metavar or "a different value"


def _parses_as(token: str, argument) -> bool:
  """Whether `token` reads as one value of the argument's type (INT or FLOAT in its metavar); True
  where we cannot tell."""
  metavar = _metavar_of(argument)
  parse = int if "INT" in metavar else float if "FLOAT" in metavar else None
  if parse is None:
    return True
  try:
    parse(token)
  except ValueError:
    return False
  return True


def _flags_of(config: type, prefix: str = "") -> set[str]:
  """The --flags tyro makes of a config dataclass: nested dataclasses as --outer.inner, switches
  with their --no- forms."""
  flags = set()
  hints = typing.get_type_hints(config, include_extras=True)
  for field in dataclasses.fields(config):
    hint = hints.get(field.name, field.type)
    if _is_positional(hint):
      continue
    name = prefix + field.name
    inner = typing.get_args(hint)[0] if typing.get_origin(hint) is typing.Annotated else hint
    if dataclasses.is_dataclass(inner):
      flags |= _flags_of(inner, name + ".")
      continue
    flags.add(flag(name))
    if inner is bool:
      flags.add(flag(name, False))
  return flags


def _is_positional(hint) -> bool:
  return typing.get_origin(hint) is typing.Annotated and any(
    marker is tyro.conf.Positional or getattr(marker, "__name__", "") == "Positional"
    for marker in typing.get_args(hint)[1:]
  )
