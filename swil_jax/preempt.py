"""Graceful stop on SIGTERM / SIGINT: the training loop finishes its chunk, checkpoints, exits.

Cluster schedulers (SLURM, Kubernetes) stop a job with SIGTERM and, after a grace period,
SIGKILL. `StopOnSignal` turns the first SIGTERM or SIGINT into a *request* that
`swil_jax.train.train` reads at the next chunk boundary: a compiled chunk cannot be cut
short, and Python runs signal handlers only between bytecodes of the main thread, so the
handler only records the signal (and says so on stderr with a raw `os.write`, which is
safe inside a handler, unlike `print`). The loop then writes a checkpoint at that boundary
and raises `TrainingStopped`; the CLI prints how to resume and exits (docs/cluster.md).

A second SIGINT raises KeyboardInterrupt at once (Ctrl-C twice: stop now; `--resume`
continues from the last checkpoint on disk). Further SIGTERMs are ignored: the scheduler's
SIGKILL is the hard stop, and a second SIGTERM (SLURM signals every process of the step)
must not cut the checkpoint being written.
"""
import os
import signal
import threading
from typing import Optional, Sequence

SIGNALS = (signal.SIGTERM, signal.SIGINT)


class TrainingStopped(RuntimeError):
  """Training stopped at a chunk boundary because of a signal.

  Attributes:
    signum: the signal that asked for the stop.
    chunk: chunks finished (the state's chunk boundary).
    progress_saved: those chunks are checkpointed (or there were none), so `--resume`
      loses nothing; False with checkpoint_every=0 or without a run directory.
  """

  def __init__(self, message: str, *, signum: int, chunk: int, progress_saved: bool):
    super().__init__(message)
    self.signum, self.chunk, self.progress_saved = signum, chunk, progress_saved

  @property
  def exit_code(self) -> int:
    """0 when `--resume` loses nothing; else 128 + signal number, as if the signal had killed."""
    return 0 if self.progress_saved else 128 + self.signum


class StopOnSignal:
  """Context manager: while inside, SIGTERM/SIGINT set `signum` instead of killing.

  Handlers are installed only in the main thread (Python allows no other) and when
  `enabled`; otherwise the context does nothing and `active` is False. The previous
  handlers come back on exit.
  """

  def __init__(self, signals: Sequence[int] = SIGNALS, *, enabled: bool = True):
    self.signals = tuple(signals)
    self.enabled = enabled
    self.signum: Optional[int] = None
    self._previous: dict[int, object] = {}

  def __enter__(self) -> "StopOnSignal":
    if self.enabled and threading.current_thread() is threading.main_thread():
      for s in self.signals:
        self._previous[s] = signal.signal(s, self._handle)
    return self

  def __exit__(self, *exc) -> bool:
    for s, handler in self._previous.items():
      signal.signal(s, handler)
    self._previous = {}
    return False

  @property
  def active(self) -> bool:
    return bool(self._previous)

  @property
  def requested(self) -> bool:
    return self.signum is not None

  @property
  def name(self) -> Optional[str]:
    return signal.Signals(self.signum).name if self.signum is not None else None

  def _handle(self, signum: int, frame) -> None:
    if self.signum is None:
      self.signum = signum
      _say(f"\n{signal.Signals(signum).name} received: stopping after the chunk in flight "
           "(a checkpoint of it follows); Ctrl-C again stops at once\n")
    elif signum == signal.SIGINT:
      raise KeyboardInterrupt


def _say(text: str) -> None:
  try:
    os.write(2, text.encode())
  except OSError:
    pass
