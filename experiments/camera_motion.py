"""How far the matched points move in a run's verified database: the camera-motion check.

Per database: the largest median displacement of a verified pair's inlier matches, as a share
of the image diagonal (`ddl_jax.sfm.motion`), and whether `MappingConf.min_motion`'s default
floor stops the run there. Prints a table and writes JSON. The databases of
benchmarks/results/camera_motion.json (a static camera, opencv-doc's tree.avi, mapped anyway;
a film clip of people before still cameras; the geometry test bed and endoscopy with the video conf):

  python -m ddl_jax.reconstruct /usr/share/doc/opencv-doc/examples/data/tree.avi T --min-motion 0
  python -m ddl_jax.reconstruct /usr/share/doc/opencv-doc/examples/data/Megamind.avi M --every 2 \
    --max-frames 60     # (its database is complete once the mapping starts)
  python benchmarks/sfm_geometry.py --data D --slow 0,1 --planar 0 --pause 0 --endoscopy 6000 \
    --candidates w10g2f6bi
  python experiments/camera_motion.py tree=T/sfm/database.db \
    slow1=D/slow1_20_120x160/runs/w10g2f6bi/database.db ... --out benchmarks/results/camera_motion.json
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import _common as C  # noqa: E402

from ddl_jax.sfm.conf import MappingConf  # noqa: E402
from ddl_jax.sfm.motion import pair_motion  # noqa: E402


def measure(db_path) -> dict:
  """{'pairs', 'diagonal_px', 'largest_median_px', 'motion' (share of the diagonal), 'stops'}."""
  motion, diagonal = pair_motion(db_path)
  largest = float(motion.max()) if len(motion) else 0.0
  share = largest / diagonal if diagonal else 0.0
  return dict(
    pairs=int(len(motion)),
    diagonal_px=round(diagonal, 1),
    largest_median_px=round(largest, 3),
    motion=round(share, 5),
    stops=bool(len(motion)) and share < MappingConf().min_motion,
  )


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  ap.add_argument("databases", nargs="+", metavar="NAME=DB", help="a name and a verified database")
  ap.add_argument("--out", default=None, help="JSON output")
  a = ap.parse_args(argv)
  rows = {}
  for item in a.databases:
    name, _, path = item.partition("=")
    if not path:
      ap.error(f"{item!r}: expected NAME=DB")
    rows[name] = dict(database=path, **measure(path))
  C.print_table(
    ["sequence", "pairs", "largest median (px)", "share of diagonal", "stopped"],
    [[n, r["pairs"], r["largest_median_px"], r["motion"], r["stops"]] for n, r in rows.items()],
  )
  C.write_json(a.out, dict(floor=MappingConf().min_motion, sequences=rows))
  return 0


if __name__ == "__main__":
  sys.exit(main())
