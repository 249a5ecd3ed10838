#!/usr/bin/env bash
# One prepared training run for a lent accelerator machine (the `device` tool: one command of at
# most 10 minutes, 15 minutes of device time per session; no internet there).
#
#   here, once:   experiments/device_wheels.sh          # .whl/: the packages that image lacks
#   device run:   bash experiments/device_train.sh      (carry [".whl"], timeout_s 590)
#   CPU dry run:  QUICK=1 OUT=/tmp/dev_out bash experiments/device_train.sh
#   (EXTRA="--config.X=Y ..." adds train.py flags, to rendering and training alike; RUN, NAME, PY,
#   BUDGET, INIT, VARIANT, WHEELS: see below)
#
# Steps: install the carried wheels (if any), render the training sequences of
# configs/synthetic.py:$VARIANT with 16 processes, train for $BUDGET seconds (the run is then
# killed; training resumes from checkpoints, so the latest one is the result), and write into
# $OUT: device.txt (what ran it), render.log, train.log, metrics.jsonl and the latest
# checkpoint as $NAME.msgpack + $NAME.json (ddl_jax.pretrained format; evaluate it here with
# --model $OUT/$NAME.msgpack). The adoption rule for its results: docs/decision_log.md.
set -euo pipefail
cd "$(dirname "$0")/.."
: "${OUT:?set OUT to the folder the outputs go to (the device tool sets it)}"
VARIANT=${VARIANT:-gpu128}
BUDGET=${BUDGET:-330}
INIT=${INIT:-pretrained}
NAME=${NAME:-device_gpu128}
RUN=${RUN:-/tmp/ddl_device_run}
PY=${PY:-python3}
if [[ -n "${QUICK:-}" ]]; then  # the same steps with the tiny :quick network, on any machine
  VARIANT="$VARIANT,quick"; BUDGET=${QUICK_BUDGET:-40}; INIT=""; NAME=device_quick
  EXTRA="--config.data.synthetic.workers=2 ${EXTRA:-}"  # still in worker processes, fewer of them
fi
mkdir -p "$OUT" "$RUN"
export PYTHONPATH=$PWD${PYTHONPATH:+:$PYTHONPATH}  # ddl_jax from this checkout (not installed there)
WHEELS=${WHEELS-.whl}  # carried wheels (experiments/device_wheels.sh); WHEELS= skips them
if [[ -n "$WHEELS" ]] && compgen -G "$WHEELS/*.whl" >/dev/null; then
  $PY -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site "$WHEELS"/*.whl
  export PYTHONPATH=/tmp/site${PYTHONPATH:+:$PYTHONPATH}
fi
{
  date -u; uname -m; nproc
  nvidia-smi -L 2>/dev/null || echo "no nvidia-smi"
  $PY -c "import jax; print('jax', jax.__version__, jax.devices())"
  echo "VARIANT=$VARIANT BUDGET=$BUDGET INIT=$INIT"
} 2>&1 | tee "$OUT/device.txt"

t0=$(date +%s)
FLAGS=(--config="configs/synthetic.py:$VARIANT" --workdir="$RUN/w" --config.data.synthetic.out_dir="$RUN/data"
       --config.init_from="$INIT" --config.progress=False ${EXTRA:-})
$PY experiments/render_synthetic.py "${FLAGS[@]}" > "$OUT/render.log" 2>&1 || { cat "$OUT/render.log"; exit 1; }
cat "$OUT/render.log"

set +e
timeout "$BUDGET" $PY train.py "${FLAGS[@]}" > "$OUT/train.log" 2>&1
rc=$?
set -e
echo "train rc=$rc after $(( $(date +%s) - t0 )) s (124: stopped by the $BUDGET s budget)" | tee -a "$OUT/device.txt"
if [[ $rc != 0 && $rc != 124 ]]; then tail -n 40 "$OUT/train.log"; exit "$rc"; fi
cp "$RUN/w/metrics.jsonl" "$OUT/"
machine="$(nvidia-smi --query-gpu=name --format=csv,noheader 2>/dev/null | head -n 1 || true)"
$PY experiments/ship_model.py "$RUN/w" --name "$NAME" --out_dir "$OUT" \
  --machine "${machine:-$(uname -m) CPU}, $(nproc) cores; experiments/device_train.sh VARIANT=$VARIANT BUDGET=$BUDGET INIT=$INIT" \
  --note "latest checkpoint of a time-budgeted run" | tee -a "$OUT/device.txt"
tail -n 3 "$OUT/train.log"
