#!/usr/bin/env bash
# Trains the shipped model (ddl_jax/pretrained/default.*), the ablation models and the models
# compared with it (docs/results.md), on the CPU. Usage: experiments/train_shipped.sh RUNS_DIR
# Each step writes RUNS_DIR/<run>; RUN@STEP in docs/results.md is that run's checkpoint at STEP.
set -euo pipefail
cd "$(dirname "$0")/.."
RUNS=${1:-runs}
DATA=${DATA:-$RUNS/synthetic_128x160}
PHOTOS=${PHOTOS:-/usr/share/doc/opencv-doc/examples/data}   # Debian's opencv-doc photographs
COMMON="--config.model.conv_impl=custom --config.data.synthetic.out_dir=$DATA --config.data.homography_prob=0.2 --config.data.homography_photos=$PHOTOS --config.progress=False"
# 1. RR: 500 steps (sequences seeds 1000-1011 train, 1012-1013 validation); its checkpoints at
#    150 and 500 steps are the ablation's RR rows
python train.py --config=configs/synthetic.py:cpu128 --workdir=$RUNS/rr --config.num_steps=500 $COMMON
# 2. the 3000-step RR model: that run continued (a copy of its workdir, resumed) to 3000 steps
#    (it was resumed twice, at 500 and at 2000 steps)
[ -d $RUNS/rr_long ] || cp -r $RUNS/rr $RUNS/rr_long
python train.py --config=configs/synthetic.py:cpu128 --workdir=$RUNS/rr_long --config.num_steps=3000 $COMMON
# (shipped before the fine-tuning of step 4; the ablation table's "3000 steps" row)
# 3. ablations with the same budgets as RR (checkpoints at 150 and 500 steps)
for loss in softargmax hardest_contrastive; do
  python train.py --config=configs/synthetic.py:cpu128,loss=$loss --workdir=$RUNS/$loss --config.num_steps=500 $COMMON
done
# 4. stage 2 (shipped until step 6 replaced it): rr_long's weights (step 3000) fine-tuned for 3000 more steps with 36
#    more training sequences (seeds 2000-2035; validation unchanged), 256 correspondences per
#    pair and a lower cyclic LR; the best validation checkpoint (step 3000) is shipped
python train.py --config=configs/synthetic.py:cpu128 --workdir=$RUNS/rr_ft3 --config.num_steps=3000 \
  --config.init_from=$RUNS/rr_long@3000 --config.data.synthetic.extra_train=36 \
  --config.data.sampling_size=256 --config.optim.lr_min=1e-4 --config.optim.lr_max=3e-4 \
  --config.eval_every=250 --config.checkpoint_every=250 $COMMON
python experiments/ship_model.py $RUNS/rr_ft3 --best
# 5. not shipped (docs/results.md, "Models trained and not shipped"): rr_ft3's weights (step 3000) fine-tuned
#    for 2000 more steps with the RR + softargmax loss (the paper's "RR+Softarg.", softargmax
#    weight 0.1), same data and LR. To ship it instead: experiments/ship_model.py $RUNS/rr_ft4 --step 2000
python train.py --config=configs/synthetic.py:cpu128,loss=rr_softargmax --workdir=$RUNS/rr_ft4 --config.num_steps=2000 \
  --config.init_from=$RUNS/rr_ft3@3000 --config.data.synthetic.extra_train=36 \
  --config.data.sampling_size=256 --config.optim.lr_min=1e-4 --config.optim.lr_max=3e-4 \
  --config.eval_every=250 --config.checkpoint_every=250 $COMMON
# 6. stage 3, the shipped model (README, "The shipped model"): stage 2's weights fine-tuned for
#    2000 more steps on pairs 1..6 frames apart only (the SfM pair windows' range; was 1..20), same
#    data and LR; its best validation checkpoint (step 2000) is shipped
python train.py --config=configs/synthetic.py:cpu128 --workdir=$RUNS/rr_ft5 --config.num_steps=2000 \
  --config.init_from=$RUNS/rr_ft3@3000 --config.data.synthetic.extra_train=36 --config.data.adjacent_range="(1,6)" \
  --config.data.sampling_size=256 --config.optim.lr_min=1e-4 --config.optim.lr_max=3e-4 \
  --config.eval_every=250 --config.checkpoint_every=250 $COMMON
python experiments/ship_model.py $RUNS/rr_ft5 --best
# 7. not shipped (docs/results.md): stage 3's weights fine-tuned for 1500 more steps with the RR
#    scale doubled (40), same data and LR; its best validation checkpoint (step 1500) matched better
#    but gave less accurate cameras on the development sequences.
#    To ship it instead: experiments/ship_model.py $RUNS/rr_ft6 --step 1500
python train.py --config=configs/synthetic.py:cpu128 --workdir=$RUNS/rr_ft6 --config.num_steps=1500 \
  --config.init_from=$RUNS/rr_ft5@2000 --config.data.synthetic.extra_train=36 --config.data.adjacent_range="(1,6)" \
  --config.data.sampling_size=256 --config.optim.lr_min=1e-4 --config.optim.lr_max=3e-4 \
  --config.loss.hparams.scale=40.0 --config.eval_every=250 --config.checkpoint_every=250 $COMMON
# 8. not shipped (docs/results.md): stage 3's weights fine-tuned for 1500 more steps on pairs 1..3
#    frames apart only (the demo's ddl window), same data, loss and LR; its final checkpoint (step
#    1500) gave less accurate cameras on the development sequences.
#    To ship it instead: experiments/ship_model.py $RUNS/rr_ft7 --step 1500
python train.py --config=configs/synthetic.py:cpu128 --workdir=$RUNS/rr_ft7 --config.num_steps=1500 \
  --config.init_from=$RUNS/rr_ft5@2000 --config.data.synthetic.extra_train=36 --config.data.adjacent_range="(1,3)" \
  --config.data.sampling_size=256 --config.optim.lr_min=1e-4 --config.optim.lr_max=3e-4 \
  --config.eval_every=250 --config.checkpoint_every=250 $COMMON
# 9. a diagnostic, not a candidate (docs/results.md): the shipped weights (= stage 3, rr_ft5@2000)
#    fine-tuned for 300 steps at 256x320, one pair per step, on the training and validation seeds
#    1000-1013 rendered at that size (the 36 extra sequences not rendered), pairs 1..6 apart, same
#    loss and LR.
python train.py --config=configs/synthetic.py:cpu128 --workdir=$RUNS/rr_hr0 --config.num_steps=300 \
  --config.init_from=pretrained --config.data.adjacent_range="(1,6)" --config.data.batch_size=1 \
  --config.data.image_height=256 --config.data.image_width=320 \
  --config.data.synthetic.height=256 --config.data.synthetic.width=320 \
  --config.data.sampling_size=256 --config.optim.lr_min=1e-4 --config.optim.lr_max=3e-4 \
  --config.eval_every=300 --config.checkpoint_every=50 ${COMMON/$DATA/$RUNS/synthetic_256x320}
# 10. not shipped (docs/results.md): stage 3's weights fine-tuned with stage 3's data, loss and LR,
#     but the correspondences whose source or target lies within 12 px of the field-of-view rim drawn
#     4x as often (data.rim_band / rim_weight); 500 steps, RUNS/rr_ft8@500 (the cyclic LR and the
#     data stream do not depend on num_steps, so a longer run passes through the same checkpoint).
python train.py --config=configs/synthetic.py:cpu128 --workdir=$RUNS/rr_ft8 --config.num_steps=500 \
  --config.init_from=pretrained --config.data.synthetic.extra_train=36 --config.data.adjacent_range="(1,6)" \
  --config.data.sampling_size=256 --config.optim.lr_min=1e-4 --config.optim.lr_max=3e-4 \
  --config.data.rim_band=12 --config.data.rim_weight=4 \
  --config.eval_every=250 --config.checkpoint_every=250 $COMMON
# 11. not shipped (docs/results.md): as step 10 but, instead of
#     the rim weighting, scale augmentation: half of the SfM pairs' target frames magnified by 1..1.3 about the
#     centre with the rim kept (data.zoom_prob / zoom_max); 500 steps, the final checkpoint (RUNS/rr_ft9@500).
python train.py --config=configs/synthetic.py:cpu128 --workdir=$RUNS/rr_ft9 --config.num_steps=500 \
  --config.init_from=pretrained --config.data.synthetic.extra_train=36 --config.data.adjacent_range="(1,6)" \
  --config.data.sampling_size=256 --config.optim.lr_min=1e-4 --config.optim.lr_max=3e-4 \
  --config.data.zoom_prob=0.5 --config.data.zoom_max=1.3 \
  --config.eval_every=250 --config.checkpoint_every=250 $COMMON
