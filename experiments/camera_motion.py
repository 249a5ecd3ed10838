"""How far the matched points move in a run's verified database: the camera-motion check.

Per database: the largest median displacement of a verified pair's inlier matches, as a share
of the image diagonal (`ddl_jax.sfm.motion`), and whether `MappingConf.min_motion`'s default
floor stops the run there. Prints a table and writes JSON. The databases of
benchmarks/results/camera_motion.json (a static camera, opencv-doc's tree.avi, mapped anyway;
a film clip of people before still cameras; the geometry test bed and endoscopy, pairs up to 10 apart):

  python -m ddl_jax.reconstruct /usr/share/doc/opencv-doc/examples/data/tree.avi T --min-motion 0
  python -m ddl_jax.reconstruct /usr/share/doc/opencv-doc/examples/data/Megamind.avi M --every 2 \
    --max-frames 60     # (its database is complete once the mapping starts)
  python benchmarks/sfm_geometry.py --data D --slow 0,1 --planar 0 --pause 0 --endoscopy 6000 \
    --candidates w10g2f6bi
  python experiments/camera_motion.py tree=T/sfm/database.db \
    slow1=D/slow1_20_120x160/runs/w10g2f6bi/database.db ... --out benchmarks/results/camera_motion.json

`--probe NAME=SEQ ...` also measures sequence folders with the probe before matching
(`ddl_jax.sfm.motion.probe_motion`: the shipped model, the video conf's window and scaled
RANSAC threshold). benchmarks/results/camera_motion_probe.json: the frames of the two videos
above (T/frames; M/frames), D's planes (slow 0-5, planar 0-5, pause 0-2) and endoscopy
(6000-6003, rendered by `sfm_geometry.py --data D`), and a 60-frame 256x320 endoscopy video
(`python -m ddl_jax.data.synthetic --out E --seed 6010 --frames 60`):

  python experiments/camera_motion.py --probe tree=T/frames megamind=M/frames \
    slow0=D/slow0_20_120x160 ... endoscopy6010_60=E --out benchmarks/results/camera_motion_probe.json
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


def probe(seq, describe_fn) -> dict:
  """{'pairs' (measured), 'probed', 'motion' (share of the diagonal), 'stops', 'seconds'}."""
  import time

  from ddl_jax.sequences import image_size, list_images
  from ddl_jax.sfm import SfMConf
  from ddl_jax.sfm.mapping import pixel_thresholds
  from ddl_jax.sfm.motion import probe_motion

  conf = SfMConf.named("video")
  shape = image_size(seq, list_images(seq, allow_gaps=True))
  max_error = pixel_thresholds(shape, conf.mapping.threshold_scale)[0]["ransac.max_error"]
  t0 = time.perf_counter()
  res = probe_motion(seq, describe_fn, conf.pairs.window, max_error, progress=False)
  share = res["motion"]
  return dict(
    pairs=res["pairs"],
    probed=res["probed"],
    motion=None if share is None else round(share, 5),
    stops=share is not None and share < conf.mapping.min_motion,
    seconds=round(time.perf_counter() - t0, 1),
  )


def _named(ap, items) -> dict:
  out = {}
  for item in items:
    name, _, path = item.partition("=")
    if not path:
      ap.error(f"{item!r}: expected NAME=PATH")
    out[name] = path
  return out


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  ap.add_argument("databases", nargs="*", metavar="NAME=DB", help="a name and a verified database")
  ap.add_argument("--probe", nargs="*", default=[], metavar="NAME=SEQ", help="sequence folders")
  ap.add_argument("--out", default=None, help="JSON output")
  a = ap.parse_args(argv)
  rows = {n: dict(database=p, **measure(p)) for n, p in _named(ap, a.databases).items()}
  probes = {}
  if a.probe:  # the shipped model, loaded once
    import ddl_jax
    from ddl_jax.describers import model_describe_fn

    fn = model_describe_fn(*ddl_jax.load_pretrained(), name="pretrained")
    probes = {n: dict(sequence=p, **probe(p, fn)) for n, p in _named(ap, a.probe).items()}
  C.print_table(
    ["sequence", "pairs", "largest median (px)", "share of diagonal", "stopped"],
    [[n, r["pairs"], r["largest_median_px"], r["motion"], r["stops"]] for n, r in rows.items()],
  )
  C.print_table(
    ["sequence (probe)", "pairs measured / probed", "share of diagonal", "stopped", "s"],
    [[n, f"{r['pairs']}/{r['probed']}", r["motion"], r["stops"], r["seconds"]]
     for n, r in probes.items()],
  )  # fmt: skip
  C.write_json(a.out, dict(floor=MappingConf().min_motion, sequences=rows, probes=probes))
  return 0


if __name__ == "__main__":
  sys.exit(main())
