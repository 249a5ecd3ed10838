#!/usr/bin/env bash
# Acceptance on held-out sequences (never used in training): the demo itself (ddl_jax/demo.py:
# same rendering and task settings) for each seed, into OUT/seed<S>; seed 5000 is `make demo`.
# Usage: experiments/acceptance.sh OUT [SEEDS [DEMO ARGS...]]
#   SEEDS defaults to "5001 5002"; docs/results.md uses "5000 5001 5002 7000 7001 7002 7003 7004";
#   DEMO ARGS go to every demo run (e.g. --tasks sfm --refine).
# Then: python experiments/acceptance_table.py OUT --seeds 5000,5001,5002 (--sfm-only after --tasks sfm)
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-acceptance_out}
SEEDS=${2:-5001 5002}
shift $(( $# < 2 ? $# : 2 ))
for s in $SEEDS; do
  python -m ddl_jax.demo --seed "$s" --out "$OUT/seed$s" "$@"
done
