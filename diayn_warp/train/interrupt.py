"""Ctrl-C as a request: the first SIGINT lets a loop finish its step and save; a second aborts."""

from __future__ import annotations

import signal
import threading


class StopOnSigint:
  """While entered (main thread only: signal handlers can't be set elsewhere), SIGINT sets
  `requested` instead of raising; a second SIGINT raises KeyboardInterrupt at once."""

  def __init__(self):
    self.requested = False
    self._previous = None
    self._installed = False

  def __enter__(self) -> StopOnSigint:
    self._installed = threading.current_thread() is threading.main_thread()
    if self._installed:
      self._previous = signal.signal(signal.SIGINT, self._on_sigint)
    return self

  def __exit__(self, *exc) -> None:
    if self._installed:
      signal.signal(signal.SIGINT, self._previous)
      self._installed = False

  def _on_sigint(self, signum, frame) -> None:
    if self.requested:
      raise KeyboardInterrupt
    self.requested = True
