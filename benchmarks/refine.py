"""Featuremetric keypoint adjustment (`ddl_jax.sfm.refine`) of dense matches: keypoint error
against the ground truth before/after, and its time next to the dense matching's.

Per synthetic development sequence (seeds 6000-6023; rendered into a temporary folder):
describe every frame with the model, match a grid of source points densely into the frames at
most `--window` apart, both ways (`ddl_jax.dense_match`, cycle-consistent, targets inside the
mask), merge the targets into keypoints and make each pair one-to-one as the SfM database does
(`ddl_jax.sfm.database.merge_points`, `one_to_one`), then refine the keypoints of the match
graph with each variant of `RefineConf`.

Error of a match (kp a in frame i, kp b in frame j): the mean of |T_ij(a) - b| and
|T_ji(b) - a|, T the ground-truth correspondence field (`synthetic.dense_correspondences`)
bilinearly interpolated; matches where it is undefined before or after are left out.
Times: steady state (each function run once before, so compilation is excluded; the first
refinement's time, with compilation, is in the JSON), wall and process CPU seconds.

  python benchmarks/refine.py --out benchmarks/results/refine.json
  python benchmarks/refine.py --quick --out /tmp/refine.json
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402

#: named variants: RefineConf fields over its defaults
VARIANTS = {
  "ka": {},
  "ka bilinear": {"interpolation": "bilinear"},
  "ka single descriptor": {"patch": 1, "channels": None, "interpolation": "bilinear"},
  "ka reference": {"strategy": "reference"},
}


def build_matches(seq, model, variables, grid_step: int, window: int):
  """Describe, match both ways, merge: dict of maps, keypoints, matches (M, 4), scores, times."""
  import jax
  import numpy as np
  from scipy.ndimage import binary_erosion

  import ddl_jax
  from ddl_jax.sequences import list_images, load_image, load_mask
  from ddl_jax.sfm.database import merge_points, one_to_one
  from ddl_jax.sfm.keypoints import grid_keypoints

  names = list_images(seq)
  images = np.stack([load_image(seq, n) for n in names])
  maps = jax.block_until_ready(ddl_jax.describe(model, variables, images))
  shape = images.shape[1:3]
  mask = load_mask(seq, shape)
  src = grid_keypoints(binary_erosion(mask, iterations=3), grid_step).astype(np.int32)
  pairs = [(i, j) for i in range(len(names)) for j in range(i + 1, min(len(names), i + window + 1))]
  pairs += [(j, i) for i, j in pairs]
  ddl_jax.dense_match(maps[0], maps[1], src)  # compile
  raw, wall, cpu = [], 0.0, 0.0
  for i, j in pairs:
    c0, t0 = C.cpu_seconds(), time.perf_counter()
    out = ddl_jax.dense_match(maps[i], maps[j], src)
    wall, cpu = wall + time.perf_counter() - t0, cpu + C.cpu_seconds() - c0
    pb = out["points_b"].astype(np.int64)
    ok = out["valid"] & mask[pb[:, 1], pb[:, 0]]
    raw.append((i, j, src[ok], pb[ok], out["score"][ok]))
  sets = {k: [src] for k in range(len(names))}
  slots = []
  for i, j, p0, p1, _ in raw:
    slots.append((len(sets[i]), len(sets[j])))
    sets[i].append(p0)
    sets[j].append(p1)
  kps, index = zip(*(merge_points(sets[k], shape) for k in range(len(names))))
  per_pair = {}
  for (i, j, _, _, s), (s0, s1) in zip(raw, slots):
    a, b, i0, i1 = i, j, index[i][s0], index[j][s1]
    if a > b:
      a, b, i0, i1 = b, a, i1, i0
    per_pair.setdefault((a, b), []).append((i0, i1, s))
  rows, scores = [], []
  for (a, b), parts in sorted(per_pair.items()):
    i0, i1, s = (np.concatenate([p[k] for p in parts]) for k in range(3))
    keep = one_to_one(i0, i1, s)
    rows.append(np.stack([np.full(len(keep), a), i0[keep], np.full(len(keep), b), i1[keep]], 1))
    scores.append(s[keep])
  return dict(
    maps=maps,
    keypoints=list(kps),
    matches=np.concatenate(rows).astype(np.int64),
    scores=np.concatenate(scores).astype(np.float32),
    pairs=len(pairs),
    match_s=wall,
    match_cpu_s=cpu,
  )


def _sample(field, valid, p):
  """Bilinear ground truth at points p (M, 2): values (M, 2) and where all 4 pixels valid."""
  import numpy as np

  h, w = valid.shape
  x0 = np.clip(np.floor(p[:, 0]).astype(int), 0, w - 2)
  y0 = np.clip(np.floor(p[:, 1]).astype(int), 0, h - 2)
  fx, fy = (p[:, 0] - x0)[:, None], (p[:, 1] - y0)[:, None]
  ok = valid[y0, x0] & valid[y0, x0 + 1] & valid[y0 + 1, x0] & valid[y0 + 1, x0 + 1]
  v = (1 - fy) * ((1 - fx) * field[y0, x0] + fx * field[y0, x0 + 1])
  v = v + fy * ((1 - fx) * field[y0 + 1, x0] + fx * field[y0 + 1, x0 + 1])
  return v, ok


def match_errors(seq, matches, keypoints, fields: dict):
  """(M,) px errors of the matches against the ground truth (NaN where undefined)."""
  import numpy as np

  from ddl_jax.data import synthetic

  err = np.full(len(matches), np.nan)
  for i, j in sorted({(int(r[0]), int(r[2])) for r in matches}):
    for key in ((i, j), (j, i)):
      if key not in fields:
        fields[key] = synthetic.dense_correspondences(seq, *key)
    sel = (matches[:, 0] == i) & (matches[:, 2] == j)
    pa = np.asarray(keypoints[i], np.float64)[matches[sel, 1]]
    pb = np.asarray(keypoints[j], np.float64)[matches[sel, 3]]
    tab, oka = _sample(*fields[(i, j)], pa)
    tba, okb = _sample(*fields[(j, i)], pb)
    e = 0.5 * (np.linalg.norm(tab - pb, axis=1) + np.linalg.norm(tba - pa, axis=1))
    err[sel] = np.where(oka & okb, e, np.nan)
  return err


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  ap.add_argument("--seeds", default="6000-6007", help="development seeds, e.g. 6000-6003,6010")
  ap.add_argument("--frames", type=int, default=12)
  ap.add_argument("--height", type=int, default=128)
  ap.add_argument("--width", type=int, default=160)
  ap.add_argument("--texture-scarcity", type=float, default=0.7)
  ap.add_argument("--grid-step", type=int, default=4, help="px between source points")
  ap.add_argument("--window", type=int, default=3, help="frames between matched frames, at most")
  ap.add_argument("--variants", default=",".join(VARIANTS), help=f"among {list(VARIANTS)}")
  ap.add_argument("--set", action="append", default=[], help="RefineConf field=value, all variants")
  ap.add_argument("--model", default="pretrained")
  ap.add_argument("--quick", "--tiny", action="store_true", help="one tiny sequence (smoke test)")
  ap.add_argument("--out")
  a = ap.parse_args(argv)
  if a.quick:
    a.seeds, a.frames, a.height, a.width, a.grid_step, a.window = "6000", 4, 64, 80, 6, 2
    if a.variants == ap.get_default("variants"):
      a.variants = "ka"
  import json

  import numpy as np

  import ddl_jax
  from ddl_jax.data import synthetic
  from ddl_jax.sfm.refine import RefineConf, adjust_keypoints

  overrides = {}
  for item in a.set:
    key, _, value = item.partition("=")
    overrides[key] = json.loads(value) if value not in ("None", "none") else None
  variants = {}
  for name in [v.strip() for v in a.variants.split(",") if v.strip()]:
    if name not in VARIANTS:
      raise SystemExit(f"error: unknown variant {name!r}; choose among {list(VARIANTS)}")
    variants[name] = RefineConf(**{**VARIANTS[name], **overrides})
  model, variables = ddl_jax.load(a.model)
  results, rows, pooled = [], [], {}
  with tempfile.TemporaryDirectory(prefix="ddl_refine_") as tmp:
    for seed in C.parse_seeds(a.seeds):
      seq = synthetic.generate_sequence(
        Path(tmp) / f"s{seed}",
        seed=seed,
        frames=a.frames,
        height=a.height,
        width=a.width,
        texture_scarcity=a.texture_scarcity,
        num_points=50,
      )
      d = build_matches(seq, model, variables, a.grid_step, a.window)
      fields = {}
      before = match_errors(seq, d["matches"], d["keypoints"], fields)
      for name, conf in variants.items():
        args = (d["maps"], d["keypoints"], d["matches"], conf, d["scores"])
        first = adjust_keypoints(*args).stats["seconds"]  # with compilation
        c0 = C.cpu_seconds()
        res = adjust_keypoints(*args)
        cpu = C.cpu_seconds() - c0
        after = match_errors(seq, d["matches"], res.keypoints, fields)
        ok = np.isfinite(before) & np.isfinite(after)
        pooled.setdefault(name, [[], [], 0.0, 0.0])
        pooled[name][0].append(before[ok])
        pooled[name][1].append(after[ok])
        pooled[name][2] += res.stats["seconds"]
        pooled[name][3] += d["match_s"]
        r = dict(
          seed=seed,
          variant=name,
          conf=conf.__dict__,
          matches=len(d["matches"]),
          evaluated=int(ok.sum()),
          pairs=d["pairs"],
          before_mean_px=float(before[ok].mean()),
          before_median_px=float(np.median(before[ok])),
          after_mean_px=float(after[ok].mean()),
          after_median_px=float(np.median(after[ok])),
          improved=float((after[ok] < before[ok]).mean()),
          refine_s=res.stats["seconds"],
          refine_cpu_s=cpu,
          refine_first_s=first,
          match_s=d["match_s"],
          match_cpu_s=d["match_cpu_s"],
          stats=res.stats,
        )
        results.append(r)
        rows.append(
          [seed, name, r["evaluated"], r["before_mean_px"], r["after_mean_px"]]
          + [r["before_median_px"], r["after_median_px"], r["refine_s"], r["match_s"]]
          + [r["refine_s"] / r["match_s"]]
        )
        print(json.dumps({k: v for k, v in r.items() if k not in ("conf", "stats")}), flush=True)
  for name, (b, f, t_ref, t_match) in pooled.items():
    b, f = np.concatenate(b), np.concatenate(f)
    rows.append(
      ["all", name, len(b), b.mean(), f.mean(), np.median(b), np.median(f), t_ref, t_match]
      + [t_ref / t_match]
    )
  headers = ["seed", "variant", "matches", "mean before (px)", "mean after", "median before"]
  headers += ["median after", "refine (s)", "dense matching (s)", "refine / matching"]
  table = C.print_table(headers, rows)
  C.write_json(
    a.out,
    dict(
      benchmark="refine",
      quick=a.quick,
      tiny=a.quick,
      machine=C.machine_info(),
      args=vars(a),
      results=results,
      table_md=table,
    ),
  )


if __name__ == "__main__":
  main()
