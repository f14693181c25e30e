#!/usr/bin/env bash
# The golden winding numbers of eval's inside test (issue 47), from libigl (PyPI, in a venv of
# its own: target/igl-venv): train/tests/fixtures/winding/sample.json always, and real.json
# (digests only: see the script) when ARCTIC_ROOT is given or ../shared/data/arctic exists.
#
#   scripts/winding_golden.sh [ARCTIC_ROOT]     # then commit train/tests/fixtures/winding/
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-target/igl-venv/bin/python}
if [ ! -x "$PYTHON" ]; then
    python3 -m venv target/igl-venv
    target/igl-venv/bin/pip install -q libigl numpy
fi
root=${1:-}
[ -z "$root" ] && [ -d ../shared/data/arctic ] && root=../shared/data/arctic
"$PYTHON" scripts/winding_golden.py ${root:+"$root"}
