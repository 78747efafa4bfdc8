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


class ParseError(Exception):
  """A command line tyro rejected, as one line."""


def parse(commands: dict[str, type], args: list[str] | None, prog: str, description: str):
  """The config of the chosen subcommand; raises ParseError (one line) for the parse errors it words."""
  try:
    from tyro import _errors
  except ImportError:  # pragma: no cover - a tyro without the hook: its own boxes
    _errors = None
  if _errors is None or not hasattr(_errors, "on_parse_error"):  # pragma: no cover
    return tyro.extras.subcommand_cli_from_dict(commands, args=args, prog=prog, description=description)
  words = _ErrorWords(commands, prog, list(args or []))
  with _errors.on_parse_error(words):
    return tyro.extras.subcommand_cli_from_dict(commands, args=args, prog=prog, description=description)


class _ErrorWords:
  """The hook: raises ParseError with one line for the events it knows, returns None for the rest."""

  def __init__(self, commands: dict[str, type], prog: str, args: list[str]):
    self.commands, self.prog, self.args = commands, prog, args

  def __call__(self, event) -> None:
    from tyro import _errors

    line = None
    if isinstance(event, _errors.UnrecognizedArgs):
      line = self._unrecognized(event.tokens)
    elif isinstance(event, _errors.MissingSubcommand):
      line = f"no command given; choose one of {', '.join(self.commands)}"
    elif isinstance(event, _errors.InvalidChoice):
      line = f"{_flag(event.argument)} takes one of {', '.join(event.choices)}, not {event.value!r}"
    elif isinstance(event, _errors.MissingArgs):
      missing = [_flag(arg_ctx.arg) for arg_ctx in event.missing_arguments]
      line = f"missing {' and '.join(missing)}"
    elif isinstance(event, _errors.BadValue):
      line = f"{_flag(event.argument)} " + ("needs a value" if event.offending_value is None
                                              else f"takes no value (got {event.offending_value!r})")  # fmt: skip
    elif isinstance(event, _errors.InstantiationFailure) and event.argument is not None:
      flag = _flag(event.argument)
      given = " ".join(self._values_of(flag)) or "?"
      line = f"{flag} takes {_metavar(event.argument)}, not {given!r}"
    if line is not None:
      raise ParseError(f"{line} (see {self._help(event)})")

  def _unrecognized(self, tokens: list[str]) -> str:
    command = self._command()
    if command is None:  # before a subcommand: a misspelt command
      token = tokens[0]
      close = difflib.get_close_matches(token, list(self.commands), n=1)
      hint = f"did you mean {close[0]}? " if close else ""
      return f"unknown command {token!r}; {hint}the commands are {', '.join(self.commands)}"
    flags = [t for t in tokens if t.startswith("-")] or tokens
    known = sorted(_flags_of(self.commands[command]))
    words = []
    for token in flags:
      close = difflib.get_close_matches(token.split("=", 1)[0], known, n=1) if token.startswith("-") else []
      words.append(f"{token} (did you mean {close[0]}?)" if close else token)
    what = "option" if all(t.startswith("-") for t in flags) else "argument"
    return f"unknown {what}{'s' if len(flags) > 1 else ''} for {command}: {', '.join(words)}"

  def _command(self) -> str | None:
    return next((a for a in self.args if a in self.commands), None)

  def _help(self, event) -> str:
    command = self._command()
    return f"{self.prog} {command} --help" if command else f"{self.prog} --help"

  def _values_of(self, flag: str) -> list[str]:
    """The tokens the user gave after `flag` (or after `flag=`)."""
    for i, token in enumerate(self.args):
      if token.startswith(flag + "="):
        return [token.split("=", 1)[1]]
      if token == flag:
        values = []
        for value in self.args[i + 1:]:
          if value.startswith("--"):
            break
          values.append(value)
        return values
    return []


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


def _metavar(argument) -> str:
  metavar = str(getattr(getattr(argument, "lowered", None), "metavar", None) or "")
  for token, one, several in (("INT", "an integer", "integers"), ("FLOAT", "a number", "numbers"), ("STR", "a string", "strings")):
    if token in metavar:
      return several if "..." in metavar else one
  return metavar or "a different value"


def _flags_of(config: type, prefix: str = "") -> set[str]:
  """The --flags tyro makes of a config dataclass: nested dataclasses as --outer.inner, switches
  with their --no- forms."""
  flags = set()
  hints = typing.get_type_hints(config, include_extras=True)
  for field in dataclasses.fields(config):
    hint = hints.get(field.name, field.type)
    if _is_positional(hint):
      continue
    name = prefix + field.name.replace("_", "-")
    inner = typing.get_args(hint)[0] if typing.get_origin(hint) is typing.Annotated else hint
    if dataclasses.is_dataclass(inner):
      flags |= _flags_of(inner, name + ".")
      continue
    flags.add("--" + name)
    if inner is bool:
      flags.add(f"--{prefix}no-{field.name.replace('_', '-')}")
  return flags


def _is_positional(hint) -> bool:
  return typing.get_origin(hint) is typing.Annotated and any(
    marker is tyro.conf.Positional or getattr(marker, "__name__", "") == "Positional" for marker in typing.get_args(hint)[1:]
  )
