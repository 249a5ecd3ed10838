"""Stage 5a: geometric verification of a database's matched pairs (pycolmap 4.x).

`pycolmap.geometric_verification` over every matched pair (thread count via
GeometricVerifierOptions; RANSAC seeded), with TwoViewGeometryOptions, in a child process.
"""

from __future__ import annotations

from pathlib import Path

from ddl_jax.colmap_child import ChildCrash, verify_isolated
from ddl_jax.errors import SequenceError

from .common import is_done, logger, write_stamp
from .database import check_database, database_summary, open_database
from .dense import upstream_params
from .output import LOG_NAME, bar, colmap_output

VERIFY_STAGE = "verification"


def verify_database(
  db_path,
  seed: int = 0,
  num_threads: int = 2,
  options: dict | None = None,
  verbose: bool = False,
  overwrite: bool = False,
  progress: bool = True,
  log_file=None,
) -> Path:
  """Stage 5a: geometric verification of all matched pairs in db_path (in place).

  Writes db_path.verified as the done-marker (with its stamp). Existing two-view
  geometries are cleared first. SequenceError naming the file if the database is corrupt.
  COLMAP's output goes to `log_file` (default: colmap.log next to the database) unless
  `verbose`. COLMAP runs in a child process (`ddl_jax.colmap_child`); if it crashes, verification is
  retried without the stationary matches (TwoViewGeometryOptions.filter_stationary_matches,
  threshold: the RANSAC error), and a second crash is a SequenceError. The marker's stats
  say which ran (`stationary_filtered`).
  """
  db_path = Path(db_path)
  marker = db_path.with_name(db_path.name + ".verified")
  params = dict(seed=seed, options=options or {}, database=upstream_params(db_path))
  check_database(db_path)  # validates (read-only) even when skipping
  if is_done(marker, VERIFY_STAGE, params, overwrite):
    return marker
  log_file = log_file or db_path.parent / LOG_NAME

  def clear():
    db = open_database(db_path)
    try:
      db.clear_two_view_geometries()
    finally:
      db.close()

  clear()
  try:
    with colmap_output(log_file, verbose, "geometric verification") as term:
      pbar = bar(progress, total=1, desc="geometric verification", file=term)
      try:
        crashed = verify_isolated(
          "ddl_jax.colmap_child:verify_worker",
          dict(db_path=str(db_path), seed=seed, num_threads=num_threads),
          options,
          clear,
        )
        pbar.update(1)
      finally:
        pbar.close()
  except ChildCrash as e:
    raise SequenceError(
      f"{db_path}: COLMAP's geometric verification crashed ({e.signal_name}), also without the"
      " stationary matches; the frames may barely move (take frames further apart)"
    ) from None
  if crashed:
    logger.warning(
      "%s: COLMAP's geometric verification crashed (%s); verified without stationary matches",
      db_path,
      crashed,
    )
  summary = database_summary(db_path)
  stats = {k: summary[k] for k in ("verified_pairs", "inlier_matches", "matched_pairs")}
  stats["stationary_filtered"] = bool(crashed)
  marker.write_text(str(stats) + "\n")
  write_stamp(marker, VERIFY_STAGE, params, **stats)
  logger.info("verification: %s", stats)
  return marker
