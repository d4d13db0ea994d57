#!/usr/bin/env bash
# The paper's classifier study, replicated in simulation (docs/classifier.md has the results).
#
#   bash benchmarks/replicate_paper.sh [OUT_DIR]      # default: /tmp/phrilab-replication
#
# Steps whose output already exists are skipped (rerun into a new folder to redo them).
#
# 1. training study (7 participants, T1-T3, plywood, 2000 rpm)    -> OUT/training
# 2. train the MLP on it                                          -> OUT/model.phm
# 3. testing study with the MLP and processor in the loop          -> OUT/testing-mlp
#    (12 new participants, C1-C3, cardboard, 4500 rpm)
# 4. evaluate the MLP on it                                        -> OUT/eval-mlp.json
# 5. the rules baseline: offline on the same trials, and in the loop of its own testing
#    study (for the effects)                                       -> OUT/eval-rules*.json
# 6. the paper's statistics and figures of the testing study with the MLP in the loop, and
#    of the one with ground-truth labels (report.html: the paper's table beside this one)
#                                                                  -> OUT/analysis-mlp/,
#                                                                     OUT/analysis-oracle/
# Timings of every step go to OUT/timings.txt.
set -euo pipefail
OUT="${1:-/tmp/phrilab-replication}"
PHRILAB="${PHRILAB:-$(dirname "$0")/../.venv/bin/phrilab}"
mkdir -p "$OUT"
: > "$OUT/timings.txt"

step() {  # step NAME COMMAND...: run, time, log
    local name="$1"; shift
    local t0=$SECONDS
    echo "== $name: $*" | tee -a "$OUT/timings.txt" >&2
    "$@"
    echo "   $name took $((SECONDS - t0)) s" | tee -a "$OUT/timings.txt" >&2
}

[ -e "$OUT/training" ] || step simulate-training \
    "$PHRILAB" simulate --preset paper-training --seed 1 --out "$OUT/training"
[ -e "$OUT/model.phm" ] || step train \
    "$PHRILAB" train --data "$OUT/training" --out "$OUT/model.phm" --seed 1 --json \
    > "$OUT/train.json"
[ -e "$OUT/testing-mlp" ] || step simulate-testing-mlp \
    "$PHRILAB" simulate --preset paper-testing --seed 2 --labels "$OUT/model.phm" \
    --out "$OUT/testing-mlp" | tee "$OUT/testing-mlp.txt"
step evaluate-mlp \
    "$PHRILAB" evaluate --model "$OUT/model.phm" --data "$OUT/testing-mlp" --json \
    > "$OUT/eval-mlp.json"
"$PHRILAB" evaluate --model "$OUT/model.phm" --data "$OUT/testing-mlp" > "$OUT/eval-mlp.txt"
step evaluate-rules-offline \
    "$PHRILAB" evaluate --source rules --data "$OUT/testing-mlp" --json \
    > "$OUT/eval-rules-offline.json"
[ -e "$OUT/testing-rules" ] || step simulate-testing-rules \
    "$PHRILAB" simulate --preset paper-testing --seed 2 --labels rules \
    --out "$OUT/testing-rules" | tee "$OUT/testing-rules.txt"
step evaluate-rules \
    "$PHRILAB" evaluate --source recorded --data "$OUT/testing-rules" --json \
    > "$OUT/eval-rules.json"
"$PHRILAB" evaluate --source recorded --data "$OUT/testing-rules" > "$OUT/eval-rules.txt"
[ -e "$OUT/testing-oracle" ] || step simulate-testing-oracle \
    "$PHRILAB" simulate --preset paper-testing --seed 2 --out "$OUT/testing-oracle" \
    | tee "$OUT/testing-oracle.txt"
# A second draw of 12 testing participants, for the spread between draws.
[ -e "$OUT/testing-mlp-s1" ] || step simulate-testing-mlp-seed1 \
    "$PHRILAB" simulate --preset paper-testing --seed 1 --labels "$OUT/model.phm" \
    --out "$OUT/testing-mlp-s1" | tee "$OUT/testing-mlp-s1.txt"
"$PHRILAB" evaluate --model "$OUT/model.phm" --data "$OUT/testing-mlp-s1" --json \
    > "$OUT/eval-mlp-s1.json"
[ -e "$OUT/testing-oracle-s1" ] || step simulate-testing-oracle-seed1 \
    "$PHRILAB" simulate --preset paper-testing --seed 1 --out "$OUT/testing-oracle-s1" \
    | tee "$OUT/testing-oracle-s1.txt"
"$PHRILAB" label --data "$OUT/testing-mlp" > "$OUT/labels-testing.txt"
"$PHRILAB" label --data "$OUT/training" > "$OUT/labels-training.txt"
"$PHRILAB" bench infer --model "$OUT/model.phm" --json > "$OUT/bench-infer.json"
[ -e "$OUT/analysis-oracle" ] || step analyze-testing-oracle \
    "$PHRILAB" analyze "$OUT/testing-oracle" --out "$OUT/analysis-oracle" --json \
    > "$OUT/analysis-oracle.json"
[ -e "$OUT/analysis-mlp" ] || step analyze-testing-mlp \
    "$PHRILAB" analyze "$OUT/testing-mlp" --out "$OUT/analysis-mlp" | tee "$OUT/analysis-mlp.txt"
echo "results in $OUT; the study report: $OUT/analysis-mlp/report.html"
