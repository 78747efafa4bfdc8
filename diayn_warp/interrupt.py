"""Ctrl-C (SIGINT) or a scheduler's SIGTERM as a request: the loop finishes its step and saves;
a second signal aborts at once."""

from __future__ import annotations

import contextlib
import logging
import signal
import threading
import time

log = logging.getLogger(__name__)

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
# GNU timeout signals the command and then its whole process group, so one expiry can arrive as
# two signals microseconds apart; a repeat this soon after the first is the same request.
REPEAT_AFTER_S = 1.0

# The signal that stopped a loop of this process (signals are process-wide): a command that saved
# and stopped early reports it in its exit status, 128 + the signal's number, as a shell does.
_stopped_by: signal.Signals | None = None


def stopped_by() -> signal.Signals | None:
  """The signal a StopOnSignal loop stopped for since `clear_stopped_by`, if any."""
  return _stopped_by


def clear_stopped_by() -> None:
  global _stopped_by
  _stopped_by = None


def note_stopped_by(signum: int) -> None:
  """A loop stopped for a signal that reached another process of its run (distributed training)."""
  global _stopped_by
  if _stopped_by is None:
    _stopped_by = signal.Signals(signum)


class Terminated(KeyboardInterrupt):
  """SIGTERM outside a StopOnSignal loop: unwinds the program as Ctrl-C does (temp files go)."""


def _raise_terminated(signum, frame) -> None:
  raise Terminated


def _restore_handler(sig: int, previous) -> None:
  signal.signal(sig, signal.SIG_DFL if previous is None else previous)  # None: a handler set from C


@contextlib.contextmanager
def terminate_like_ctrl_c():
  """While entered, SIGTERM raises Terminated rather than ending the process where it stands, which
  would leave temp files and staging folders behind and print nothing."""
  if threading.current_thread() is not threading.main_thread():
    yield
    return
  previous = signal.signal(signal.SIGTERM, _raise_terminated)
  try:
    yield
  finally:
    _restore_handler(signal.SIGTERM, previous)


class StopOnSignal:
  """While entered (main thread only: signal handlers can't be set elsewhere), SIGINT and SIGTERM
  set `requested` instead of ending the process; another one a second or more later raises
  KeyboardInterrupt."""

  def __init__(self, clock=time.monotonic):
    self.requested = False
    self._clock = clock
    self._first_at: float | None = None
    self._previous: dict[int, object] | None = None

  def __enter__(self) -> StopOnSignal:
    if self._previous is not None:
      raise RuntimeError("StopOnSignal is already active")
    self._previous = {}
    self.requested, self._first_at = False, None
    if threading.current_thread() is threading.main_thread():
      self._previous = {sig: signal.signal(sig, self._on_signal) for sig in STOP_SIGNALS}
    return self

  def __exit__(self, *exc) -> None:
    for sig, previous in (self._previous or {}).items():
      _restore_handler(sig, previous)
    self._previous = None

  def _on_signal(self, signum, frame) -> None:
    global _stopped_by
    now = self._clock()
    if self._first_at is not None and now - self._first_at >= REPEAT_AFTER_S:
      raise Terminated if signum == signal.SIGTERM else KeyboardInterrupt
    if self._first_at is None:
      self._first_at = now
      self.requested = True
      _stopped_by = signal.Signals(signum)
      log.warning(
        "%s: finishing the current step, then saving (again, a second or more later, to abort without saving)",
        signal.Signals(signum).name,
      )
