#!/usr/bin/env bash
# Set up and run the main job: the paper's chain on the quick profile (CMPC data,
# DNN and LSTM training with DAgger, every controller evaluated on every scenario,
# the self-contained report) in about 10 minutes on 2 cores. Output: runs/report.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
out=${1:-runs/report}
.venv/bin/neuroflock reproduce --profile quick --out "$out"
echo "report: $out/index.html"
