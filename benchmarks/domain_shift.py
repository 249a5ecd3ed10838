"""How much a synthetic domain shift costs a model: PCK on the default and a named domain.

On development synthetic sequences (seeds 6000-6023 only; the evaluation seeds are never
rendered here), each seed is rendered twice, in the generator's default domain and in
`--domain` (`ddl_jax.data.synthetic.domain.DOMAINS`), with the same scene, trajectory
seed and size; the PCK task (`ddl_jax.evaluation`, the demo's PCK options: pairs 10 frames
apart at most, 300 points) runs with `--model` (default: the shipped model) and dense SIFT
on both. Writes per-domain PCK@{5,10,20} and the drop.

  python benchmarks/domain_shift.py --seeds 6000,6001,6002,6003,6004,6005 \\
      --out benchmarks/results/domain_shift.json
  python benchmarks/domain_shift.py --quick --out /tmp/d.json      # smoke run, tiny sizes
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402

DEV_SEEDS = range(6000, 6024)
PCK_OPTIONS = {"interval": 10, "max_pairs": 60, "max_points": 300}  # the demo's


def _pck(seqs: list[Path], model: str, workdir: Path) -> dict:
  from ddl_jax.evaluation import evaluate, get_config

  c = get_config("pck")
  c.sequences, c.model, c.methods = ",".join(str(s) for s in seqs), model, "ddl,dense_sift"
  for k, v in PCK_OPTIONS.items():
    c.pck[k] = v
  return evaluate(c, workdir)["methods"]


def main(argv=None):
  p = argparse.ArgumentParser(
    description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
  )
  p.add_argument("--seeds", default="6000,6001,6002,6003,6004,6005")
  p.add_argument("--domain", default="stained")
  p.add_argument("--model", default="pretrained")
  p.add_argument("--frames", type=int, default=20)
  p.add_argument("--size", default="128x160", help="HxW")
  p.add_argument("--texture-scarcity", type=float, default=0.7, help="the demo's")
  p.add_argument("--quick", action="store_true", help="smoke run: one seed, 4 frames, 64x80")
  p.add_argument("--out", default=None)
  a = p.parse_args(argv)
  seeds = [int(s) for s in a.seeds.split(",") if s]
  bad = [s for s in seeds if s not in DEV_SEEDS]
  if bad:
    p.error(f"--seeds: only development seeds 6000-6023, got {bad}")
  h, w = (int(v) for v in a.size.split("x"))
  if a.quick:
    seeds, a.frames, h, w = seeds[:1], 4, 64, 80
  from ddl_jax.data.synthetic import generate_sequence

  results = {}
  with tempfile.TemporaryDirectory(prefix="ddl_domain_shift_") as tmp:
    for domain in ("default", a.domain):
      seqs = []
      for seed in seeds:
        seq = Path(tmp) / domain / f"seq{seed}"
        generate_sequence(
          seq,
          seed=seed,
          frames=a.frames,
          height=h,
          width=w,
          texture_scarcity=a.texture_scarcity,
          num_points=2000,
          domain=domain,
        )
        seqs.append(seq)
      results[domain] = _pck(seqs, a.model, Path(tmp) / f"pck_{domain}")
      print(f"[domain_shift] {domain}: {results[domain]}", flush=True)
  rows = []
  for method in results["default"]:
    for k in ("pck@5", "pck@10", "pck@20"):
      d0, d1 = results["default"][method].get(k), results[a.domain][method].get(k)
      rows.append([method, k, d0, d1, None if d0 is None or d1 is None else d1 - d0])
  table = C.print_table(["method", "metric", "default", a.domain, "change"], rows)
  payload = {
    "benchmark": "domain_shift",
    "machine": C.machine_info(),
    "config": {**vars(a), "seeds": seeds, "pck": PCK_OPTIONS},
    "results": results,
    "table_md": table,
  }
  C.write_json(a.out, payload)
  return payload


if __name__ == "__main__":
  main()
