#!/usr/bin/env bash
# PCK of RR vs the ablation losses at the same budgets (150 and 500 steps each) on held-out
# synthetic sequences (seeds 5001, 5002; never used in training), plus the 3000-step RR model and
# its fine-tuned continuations (stage 2; stage 3, the shipped one).
# Usage: experiments/ablation.sh RUNS_DIR OUT   (RUNS_DIR as written by experiments/train_shipped.sh;
# RUN@STEP below reads RUNS_DIR/RUN's checkpoint at STEP; rr_long is stage 1, rr_ft3 stage 2, rr_ft5 stage 3, shipped)
set -euo pipefail
cd "$(dirname "$0")/.."
RUNS=${1:-runs}; OUT=${2:-ablation_out}
mkdir -p "$OUT"
SEQS=""
for seed in 5001 5002; do
  [ -f "$OUT/seq$seed/meta.json" ] || python -m ddl_jax.data.synthetic --out "$OUT/seq$seed" --seed $seed \
      --frames 20 --height 128 --width 160 --texture-scarcity 0.7 --num-points 2000 --overwrite
  SEQS="$SEQS${SEQS:+,}$OUT/seq$seed"
done
RUNS_LIST=${RUNS_LIST:-"rr@150 softargmax@150 hardest_contrastive@150 rr@500 softargmax@500 hardest_contrastive@500 rr_long@3000 rr_ft3@3000 rr_ft5@2000"}
for run in $RUNS_LIST; do
  [ -f "$OUT/${run/@/_}/results.json" ] && continue   # already evaluated
  [ -d "$RUNS/${run%@*}/checkpoints/${run#*@}" ] || { echo "skip $run: no checkpoint yet"; continue; }
  python eval.py --config=configs/eval.py --config.task=pck --config.methods=ddl \
      --config.pck.interval=10 --config.pck.max_pairs=60 --config.pck.max_points=300 \
      --config.sequences="$SEQS" --config.model="$RUNS/$run" --workdir="$OUT/${run/@/_}"
done
python - "$OUT" $RUNS_LIST <<'PY'
import json, sys, pathlib
out = pathlib.Path(sys.argv[1])
rows = []
labels = {}
for r in sys.argv[2:]:
    name, step = r.split("@")
    labels[f"{name}_{step}"] = {"rr_long": f"rr, {step} steps (stage 1)",
                                "rr_ft3": f"rr, 3000 + {step} fine-tuning steps, more data (stage 2; not the same budget)",
                                "rr_ft5": f"rr, 3000 + 3000 + {step} steps on pairs <= 6 frames apart (stage 3, shipped; not the same budget)",
                                }.get(name, f"{name}, {step} steps")
for run, label in labels.items():
    if not (out / run / "results.json").is_file():
        continue
    m = json.loads((out / run / "results.json").read_text())["methods"]["ddl"]
    rows.append(f"| {label} | " + " | ".join(f"{100 * m[k]:.1f}" for k in ("pck@5", "pck@10", "pck@20")) + " |")
table = "| loss, budget | PCK@5 | PCK@10 | PCK@20 |\n|---|---:|---:|---:|\n" + "\n".join(rows) + "\n"
(out / "ablation.md").write_text(table)
print(table)
PY
