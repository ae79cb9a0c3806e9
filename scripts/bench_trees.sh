#!/usr/bin/env bash
# Before/after timings of two source trees in one run (issue #46): benchmarks/safety.py,
# set.py and mpc.py of each tree, with that tree's src on PYTHONPATH, alternating
# (base, this; then this, base), at small sizes. Prints every row's median per tree
# and the ratio this/base. Usage: scripts/bench_trees.sh BASE_TREE [THIS_TREE]
set -euo pipefail
BASE=${1:?usage: scripts/bench_trees.sh BASE_TREE [THIS_TREE]}
THIS=${2:-$(cd "$(dirname "$0")/.." && pwd)}
PY=${PYTHON:-python}
LOGS=$(mktemp -d)
run() {  # run TREE NAME ROUND
  local tree=$1 name=$2 round=$3 args
  case $name in
    safety) args="--sizes 30 --repeats 50 --steps 0" ;;
    set) args="--agents 30 300 --repeats 50 --phi pv" ;;
    mpc) args="--batch 10 --repeats 15" ;;
  esac
  # shellcheck disable=SC2086
  PYTHONPATH="$tree/src" "$PY" "$tree/benchmarks/$name.py" $args \
    >"$LOGS/$name.$(basename "$tree").$round.txt" 2>&1
}
for name in safety set mpc; do
  run "$BASE" $name 1; run "$THIS" $name 1
  run "$THIS" $name 2; run "$BASE" $name 2
done
"$PY" - "$LOGS" "$(basename "$BASE")" "$(basename "$THIS")" <<'PY'
import re, statistics, sys
from pathlib import Path
logs, base, this = Path(sys.argv[1]), sys.argv[2], sys.argv[3]
PATTERNS = {
    "safety": (r"(\d+) agents\s+(\w+)\s+DNC\s+([\d.]+) ms.*DNC\+filter\s+([\d.]+) ms",
               lambda m: {f"{m[1]} {m[2]} DNC": m[3], f"{m[1]} {m[2]} DNC+filter": m[4]}),
    "set": (r"^(\S+)\s+(\d+) agents: median\s+([\d.]+) us",
            lambda m: {f"{m[1]} n={m[2]}": m[3]}),
    "mpc": (r"^(cmpc|dmpc)\s+\S+\s+\d+\s+(\d+)\s+([\d.]+)",
            lambda m: {f"{m[1]} B={m[2]}": m[3]}),
}
for name, (pat, rows) in PATTERNS.items():
    got = {}
    for tree in (base, this):
        for f in sorted(logs.glob(f"{name}.{tree}.*.txt")):
            for line in f.read_text().splitlines():
                if (m := re.search(pat, line)):
                    for k, v in rows(m).items():
                        got.setdefault(k, {}).setdefault(tree, []).append(float(v))
    unit = "us" if name == "set" else "ms"
    print(f"== benchmarks/{name}.py (median of 2 runs per tree, {unit})")
    for k, t in got.items():
        b, a = statistics.median(t.get(base, [float("nan")])), statistics.median(t.get(this, [float("nan")]))
        print(f"  {k:28s} base {b:12.3f}  this {a:12.3f}  this/base {a / b:6.3f}")
PY
echo "logs: $LOGS"
