#!/usr/bin/env bash
# Issue-6 acceptance on two further held-out sequences (seeds 5001, 5002; never used in
# training): the demo itself (ddl_jax/demo.py: same rendering and task settings) with other
# seeds; seed 5000 is `make demo`. Usage: experiments/acceptance.sh OUT
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-acceptance_out}
for s in 5001 5002; do
  python -m ddl_jax.demo --seed $s --out "$OUT/seed$s"
done
