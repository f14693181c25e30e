#!/usr/bin/env bash
# Stage-1 training step at the paper's sizes (batch 32, L 120, latent 512): flex
# (`cargo bench -p train --bench step`, the training loop's own step on windows of the
# sample's prep output) against the same model and step in PyTorch
# (scripts/bench_train_step.py), at 1 and 2 threads, printed as a ratio per thread count;
# plus the loader's windows/s against what the step consumes.
# Then the same for a stage-2 step (ManiDext: MANO passes, residual, six losses) against
# scripts/bench_train_step2.py, with the time spent in the MANO passes and the penetration.
# Usage: scripts/bench_train.sh [STEPS] [STAGE2_STEPS]   (timed steps per run after one
# warm-up: default 3 and 1; 0 skips that stage)
# PyTorch comes from PyPI into a virtual environment of this script's own (about 6 GB of
# CUDA wheels even for CPU use): BENCH_VENV (default target/bench-venv) or PYTHON to reuse one.
set -euo pipefail
cd "$(dirname "$0")/.."
steps="${1:-3}"
steps2="${2:-1}"
if [[ -z "${PYTHON:-}" ]]; then
  venv="${BENCH_VENV:-target/bench-venv}"
  if [[ ! -x "$venv/bin/python" ]]; then
    python3 -m venv "$venv"
    "$venv/bin/pip" install --quiet --progress-bar off torch numpy
  fi
  PYTHON="$venv/bin/python"
fi
# absolute (stage 2 runs from scripts/), keeping the venv's own path (realpath would leave it)
if [[ "$PYTHON" == */* ]]; then PYTHON="$(cd "$(dirname "$PYTHON")" && pwd)/$(basename "$PYTHON")"; fi
cargo build --release --quiet
[[ -f out/sample/manifest.json ]] || target/release/manidext prep
# the benchmark binary, built once (later source edits do not change a running benchmark);
# STEP_BIN= times another build of it (an older commit's, for a before/after)
step_bin="${STEP_BIN:-$(cargo bench -p train --bench step --no-run 2>&1 | sed -nE 's/.*Executable .*\((.*)\).*/\1/p')}"
[[ -x "$step_bin" ]] || { echo "could not build the step benchmark" >&2; exit 1; }
step_bin="$(realpath "$step_bin")"
# peak RSS (MiB) of the last measured command, from GNU time
rss_file="$(mktemp)"
trap 'rm -f "$rss_file"' EXIT
timed() { /usr/bin/time -f '%M' -o "$rss_file" "$@"; }
rss() { awk '{ printf "%.0f", $1 / 1024 }' "$rss_file"; }
declare -A flex torch flex_rss torch_rss
for threads in 1 2; do
  [[ "$steps" -gt 0 ]] || break
  echo "== threads $threads"
  line="$(cd train && RAYON_NUM_THREADS=$threads BENCH_STEPS=$steps timed "$step_bin" | tee >(cat >&2) | grep '^flex stage1 step')"
  flex[$threads]="$(sed -E 's/.*mean ([0-9.]+) s.*/\1/' <<<"$line")"
  flex_rss[$threads]="$(rss)"
  line="$(timed "$PYTHON" scripts/bench_train_step.py --threads "$threads" --steps "$steps" | tee >(cat >&2) | grep '^pytorch')"
  torch[$threads]="$(sed -E 's/.*mean ([0-9.]+) s.*/\1/' <<<"$line")"
  torch_rss[$threads]="$(rss)"
done
if [[ "$steps" -gt 0 ]]; then
echo
echo "stage 1: threads  flex s/step  pytorch s/step  flex/pytorch  flex MiB  pytorch MiB"
for threads in 1 2; do
  awk -v t="$threads" -v f="${flex[$threads]}" -v p="${torch[$threads]}" -v fm="${flex_rss[$threads]}" -v pm="${torch_rss[$threads]}" \
    'BEGIN { printf "%16d  %11.3f  %14.3f  %12.2f  %8d  %11d\n", t, f, p, f / p, fm, pm }'
done
awk -v a="${flex[1]}" -v b="${flex[2]}" 'BEGIN { printf "stage 1: flex speedup from 1 to 2 threads %.2fx\n", a / b }'
fi

[[ "$steps2" -gt 0 ]] || exit 0
declare -A flex2 torch2 flex2_rss torch2_rss
for threads in 1 2; do
  echo "== stage 2, threads $threads"
  line="$(cd train && RAYON_NUM_THREADS=$threads BENCH_STAGE=2 BENCH_STEPS=$steps2 timed "$step_bin" | tee >(cat >&2) | grep '^flex stage2 step')"
  flex2[$threads]="$(sed -E 's/.*mean ([0-9.]+) s.*/\1/' <<<"$line")"
  flex2_rss[$threads]="$(rss)"
  line="$(cd scripts && timed "$PYTHON" bench_train_step2.py --threads "$threads" --steps "$steps2" | tee >(cat >&2) | grep '^pytorch')"
  torch2[$threads]="$(sed -E 's/.*mean ([0-9.]+) s.*/\1/' <<<"$line")"
  torch2_rss[$threads]="$(rss)"
done
echo
echo "stage 2: threads  flex s/step  pytorch s/step  flex/pytorch  flex MiB  pytorch MiB"
for threads in 1 2; do
  awk -v t="$threads" -v f="${flex2[$threads]}" -v p="${torch2[$threads]}" -v fm="${flex2_rss[$threads]}" -v pm="${torch2_rss[$threads]}" \
    'BEGIN { printf "%16d  %11.3f  %14.3f  %12.2f  %8d  %11d\n", t, f, p, f / p, fm, pm }'
done
awk -v a="${flex2[1]}" -v b="${flex2[2]}" 'BEGIN { printf "stage 2: flex speedup from 1 to 2 threads %.2fx\n", a / b }'
