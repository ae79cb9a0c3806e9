#!/usr/bin/env bash
# Set up and run the main job: the quick profile of `neuroflock reproduce` (the shipped
# models beside CMPC, DMPC and Reynolds on every scenario, 20 runs each; a small model
# trained end to end as a chain check; the self-contained report): 5-11 minutes on 2
# cores, setup included (README). Output: runs/report (index.html).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
out=${1:-runs/report}
.venv/bin/neuroflock reproduce --profile quick --out "$out"
echo "report: $out/index.html"
