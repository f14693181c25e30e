#!/usr/bin/env bash
# `manidext export --format gltf` checked by other tools (issue 39): Khronos' glTF validator
# (npm gltf-validator) must report no errors on every .glb, and three.js (npm three, its
# GLTFLoader and AnimationMixer) in headless Chromium (Debian's chromium, driven by npm
# playwright-core) must load and draw one, posed mid-sequence: the screenshot goes to
# $W/three.png.
#
#   scripts/gltf_check.sh [GENERATED_DIR]    # default out/generated (the README's chain)
#
# Installs (once): the three npm packages into target/gltf-node, and Debian's chromium
# (apt-get, as root) when /usr/bin/chromium is missing. Environment: W (target/gltf-check),
# BIN (a manidext binary; default: builds target/release/manidext).
set -euo pipefail
cd "$(dirname "$0")/.."
GEN=${1:-out/generated}
W=${W:-target/gltf-check}
N=target/gltf-node
if [[ -z "${BIN:-}" ]]; then
    cargo build --release
    BIN=target/release/manidext
fi
if [ ! -d "$N/node_modules/gltf-validator" ] || [ ! -d "$N/node_modules/three" ] || [ ! -d "$N/node_modules/playwright-core" ]; then
    mkdir -p "$N" && (cd "$N" && { [ -f package.json ] || npm init -y >/dev/null; } && npm install --no-audit --no-fund gltf-validator three playwright-core)
fi
[ -x /usr/bin/chromium ] || apt-get install -y chromium
rm -rf "$W" && mkdir -p "$W"
"$BIN" export --generated "$GEN" --format gltf --out "$W/glb"
cp scripts/gltf/validate.mjs scripts/gltf/shoot.mjs scripts/gltf/view.html "$N/"
node "$N/validate.mjs" "$W"/glb/*.glb
# the longest sequence, half way through
glb=$(ls -S "$W"/glb/*.glb | head -1)
rm -f "$N/scene.glb" && cp "$glb" "$N/scene.glb"
frames=$(python3 -c "import json,struct,sys; b=open(sys.argv[1],'rb').read(); n=struct.unpack('<I',b[12:16])[0]; j=json.loads(b[20:20+n]); print(j['extras']['fps'], j['accessors'][0]['count'])" "$glb")
t=$(python3 -c "import sys; fps, n = map(float, sys.argv[1:]); print((n - 1) / 2 / fps)" $frames)
(cd "$N" && python3 -m http.server 8765 --bind 127.0.0.1 >/dev/null 2>&1) &
server=$!
trap 'kill $server 2>/dev/null || true' EXIT
sleep 1
node "$N/shoot.mjs" "http://127.0.0.1:8765/view.html?file=scene.glb&t=$t" "$W/three.png"
echo "three.js drew $(basename "$glb") at t = $t s: $W/three.png"
