"""How often training sees each distance to the field-of-view rim (decision_log, session 16).

  python experiments/rim_share.py --seqs RUNS/synthetic_128x160/synth_01000 [--range 1,6] \\
      [--edges 0,6,12,20,30,45]

For the sequences' ground-truth correspondences of every pair `--range` frames apart (both
orders are the same pair), bins the smaller of the source's and the target's distance to the
rim (`ddl_jax.data.pairs.rim_distance` of the mask, as `data.rim_band` measures it) and
prints each bin's share of the correspondences beside its share of the field of view.
"""

import argparse

import numpy as np


def rim_shares(seqs, adjacent_range, edges):
  """Shares per rim-distance bin: ``(correspondences (K,), field of view (K,), n correspondences)``.

  ``seqs``: loaded sequences; ``edges``: K lower edges (px), the last bin open.
  """
  from ddl_jax.data.pairs import build_pair_list, common_points, rim_distance, rim_distance_at

  corr, area = [], []
  for seq in seqs:
    dist = rim_distance(seq.mask)
    area.append(dist[seq.mask > 0])
    for _, i, j, _ in build_pair_list(seq, adjacent_range):
      a, b, _ = common_points(seq, int(i), int(j))
      corr.append(np.minimum(rim_distance_at(dist, a), rim_distance_at(dist, b)))
  corr, area = np.concatenate(corr), np.concatenate(area)
  hi = list(edges[1:]) + [np.inf]

  def share(v):
    return np.array([np.mean((v >= a) & (v < b)) for a, b in zip(edges, hi)])

  return share(corr), share(area), corr.size


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  p.add_argument("--seqs", required=True, help="comma-separated sequence folders")
  p.add_argument("--range", default="1,6", help="lo,hi frames apart")
  p.add_argument("--edges", default="0,6,12,20,30,45", help="lower bin edges (px)")
  args = p.parse_args(argv)
  from ddl_jax.data.colmap import load_sequences

  lo, hi = (int(v) for v in args.range.split(","))
  edges = [float(e) for e in args.edges.split(",")]
  corr, area, n = rim_shares(load_sequences(args.seqs.split(",")), (lo, hi), edges)
  print(f"{n} correspondences, pairs {lo}..{hi} frames apart\n")
  print(
    "| distance to the rim (px) | share of the correspondences | share of the field of view |\n|---|---:|---:|"
  )
  for k, a in enumerate(edges):
    label = f"{a:g}-{edges[k + 1]:g}" if k + 1 < len(edges) else f">= {a:g}"
    print(f"| {label} | {100 * corr[k]:.1f} % | {100 * area[k]:.1f} % |")


if __name__ == "__main__":
  main()
