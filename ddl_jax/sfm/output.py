"""What the SfM stages show: progress bars, and COLMAP's own output (glog, Ceres) in a log file.

pycolmap logs through glog straight to the process's standard error (file descriptor 2),
below Python: a mapper run on a hard sequence prints hundreds of solver lines
(`Linear solver failure ...`, `Discarding reconstruction due to insufficient size`). Around
each pycolmap call, `colmap_output(LOG)` points descriptors 1 and 2 at LOG (appending) and
yields a stream to the terminal's standard error for the progress bars; `verbose=True`
leaves the output on the terminal.
"""

from __future__ import annotations

import contextlib
import io
import os
import sys
from pathlib import Path

from .common import progress

#: the log's name in a run's output folder
LOG_NAME = "colmap.log"


def bar(show: bool = True, iterable=None, **kw):
  """A stage's progress bar (`common.progress`); none when `show` is False."""
  if not show:
    kw["disable"] = True
  return progress(iterable, **kw)


def _python_stderr_fd() -> int | None:
  try:
    return sys.stderr.fileno()
  except (AttributeError, OSError, ValueError, io.UnsupportedOperation):
    return None


@contextlib.contextmanager
def colmap_output(log_path, verbose: bool = False, what: str = ""):
  """Inside: COLMAP's output (and anything else written to descriptors 1 and 2) appended to
  `log_path`, unless `verbose`. Yields the stream progress bars should write to."""
  if verbose:
    yield sys.stderr
    return
  log_path = Path(log_path)
  log_path.parent.mkdir(parents=True, exist_ok=True)
  for stream in (sys.stdout, sys.stderr):
    with contextlib.suppress(Exception):
      stream.flush()
  saved = {fd: os.dup(fd) for fd in (1, 2)}
  # Python's sys.stderr writes to descriptor 2 (then the bars need a copy of the terminal's
  # descriptor) or somewhere else (a notebook, a test's capture: the bars keep it)
  term = os.fdopen(os.dup(saved[2]), "w") if _python_stderr_fd() == 2 else sys.stderr
  try:
    with open(log_path, "ab") as log:
      if what:
        log.write(f"--- {what}\n".encode())
        log.flush()
      for fd in (1, 2):
        os.dup2(log.fileno(), fd)
      try:
        yield term
      finally:
        for stream in (sys.stdout, sys.stderr):
          with contextlib.suppress(Exception):
            stream.flush()
        for fd, copy in saved.items():
          os.dup2(copy, fd)
  finally:
    for copy in saved.values():
      os.close(copy)
    if term is not sys.stderr:
      term.close()
