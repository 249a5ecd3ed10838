"""Targets for `ddl_jax.colmap_child` tests, imported by the child process (tests/ on PYTHONPATH)."""

import json
import os


def crash_unless_stationary_filtered(marker: str, options: dict) -> None:
  """Abort (SIGABRT) like COLMAP's crash, unless the stationary matches are filtered."""
  if not options.get("filter_stationary_matches"):
    os.abort()
  with open(marker, "w") as f:
    json.dump(options, f)


def always_crash(marker: str, options: dict) -> None:
  os.abort()
