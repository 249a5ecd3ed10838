"""Dense matching of a whole sequence (SfM stage 3) by pair batch size: time and padding.

`match_dense` matches one source frame into up to `pair_batch_size` targets per call of
the batched matcher. With 20 frames at 128x160, a 2-px grid and pairs up to 3 frames apart
in both directions (`--window`), a frame has 3 to 6 targets, so a fixed batch of 4
matched a third more pairs than there are (padding); a shorter last
batch is now padded only to the next power of two (`ddl_jax.sfm.dense.batch_bucket`), and the
default batch is 2, the fastest setting here.

Each setting runs in its own subprocess (compilation included, as in a real run) on the
same rendered sequence, keypoints and pairs, with the shipped model: wall time of
`match_dense`, time inside the matcher, pairs the matcher computed (padding included),
and whether its matches are identical to the first setting's (every dataset equal).
"fixed 4" pads every batch to 4 inside the matcher, i.e. what `match_dense` did before.

  python benchmarks/pair_batching.py --out benchmarks/results/pair_batching.json
  python benchmarks/pair_batching.py --tiny --out /tmp/pb.json
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402


def _prepare(a, work: Path) -> Path:
  """Render the sequence and write keypoints and pairs once (shared by every setting)."""
  from ddl_jax.data import synthetic
  from ddl_jax.sequences import list_images
  from ddl_jax.sfm import KeypointConf, PairConf, extract_keypoints, make_pairs

  seq = synthetic.generate_sequence(
    work / "seq",
    seed=a.seed,
    frames=a.frames,
    height=a.height,
    width=a.width,
    texture_scarcity=0.7,
    num_points=2000,
    overwrite=True,
  )
  extract_keypoints(seq, work / "keypoints.h5", KeypointConf(method="grid", grid_step=2))
  make_pairs(list_images(seq), work / "pairs.txt", PairConf(window=a.window, bidirectional=True))
  return seq


def _child(a):
  import numpy as np

  from ddl_jax import matching
  from ddl_jax.describers import describe_fns
  from ddl_jax.sfm import MatchConf, match_dense

  work = Path(a.work)
  fixed = a.setting.startswith("fixed")
  bs = int(a.setting.split()[-1])
  describe = describe_fns(["ddl"], a.model)["ddl"]
  t = {"matcher_s": 0.0, "computed_pairs": 0}

  def batched(da, db, pa, **kw):
    n = da.shape[0]
    if fixed and n < bs:  # the earlier fixed batch: pad to bs with copies of the last target
      idx = np.asarray(list(range(n)) + [n - 1] * (bs - n))
      da, db, pa = da[idx], db[idx], np.asarray(pa)[idx]
    t0 = time.perf_counter()
    r = {k: np.asarray(v) for k, v in matching.dense_match_batched(da, db, pa, **kw).items()}
    t["matcher_s"] += time.perf_counter() - t0
    t["computed_pairs"] += da.shape[0]
    return {k: v[:n] for k, v in r.items()}

  out = work / f"matches_{a.setting.replace(' ', '_')}.h5"
  t0 = time.perf_counter()
  match_dense(
    work / "seq",
    work / "keypoints.h5",
    work / "pairs.txt",
    out,
    describe_fn=describe,
    conf=MatchConf(cycle_threshold=3.0, pair_batch_size=bs),
    match_batched_fn=batched,
    descriptor_tag=a.model,
    overwrite=True,
  )
  t["wall_s"] = time.perf_counter() - t0
  t["out"] = str(out)
  print(json.dumps(t))


def _same(path_a, path_b) -> bool:
  import h5py
  import numpy as np

  with h5py.File(path_a, "r") as fa, h5py.File(path_b, "r") as fb:
    ka, kb = [], []
    fa.visit(lambda k: ka.append(k) if isinstance(fa[k], h5py.Dataset) else None)
    fb.visit(lambda k: kb.append(k) if isinstance(fb[k], h5py.Dataset) else None)
    return sorted(ka) == sorted(kb) and all(np.array_equal(fa[k][()], fb[k][()]) for k in ka)


def main():
  ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  ap.add_argument(
    "--settings",
    default="fixed 4,bucketed 4,bucketed 2,bucketed 1",
    help="comma-separated 'fixed N' (every batch padded to N) or 'bucketed N' (match_dense)",
  )
  ap.add_argument(
    "--seed", type=int, default=6000, help="synthetic sequence seed (a development seed)"
  )
  ap.add_argument("--frames", type=int, default=20)
  ap.add_argument("--height", type=int, default=128)
  ap.add_argument("--width", type=int, default=160)
  ap.add_argument("--window", type=int, default=3)
  ap.add_argument("--model", default="pretrained")
  ap.add_argument(
    "--tiny",
    action="store_true",
    help="6 frames at 48x64, window 2, a tiny random network, two settings (smoke test)",
  )
  ap.add_argument("--out")
  ap.add_argument("--work", help=argparse.SUPPRESS)
  ap.add_argument("--setting", help=argparse.SUPPRESS)
  ap.add_argument("--_child", action="store_true", help=argparse.SUPPRESS)
  a = ap.parse_args()
  if a.tiny:
    a.frames, a.height, a.width, a.window = 6, 48, 64, 2
  if a._child:
    return _child(a)
  if a.tiny and a.settings == ap.get_default("settings"):
    a.settings = "fixed 4,bucketed 4"
  settings = [s.strip() for s in a.settings.split(",") if s.strip()]
  for s in settings:
    kind, _, n = s.partition(" ")
    if kind not in ("fixed", "bucketed") or not n.isdigit() or int(n) < 1:
      raise SystemExit(f"error: setting {s!r}: use 'fixed N' or 'bucketed N' with N >= 1")
  with tempfile.TemporaryDirectory() as tmp:
    work = Path(tmp)
    _prepare(a, work)
    if a.tiny:  # a tiny random network: the smoke test should not compile the shipped one
      import ddl_jax

      model = ddl_jax.FCDenseNet(**C.TINY_MODEL)
      a.model = str(
        ddl_jax.save_model(work / "tiny_model", model, ddl_jax.init_variables(model, seed=0))
      )
    pairs = len((work / "pairs.txt").read_text().split("\n")) - 1
    rows, results = [], []
    for s in settings:
      r = C.run_child(
        __file__,
        ["--work", str(work), "--setting", s, "--model", a.model, *(["--tiny"] if a.tiny else [])],
      )
      r.update(
        setting=s,
        pairs=pairs,
        same_as_first=_same(results[0]["out"], r["out"]) if results else True,
      )
      results.append(r)
      rows.append(
        [
          s,
          pairs,
          r["computed_pairs"],
          r["wall_s"],
          r["matcher_s"],
          r["matcher_s"] / r["computed_pairs"],
          r["same_as_first"],
        ]
      )
    print(
      f"sequence seed {a.seed}, {a.frames} frames {a.height}x{a.width}, 2-px grid, window {a.window}, "
      f"both directions, model {a.model}"
    )
    table = C.print_table(
      [
        "setting",
        "pairs",
        "pairs computed",
        "match_dense (s)",
        "in the matcher (s)",
        "s per computed pair",
        "same matches as the first",
      ],
      rows,
    )
  for r in results:
    r.pop("out")
  C.write_json(
    a.out,
    {
      "benchmark": "pair_batching",
      "tiny": a.tiny,
      "machine": C.machine_info(),
      "args": {k: v for k, v in vars(a).items() if not k.startswith("_")},
      "results": results,
      "table_md": table,
    },
  )


if __name__ == "__main__":
  main()
