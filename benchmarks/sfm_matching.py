"""Dense matching for SfM: exhaustive `dense_match` vs the certified `fast_dense_match`.

On development synthetic sequences (`ddl_jax.data.synthetic.generate_sequence`, seeds
6000-6023 only: the evaluation seeds are never rendered here) with the shipped model, for
each image size and query setting, a few pairs (source frame 0 into frame `gap`):

* demo: grid keypoints every 2 px inside the mask, pairs up to 3 frames apart;
* paper: DoG keypoints (the paper's parameters), pairs up to 30 frames apart.

Per pair: matching time of each method (after a first call that compiles), the share of
queries whose kept/rejected decision and target are identical to `dense_match`'s, the
share certified without exhaustive search, PCK@5 against the rendered ground truth
(`dense_correspondences`: a query counts as correct when its match is kept by the cycle
check and lies within 5 px of its true target; queries without a true target are left
out), and, where a method's answer differs from `dense_match`'s, which of the two is
correct. Methods: `dense_match`, `fast_dense_match` (default options), the same without its
exhaustive fallback (certified answers only guaranteed), and the earlier pooled
single-candidate `coarse_to_fine_match`; with `--precision-emulation`, also the fast
matcher as an accelerator's one-pass products would run it: on inputs rounded to TF32 (a
GPU's precision 'default') and with bf16 products (a TPU's).

  python benchmarks/sfm_matching.py --out benchmarks/results/sfm_matching.json
  python benchmarks/sfm_matching.py --sizes 128x160 --seeds 6000,6001,6002,6003 \
      --precision-emulation --out benchmarks/results/sfm_matching_precision.json
  python benchmarks/sfm_matching.py --quick --out /tmp/s.json   # smoke run, tiny network
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402

DEV_SEEDS = range(6000, 6024)
SETTINGS = {  # query setting -> keypoints, frame gaps of the timed pairs
  "demo": dict(keypoints="grid", gaps=(1, 2, 3)),
  "paper": dict(keypoints="dog", gaps=(1, 10, 30)),
}
PAIRS_PER_SEQUENCE = {"demo": None, "paper": 190}  # paper: 20 frames, 30-frame window


def round_tf32(x) -> np.ndarray:
  """float32 rounded to TF32's 10-bit mantissa (nearest, ties to even): the inputs of one
  TF32 tensor-core pass, i.e. what precision 'default' multiplies on a recent GPU."""
  u = np.ascontiguousarray(np.asarray(x, np.float32)).view(np.uint32)
  u = (u + np.uint32(0xFFF) + ((u >> np.uint32(13)) & np.uint32(1))) & np.uint32(0xFFFFE000)
  return u.view(np.float32)


def _methods(precision_emulation: bool = False):
  from ddl_jax import coarse_to_fine, fast_matching, matching

  fast = fast_matching.fast_dense_match
  out = {
    "dense_match": matching.dense_match,
    "fast": fast,
    "fast, no fallback": lambda a, b, q: fast(a, b, q, fallback=False),
    "pooled 1 candidate": coarse_to_fine.coarse_to_fine_match,
  }
  if precision_emulation:  # one-pass accelerator products, emulated in float32 on the CPU
    out["fast, TF32 products (emulated)"] = lambda a, b, q: fast(
      round_tf32(a), round_tf32(b), q, precision="default"
    )
    out["fast, bf16 products"] = lambda a, b, q: fast(a, b, q, compute_dtype="bfloat16")
  return out


def _queries(kind: str, image, mask):
  from ddl_jax.sfm.dense import source_points
  from ddl_jax.sfm.keypoints import detect_dog, grid_keypoints

  kp = grid_keypoints(mask, step=2) if kind == "grid" else detect_dog(image, mask)["keypoints"]
  return source_points(kp, mask.shape).astype(np.float32)


def _compare(out: dict, ref: dict, truth: np.ndarray, has_truth: np.ndarray) -> dict:
  """Agreement with `ref` (dense_match) and PCK@5 against the ground truth."""
  same_target = np.all(out["points_b"] == ref["points_b"], 1)
  same_decision = out["valid"] == ref["valid"]
  same = same_target & same_decision
  kept_either = out["valid"] | ref["valid"]

  def correct(o):
    err = np.linalg.norm(o["points_b"].astype(np.float64) - truth, axis=1)
    return o["valid"] & (err < 5) & has_truth

  ok, ok_ref = correct(out), correct(ref)
  diff = ~same & has_truth
  return {
    "same_decision_and_target": float(same.mean()),
    "same_decision": float(same_decision.mean()),
    "same_target": float(same_target.mean()),
    "same_target_where_kept": float(same_target[kept_either].mean()) if kept_either.any() else 1.0,
    "kept": float(out["valid"].mean()),
    "pck5": float(ok[has_truth].mean()) if has_truth.any() else float("nan"),
    "differing": int((~same).sum()),
    "differing_with_truth": int(diff.sum()),
    "differing_this_correct": int((ok & diff).sum()),
    "differing_dense_correct": int((ok_ref & diff).sum()),
  }


def _pair(methods, da, db, q, truth, has_truth, a, compiled: set) -> list[dict]:
  """Run and time every method on one pair. A method's first call on new shapes compiles,
  so it is timed on a second call; `dense_match` (at the matrix-product floor, by far the
  slowest) is timed on its only call when it already ran on these shapes."""
  import jax

  from ddl_jax import fast_matching

  outs, times = {}, {k: [] for k in methods}

  def run(name):
    res = {}

    def call():
      res.update(jax.block_until_ready(methods[name](da, db, q)))

    times[name].append(C.time_calls(call, 1, warmup=0))
    return {k: np.asarray(v) for k, v in res.items()}

  for name in methods:
    key = (name, tuple(da.shape), len(q))
    outs[name] = run(name)
    if key not in compiled or name != "dense_match":
      times[name].clear()  # that call compiled
    compiled.add(key)
  for _ in range(a.repeats):  # interleaved rounds: fair under changing machine load
    for name in methods:
      if not times[name] or name != "dense_match":
        run(name)
  cert = fast_matching.fast_dense_match(da, db, q, fallback=False, return_certified=True)
  ref, rows = outs["dense_match"], []
  t_ref = min(t["min_s"] for t in times["dense_match"])
  for name in methods:
    t = min(x["min_s"] for x in times[name])
    row = {"method": name, "time_s": t, "cpu_s": min(x["cpu_median_s"] for x in times[name])}
    row["speedup"] = t_ref / t
    row.update(_compare(outs[name], ref, truth, has_truth))
    if name.startswith("fast"):
      row["certified"] = float(cert["certified"].mean())
    rows.append(row)
  return rows


def _describe(model, variables, images):
  from ddl_jax.model import describe

  return np.asarray(describe(model, variables, images, batch_size=2)).astype(np.float16)


def _run_size(root: Path, seed: int, size, model, variables, a) -> list[dict]:
  import jax.numpy as jnp

  from ddl_jax.data.synthetic import dense_correspondences, generate_sequence
  from ddl_jax.sequences import list_images, load_image, load_mask

  h, w = size
  gaps = sorted({g for s in a.settings for g in SETTINGS[s]["gaps"] if g < a.frames})
  seq = root / f"dev_seed{seed}_{h}x{w}"
  if not (seq / "meta.json").is_file():
    print(f"[sfm_matching] rendering seed {seed} at {h}x{w} ({a.frames} frames)", flush=True)
    generate_sequence(seq, seed=seed, frames=a.frames, height=h, width=w, num_points=200)
  names = list_images(seq)
  frames = [0] + gaps
  images = {k: load_image(seq, names[k]) for k in frames}
  desc = dict(zip(frames, _describe(model, variables, np.stack([images[k] for k in frames]))))
  mask = load_mask(seq, (h, w))
  rows, compiled = [], set()
  for setting in a.settings:
    cfg = SETTINGS[setting]
    q = _queries(cfg["keypoints"], images[0], mask)
    qi = np.rint(q).astype(np.int64)
    for gap in (g for g in cfg["gaps"] if g < a.frames):
      pts, valid = dense_correspondences(seq, 0, gap)
      truth, has_truth = pts[qi[:, 1], qi[:, 0]].astype(np.float64), valid[qi[:, 1], qi[:, 0]]
      da, db = jnp.asarray(desc[0]), jnp.asarray(desc[gap])  # float16, as the SfM stage stores
      for r in _pair(_methods(a.precision_emulation), da, db, q, truth, has_truth, a, compiled):
        r.update(seed=seed, size=f"{h}x{w}", setting=setting, gap=gap, queries=len(q))
        rows.append(r)
        print(
          f"  {h}x{w} {setting} gap {gap:2d} {r['method']:20s} {r['time_s']:7.3f} s "
          f"x{r['speedup']:5.2f}  same {r['same_decision_and_target']:.4f}  "
          f"PCK@5 {r['pck5']:.3f}",
          flush=True,
        )
  return rows


def _summary(rows: list[dict]) -> list[dict]:
  out = []
  keys = sorted({(r["size"], r["setting"], r["method"]) for r in rows}, key=str)
  for size, setting, method in keys:
    rs = [r for r in rows if (r["size"], r["setting"], r["method"]) == (size, setting, method)]
    ref = [
      r for r in rows if (r["size"], r["setting"], r["method"]) == (size, setting, "dense_match")
    ]
    n = sum(r["queries"] for r in rs)

    def wmean(k):
      return float(sum(r[k] * r["queries"] for r in rs) / n)

    s = {
      "size": size,
      "setting": setting,
      "method": method,
      "pairs": len(rs),
      "queries_per_pair": n / len(rs),
      "time_s_per_pair": float(np.mean([r["time_s"] for r in rs])),
      "speedup": float(np.mean([r["time_s"] for r in ref]) / np.mean([r["time_s"] for r in rs])),
    }
    for k in ("same_decision_and_target", "same_decision", "same_target", "pck5", "kept"):
      s[k] = wmean(k)
    if "certified" in rs[0]:
      s["certified"] = wmean("certified")
    for k in (
      "differing",
      "differing_with_truth",
      "differing_this_correct",
      "differing_dense_correct",
    ):
      s[k] = int(sum(r[k] for r in rs))
    per_seq = PAIRS_PER_SEQUENCE.get(setting)
    if per_seq and size == "256x320":
      s["est_s_per_20_frame_sequence"] = s["time_s_per_pair"] * per_seq
    out.append(s)
  return out


def _table(summary: list[dict]) -> str:
  hdr = [
    "size",
    "queries",
    "method",
    "s / pair",
    "speed-up",
    "same decision + target",
    "certified",
    "PCK@5",
    "differing (with truth)",
    "of those correct: this / dense",
  ]
  rows = [
    [
      s["size"],
      f"{s['setting']} ({s['queries_per_pair']:.0f}/pair)",
      s["method"],
      s["time_s_per_pair"],
      s["speedup"],
      f"{s['same_decision_and_target']:.4f}",
      f"{s['certified']:.4f}" if "certified" in s else "",
      f"{s['pck5']:.3f}",
      f"{s['differing']} ({s['differing_with_truth']})",
      f"{s['differing_this_correct']} / {s['differing_dense_correct']}",
    ]
    for s in summary
  ]
  return C.print_table(hdr, rows)


def main(argv=None):
  p = argparse.ArgumentParser(
    description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
  )
  p.add_argument("--seeds", default="6000", help="development sequence seeds (6000-6023)")
  p.add_argument("--sizes", default="128x160,256x320", help="HxW image sizes")
  p.add_argument("--settings", default="demo,paper", help=f"query settings of {sorted(SETTINGS)}")
  p.add_argument("--repeats", type=int, default=1, help="timed calls per method and pair")
  p.add_argument("--data", default=None, help="folder for the rendered sequences (kept)")
  p.add_argument(
    "--precision-emulation",
    action="store_true",
    help="also the fast matcher on TF32-rounded inputs and with bf16 products",
  )
  p.add_argument("--quick", "--tiny", dest="quick", action="store_true", help="smoke run")
  p.add_argument("--out", default=None)
  a = p.parse_args(argv)
  seeds = [int(s) for s in a.seeds.split(",") if s]
  bad = [s for s in seeds if s not in DEV_SEEDS]
  if bad:
    p.error(f"--seeds: only development seeds 6000-6023, got {bad}")
  a.settings = [s for s in a.settings.split(",") if s]
  if not a.settings or set(a.settings) - set(SETTINGS):
    p.error(f"--settings: choose from {sorted(SETTINGS)}, got {a.settings}")
  sizes = [tuple(int(v) for v in s.split("x")) for s in a.sizes.split(",") if s]
  a.frames = 31  # the paper's widest pair (0, 30)
  import ddl_jax

  if a.quick:
    sizes, seeds, a.frames, a.repeats = [(48, 64)], seeds[:1], 4, 1
    model = ddl_jax.FCDenseNet(**C.TINY_MODEL)
    variables = ddl_jax.init_variables(model, seed=0)
  else:
    model, variables = ddl_jax.load_pretrained()
  rows = []
  with tempfile.TemporaryDirectory(prefix="ddl_sfm_matching_") as tmp:
    root = Path(a.data) if a.data else Path(tmp)
    for seed in seeds:
      for size in sizes:
        rows += _run_size(root, seed, size, model, variables, a)
  summary = _summary(rows)
  table = _table(summary)
  payload = {
    "benchmark": "sfm_matching",
    "machine": C.machine_info(),
    "tiny": a.quick,
    "config": {**vars(a), "sizes": [f"{h}x{w}" for h, w in sizes], "seeds": seeds},
    "results": rows,
    "summary": summary,
    "table_md": table,
  }
  C.write_json(a.out, payload)
  return payload


if __name__ == "__main__":
  main()
