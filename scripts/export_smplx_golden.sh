#!/usr/bin/env bash
# The golden files of `export --format npz` (issue 39): the test writes its npz files
# (MANIDEXT_EXPORT_NPZ_OUT; it fails the first time, before the golden files exist), then
# smplx (PyTorch, ~6 GB, in a venv of its own: target/smplx-venv) poses them.
#
#   scripts/export_smplx_golden.sh         # then commit train/tests/fixtures/export_smplx/
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-target/smplx-venv/bin/python}
if [ ! -x "$PYTHON" ]; then
    python3 -m venv target/smplx-venv
    target/smplx-venv/bin/pip install -q smplx numpy scipy
fi
rm -rf target/export-npz
MANIDEXT_EXPORT_NPZ_OUT="$PWD/target/export-npz" cargo test --release --workspace --test it -- the_npz_poses_into_our_vertices_through_smplx || true
"$PYTHON" scripts/export_smplx_golden.py target/export-npz
