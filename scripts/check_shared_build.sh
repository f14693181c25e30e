#!/usr/bin/env bash
# The README's two commands (`cargo run --release -- prep`, `cargo test --release
# --workspace`) must share one build: cargo resolves dev-dependencies' features only for
# test builds, so a crate whose features differ between the two is compiled twice (and
# everything above it). Prints every crate whose features differ; exits 1 if there is one.
set -euo pipefail
cd "$(dirname "$0")/.."
t=$(mktemp -d)
trap 'rm -rf "$t"' EXIT
cargo tree --workspace -e normal,build,dev -f '{p} [{f}]' --prefix none | sort -u > "$t/test"
cargo tree -p manidext -e normal,build -f '{p} [{f}]' --prefix none | sort -u > "$t/run"
python3 - "$t/test" "$t/run" <<'PY'
import sys
def load(p):
    d = {}
    for line in open(p):
        line = line.strip()
        if not line:
            continue
        name = line.split(' [')[0].replace(' (*)', '')
        feats = line[line.index('[') + 1:line.rindex(']')] if '[' in line else ''
        d.setdefault(name, set()).update(f for f in feats.split(',') if f)
    return d
test, run = load(sys.argv[1]), load(sys.argv[2])
bad = [k for k in sorted(run) if k in test and test[k] != run[k]]
for k in bad:
    print(f"{k}: test build adds {sorted(test[k] - run[k])}, run build adds {sorted(run[k] - test[k])}")
print("the run and test builds share every crate" if not bad else f"{len(bad)} crates are built twice")
sys.exit(1 if bad else 0)
PY
