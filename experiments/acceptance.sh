#!/usr/bin/env bash
# Issue-6 acceptance on further held-out sequences (never used in training or for any
# decision): the demo itself (ddl_jax/demo.py: same rendering and task settings) with other
# seeds; seed 5000 is `make demo`. Usage: experiments/acceptance.sh OUT [SEEDS]
#   SEEDS defaults to "5001 5002"; the second held-out set (session 20) is "7000 7001 7002 7003 7004".
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-acceptance_out}
SEEDS=${2:-5001 5002}
for s in $SEEDS; do
  python -m ddl_jax.demo --seed "$s" --out "$OUT/seed$s"
done
