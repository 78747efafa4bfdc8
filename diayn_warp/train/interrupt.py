"""Ctrl-C (SIGINT) or a scheduler's SIGTERM as a request: the loop finishes its step and saves;
a second signal aborts at once."""

from __future__ import annotations

import logging
import signal
import threading

log = logging.getLogger(__name__)

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class StopOnSignal:
  """While entered (main thread only: signal handlers can't be set elsewhere), SIGINT and SIGTERM
  set `requested` instead of ending the process; a second one raises KeyboardInterrupt."""

  def __init__(self):
    self.requested = False
    self._previous: dict[int, object] = {}

  def __enter__(self) -> StopOnSignal:
    if threading.current_thread() is threading.main_thread():
      self._previous = {sig: signal.signal(sig, self._on_signal) for sig in STOP_SIGNALS}
    return self

  def __exit__(self, *exc) -> None:
    for sig, previous in self._previous.items():
      signal.signal(sig, previous)
    self._previous = {}

  def _on_signal(self, signum, frame) -> None:
    if self.requested:
      raise KeyboardInterrupt
    self.requested = True
    log.warning("%s: finishing the current step, then saving (send it again to abort without saving)",
                signal.Signals(signum).name)  # fmt: skip
