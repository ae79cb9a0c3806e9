#!/usr/bin/env bash
# The robustness curves of docs/robustness.md for one scenario: every sweep of issue #29
# (noise, delay, dropout, wind) into one folder, sharing the level-0 rows; resumable
# (rerun the same command after a kill). Usage:
#   bash scripts/robustness.sh SCENARIO RUNS OUT CONTROLLERS
#   bash scripts/robustness.sh basic 100 runs/robust/basic cmpc,dmpc,reynolds,dnc:basic-dnn
set -euo pipefail
scen=$1 runs=$2 out=$3 controllers=$4
nf=${NEUROFLOCK:-neuroflock}
for sweep in noise=0,0.1,0.2,0.5 delay=0,1,2,4 dropout=0,0.1,0.3,0.5 wind=0,0.1,0.3; do
  "$nf" evaluate "$scen" --controllers "$controllers" --runs "$runs" --seed 0 \
    --sweep "$sweep" --quiet --out "$out"
done
for kind in noise delay dropout wind; do cat "$out/robustness_$kind.md"; echo; done
