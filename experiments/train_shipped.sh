#!/usr/bin/env bash
# How the shipped model (ddl_jax/pretrained/default.*) and the ablation models were trained,
# on a 2-core CPU (see README, "The shipped model"). Usage: experiments/train_shipped.sh RUNS_DIR
set -euo pipefail
cd "$(dirname "$0")/.."
RUNS=${1:-runs}
DATA=${DATA:-$RUNS/synthetic_128x160}
PHOTOS=${PHOTOS:-/usr/share/doc/opencv-doc/examples/data}   # Debian's opencv-doc photographs
export DDL_JAX_CONV_IMPL=custom
COMMON="--config.data.synthetic.out_dir=$DATA --config.data.homography_prob=0.2 --config.data.homography_photos=$PHOTOS --config.progress=False"
# 1. the shipped RR model: 500 steps (sequences seeds 1000-1011 train, 1012-1013 validation)
python train.py --config=configs/synthetic.py:cpu128 --workdir=$RUNS/rr --config.num_steps=500 $COMMON
# 2. ablations with the same budget as RR's checkpoint at step 150
for loss in softargmax hardest_contrastive; do
  python train.py --config=configs/synthetic.py:cpu128,loss=$loss --workdir=$RUNS/$loss --config.num_steps=150 $COMMON
done
