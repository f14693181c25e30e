#!/usr/bin/env bash
# `data/make_synthetic.py --contacts random` writes the set of before the motion set existed,
# bit for bit: the generator of commit REF (default d9d9e78, the last before `--contacts`)
# and today's, both with seed 0 and N sequences (default 24), must write the same files
# (every .npz member's arrays, every pickled dict's arrays, every .ply's bytes); the new one
# adds only grab/grasps.json. Needs numpy, scipy and trimesh (PYTHON, default the
# benchmark's venv target/synth-venv); prints what it compared, exits 1 on a difference.
set -euo pipefail
cd "$(dirname "$0")/../.."
PYTHON=${PYTHON:-target/synth-venv/bin/python}
REF=${REF:-d9d9e78}
N=${N:-24}
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
git show "$REF:data/make_synthetic.py" > "$tmp/old_make_synthetic.py"
PYTHONPATH=data "$PYTHON" "$tmp/old_make_synthetic.py" "$tmp/old" --sequences "$N" > /dev/null
"$PYTHON" data/make_synthetic.py "$tmp/new" --contacts random --sequences "$N" > /dev/null
"$PYTHON" - "$tmp/old" "$tmp/new" <<'PY'
import os, sys
import numpy as np
old, new = sys.argv[1], sys.argv[2]
def files(root):
    return sorted(os.path.relpath(os.path.join(d, f), root) for d, _, fs in os.walk(root) for f in fs)
a, b = files(old), files(new)
extra = sorted(set(b) - set(a))
if sorted(set(a) - set(b)) or extra != ["grab/grasps.json"]:
    sys.exit(f"check_random_identical: different files: missing {sorted(set(a) - set(b))}, extra {extra}")
def flat(value, prefix=""):
    if isinstance(value, dict):
        return {k: v for key, sub in value.items() for k, v in flat(sub, f"{prefix}{key}.").items()}
    return {prefix.rstrip("."): value}
arrays = 0
for name in a:
    p, q = os.path.join(old, name), os.path.join(new, name)
    if name.endswith(".npz"):
        x, y = np.load(p, allow_pickle=True), np.load(q, allow_pickle=True)
        if sorted(x.files) != sorted(y.files):
            sys.exit(f"check_random_identical: {name}: members {x.files} against {y.files}")
        for m in x.files:
            u, v = x[m], y[m]
            if u.dtype == object:
                u, v = flat(u.item()), flat(v.item())
            else:
                u, v = {"": u}, {"": v}
            if u.keys() != v.keys():
                sys.exit(f"check_random_identical: {name}:{m}: keys differ")
            for k in u:
                ua, va = np.asarray(u[k]), np.asarray(v[k])
                if ua.dtype != va.dtype or ua.shape != va.shape or not np.array_equal(ua, va):
                    sys.exit(f"check_random_identical: {name}:{m}.{k} differs")
                arrays += 1
    elif open(p, "rb").read() != open(q, "rb").read():
        sys.exit(f"check_random_identical: {name} differs")
print(f"check_random_identical: {len(a)} files, {arrays} arrays the same as {os.environ.get('REF', 'd9d9e78')}'s generator")
PY
