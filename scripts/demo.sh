#!/usr/bin/env bash
# Set up and run the main job: the quick profile of `neuroflock reproduce` (the paper's
# controllers and the shipped models on Tables I-III and Fig. 5, 10 runs each; latency
# and wind with and without compensation; a small model trained end to end as a chain
# check; the self-contained report), within 6 minutes on 2 cores, setup included.
# Output: runs/report (index.html).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
out=${1:-runs/report}
.venv/bin/neuroflock reproduce --profile quick --out "$out"
echo "report: $out/index.html: one self-contained file, open it in a web browser"
echo "  (e.g. xdg-open $out/index.html, or copy it to a machine that has one)"
