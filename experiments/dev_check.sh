#!/usr/bin/env bash
# A model on the development sequences (seeds 6000-6003, rendered like the demo's; never the
# evaluation seeds 5000-5002): PCK and flow with the demo's flags (docs/results.md, "Models trained
# and not shipped"). sfm_options.py renders the sequences (and runs ddl's SfM on them, 4-frame window).
# Usage: experiments/dev_check.sh MODEL OUT   (MODEL: pretrained, a workdir, WORKDIR@STEP, ...)
set -euo pipefail
cd "$(dirname "$0")/.."
MODEL=${1:?model}; OUT=${2:?output folder}
python experiments/sfm_options.py --methods dense --variants auto_window4_grid2 --model "$MODEL" --out "$OUT"
SEQS=$(ls -d "$OUT"/heldout_seed600[0-3] | paste -sd,)
python eval.py --config=configs/eval.py --config.task=pck --config.methods=ddl --config.pck.interval=10 \
  --config.pck.max_pairs=60 --config.pck.max_points=300 --config.sequences="$SEQS" --config.model="$MODEL" \
  --workdir="$OUT/pck"
python eval.py --config=configs/eval.py --config.task=flow --config.methods=ddl,dense_sift "--config.flow.gaps=(1,3,6)" \
  --config.flow.num_sources=3 --config.flow.step=2 --config.sequences="$SEQS" --config.model="$MODEL" \
  --workdir="$OUT/flow"
