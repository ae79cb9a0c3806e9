#!/usr/bin/env bash
# Set up (every optional extra included) and run the default test suite plus lint.
# Extra arguments go to pytest, e.g. `bash scripts/test.sh -m slow`.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh dev,cluster,onnx,envs,docs
# The report test renders index.html with headless Chromium (Debian package chromium).
if ! command -v chromium >/dev/null 2>&1 && command -v apt-get >/dev/null 2>&1 \
    && [ "$(id -u)" = 0 ]; then
  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null
fi
.venv/bin/ruff check src tests benchmarks studies examples scripts
.venv/bin/ruff format --check src tests benchmarks studies examples scripts
# One pytest worker per core (pytest-xdist), a test module's tests on one worker so that
# its module-scoped fixtures (shared compiled functions, a Ray cluster) are built once:
# 361 s for the default suite on 2 cores against 610 s in one process.
# PYTEST_WORKERS=0 runs it in one process.
.venv/bin/python -m pytest -n "${PYTEST_WORKERS:-auto}" --dist loadfile "$@"
