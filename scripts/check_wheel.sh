#!/usr/bin/env bash
# Check a non-editable install: build a wheel of this checkout, install it into a fresh
# virtual environment, run `neuroflock reproduce --profile quick --only basic` from a
# temporary folder outside the checkout and check that the report exists.
#
# Dependencies are not downloaded again: the fresh venv (no system site-packages) gets
# a .pth file that appends the project .venv's site-packages (jax, flax, ... installed
# by scripts/setup.sh), and the wheel goes in with --no-deps. A plain path in a .pth
# does not run the .pth files of that folder, so the project's editable install stays
# invisible: neuroflock comes from the wheel only, which the script checks. Building
# the wheel takes setuptools>=77 from the package index (pip's build isolation; pip
# caches it after the first run).
#
# Usage: bash scripts/check_wheel.sh [more reproduce flags, e.g. --workers 2]
set -euo pipefail
repo="$(cd "$(dirname "$0")/.." && pwd)"
py="$repo/.venv/bin/python"
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT

# Build from a copy of the sources, so that no build/ folder lands in the checkout.
mkdir "$tmp/sources"
cp "$repo/pyproject.toml" "$repo/README.md" "$tmp/sources/"
cp -r "$repo/src" "$tmp/sources/src"
find "$tmp/sources" \( -name __pycache__ -o -name '*.egg-info' \) -prune -exec rm -rf {} +
"$py" -m pip wheel --quiet --no-deps --wheel-dir "$tmp/dist" "$tmp/sources"
wheel=$(ls "$tmp"/dist/neuroflock-*.whl)
"$py" - "$wheel" <<'PY'
import sys, zipfile
names = set(zipfile.ZipFile(sys.argv[1]).namelist())
need = ["neuroflock/configs/profiles/quick.toml", "neuroflock/configs/profiles/paper.toml",
        "neuroflock/configs/paper/table1_basic.toml", "neuroflock/workflows/player.js"]
missing = [n for n in need if n not in names]
if missing:
    sys.exit(f"check_wheel: the wheel lacks {missing}")
PY

"$py" -m venv "$tmp/venv"
purelib='import sysconfig; print(sysconfig.get_paths()["purelib"])'
site_new=$("$tmp/venv/bin/python" -c "$purelib")
"$py" -c "$purelib" > "$site_new/neuroflock_check_deps.pth"
"$tmp/venv/bin/python" -m pip install --quiet --no-deps --no-index "$wheel"

mkdir "$tmp/elsewhere"
cd "$tmp/elsewhere"
where=$("$tmp/venv/bin/python" -c 'import neuroflock; print(neuroflock.__file__)')
case "$where" in
  "$site_new"/*) ;;
  *) echo "check_wheel: neuroflock imported from $where, not from the wheel" >&2; exit 1 ;;
esac
start=$SECONDS
"$tmp/venv/bin/neuroflock" reproduce --profile quick --only basic --out report "$@"
test -s report/index.html
echo "check_wheel: OK, report/index.html written by the wheel's neuroflock" \
  "($((SECONDS - start)) s for reproduce)"
