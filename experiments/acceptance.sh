#!/usr/bin/env bash
# Issue-6 acceptance on the two further held-out sequences (seeds 5001, 5002; rendered by
# experiments/ablation.sh into OUT/seq5001, OUT/seq5002), with the demo's task settings
# (ddl_jax/demo.py); seed 5000 is the demo itself. Usage: experiments/acceptance.sh OUT MORE_OUT
set -euo pipefail
cd "$(dirname "$0")/.."
A=${1:-ablation_out}; M=${2:-acceptance_out}
for s in 5001 5002; do
  [ -f "$A/seq$s/meta.json" ] || python -m ddl_jax.data.synthetic --out "$A/seq$s" --seed $s \
      --frames 20 --height 128 --width 160 --texture-scarcity 0.7 --num-points 2000 --overwrite
  python eval.py --config=configs/eval.py --config.task=pck --config.sequences=$A/seq$s --config.model=pretrained \
      --config.pck.interval=10 --config.pck.max_pairs=60 --config.pck.max_points=300 --workdir=$M/pck_$s
  python eval.py --config=configs/eval.py --config.task=flow --config.sequences=$A/seq$s --config.model=pretrained \
      --config.flow.gaps="(1,3,6)" --config.flow.num_sources=3 --config.flow.step=2 --workdir=$M/flow_$s
  python eval.py --config=configs/eval.py --config.task=sfm --config.sequences=$A/seq$s --config.model=pretrained \
      --config.sfm.window=8 --workdir=$M/sfm_$s
done
for f in $M/*/results.md; do echo "## $f"; cat "$f"; done
