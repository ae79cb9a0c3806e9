#!/usr/bin/env bash
# Set up and run the main job on the embedded defaults; results land in runs/demo.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
out=${1:-runs/demo}
.venv/bin/neuroflock simulate basic --controller cmpc --runs 10 --out "$out/cmpc"
.venv/bin/neuroflock simulate basic --controller reynolds --runs 10 --out "$out/reynolds"
.venv/bin/neuroflock animate "$out/cmpc" --out "$out/cmpc/flock.gif"
echo "results: $out/*/metrics.json, animation: $out/cmpc/flock.gif"
