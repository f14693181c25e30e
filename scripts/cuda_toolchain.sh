#!/usr/bin/env bash
# The offline build of `--features cuda`, set up idempotently (docs/gpu.md says why it
# takes this shape):
#
#   scripts/cuda_toolchain.sh            # the build root: Debian sid with LLVM 23 (once, ~1.6 GB)
#   scripts/cuda_toolchain.sh --build    # + builds target/gpu/manidext-gpu, and what gpu_check carries
#   scripts/cuda_toolchain.sh --check    # says what is set up, changes nothing
#
# Why a Debian sid root: cubecl-cuda 0.11.3 always links cubecl-llvm, which calls LLVM's C
# API through llvm-sys 231 (LLVM 23) and pliron-llvm. Its build dependency
# tracel-llvm-bundler downloads a prebuilt LLVM 23 from GitHub unless
# <data dir>/tracel/tracel-llvm-23.1.0-4/.tracel-llvm-installed exists, and then runs that
# prefix's bin/llvm-config. This machine's Debian 12 packages stop at LLVM 19, whose C API
# lacks functions pliron-llvm calls (the sync-scope atomics, LLVMIsAtomic,
# LLVMGetSwitchCaseValue, LLVMParseIRInContext2, ...). Debian sid has llvm-23-dev, built
# against sid's glibc and libstdc++, which a Debian 12 link cannot take. So the link runs in
# a sid root (debootstrap from deb.debian.org), with this repository, ~/.cargo and ~/.rustup
# bind-mounted at their own paths (the same rustc), the bundler's prefix holding only a
# wrapper llvm-config and the sentinel. The binary needs sid's glibc: --build also packs the
# libraries it loads (target/gpu/cuda-runtime/; the binary runs through that loader), so that it runs
# on any x86-64 Linux with an NVIDIA driver. One binary for both GPU backends (features
# cuda and vulkan; GPU_FEATURES overrides), which leaves out `sql`/`stats` (DataFusion),
# which a GPU run does not need, and builds in a target dir of its own (target/cuda-target).
#
# Needs root (debootstrap, chroot, unshare, bind mounts) and the registries (deb.debian.org,
# crates.io). CUDARC_CUDA_VERSION (default 13000, the GPU machines' CUDA 13.0 driver) picks
# the driver API cudarc binds, in place of the `nvcc --version` it would run.
set -euo pipefail
cd "$(dirname "$0")/.."
repo="$(pwd)"
root="${CUDA_ROOT:-$repo/target/cuda-root}"
llvm=23
bundle="$(sed -n '/^name = "tracel-llvm-bundler"/{n;s/^version = "\(.*\)"/\1/p}' Cargo.lock)"
[[ -n "$bundle" ]] || { echo "Cargo.lock names no tracel-llvm-bundler" >&2; exit 1; }
prefix="/root/.local/share/tracel/tracel-llvm-$bundle"
packages=(llvm-$llvm-dev libpolly-$llvm-dev libzstd-dev zlib1g-dev libxml2-dev gcc g++ libc6-dev)
mode="${1:-setup}"

say() { echo "cuda_toolchain: $*" >&2; }

if [[ "$mode" == --check ]]; then
  ok=0
  for f in "$root/usr/lib/llvm-$llvm/bin/llvm-config" "$root$prefix/bin/llvm-config" "$root$prefix/.tracel-llvm-installed"; do
    if [[ -e "$f" ]]; then say "present: $f"; else say "missing: $f"; ok=1; fi
  done
  if [[ -x target/gpu/manidext-gpu ]]; then say "built: target/gpu/manidext-gpu ($(du -h target/gpu/manidext-gpu | cut -f1))"; fi
  exit $ok
fi
[[ "$mode" == setup || "$mode" == --build ]] || { echo "usage: $0 [--build | --check]" >&2; exit 2; }
[[ "$(id -u)" == 0 ]] || { say "needs root (debootstrap, chroot, mount)"; exit 1; }

# 1. the sid root with LLVM 23
if [[ ! -f "$root/.manidext-root" ]]; then
  command -v debootstrap >/dev/null || apt-get install -y --no-install-recommends debootstrap
  say "debootstrap sid into $root (about 1.6 GB)"
  mkdir -p "$root"
  debootstrap --variant=minbase --include="$(IFS=,; echo "${packages[*]}")" sid "$root" http://deb.debian.org/debian
  touch "$root/.manidext-root"
fi
missing=()
for p in "${packages[@]}"; do chroot "$root" dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p"); done
if ((${#missing[@]})); then
  cp /etc/resolv.conf "$root/etc/resolv.conf"
  chroot "$root" apt-get update
  chroot "$root" apt-get install -y --no-install-recommends "${missing[@]}"
fi

# 2. the bundler's prefix: a wrapper llvm-config and the sentinel, nothing else. Debian's
# llvm-config prints some system libraries as full paths (/usr/lib/.../libz3.so), which
# the bundler would pass on as `-llibz3`: the wrapper prints `-lz3`.
# Both are written only when they differ or are missing: the bundler's build script watches
# the prefix, and a new mtime would rebuild cubecl and burn.
mkdir -p "$root$prefix/bin"
wrapper="$(cat <<EOF
#!/bin/sh
/usr/lib/llvm-$llvm/bin/llvm-config "\$@" | sed -E 's#(^| )/[^ ]*/lib([A-Za-z0-9_+-]+)\\.so(\\.[0-9.]+)?#\\1-l\\2#g'
EOF
)"
if [[ "$(cat "$root$prefix/bin/llvm-config" 2>/dev/null)" != "$wrapper" ]]; then
  printf '%s\n' "$wrapper" > "$root$prefix/bin/llvm-config"
  chmod +x "$root$prefix/bin/llvm-config"
fi
[[ -e "$root$prefix/.tracel-llvm-installed" ]] || touch "$root$prefix/.tracel-llvm-installed"
say "LLVM $(chroot "$root" "$prefix/bin/llvm-config" --version) in $root; bundler prefix $prefix (inside it)"
[[ "$mode" == --build ]] || exit 0

# 3. the build, inside the root. The bind mounts live in a mount namespace of their own
# (unshare), so they end with the build however it ends: nothing outside the build ever
# sees the repository or ~/.cargo mounted under target/, where a `cargo clean` or
# `rm -rf target` would reach through them.
ca=/etc/ssl/certs/ca-certificates.crt
cp /etc/resolv.conf "$root/etc/resolv.conf"
cainfo=()
# the host's certificate authorities (a registry proxy may sign with its own)
if [[ -f "$ca" ]] && mkdir -p "$root/etc/ssl/certs" && cp "$ca" "$root$ca"; then
  cainfo=(CARGO_HTTP_CAINFO="$ca" SSL_CERT_FILE="$ca")
fi
started=$SECONDS
unshare --mount --propagation private /bin/bash -euo pipefail -c '
  root=$1 repo=$2 home=$3; shift 3
  for m in "$repo:$repo" "$home/.cargo:/root/.cargo" "$home/.rustup:/root/.rustup" /proc:/proc /dev:/dev; do
    mkdir -p "$root${m#*:}" && mount --bind "${m%%:*}" "$root${m#*:}"
  done
  chroot "$root" /usr/bin/env -i HOME=/root PATH=/root/.cargo/bin:/usr/bin:/bin "$@"
' _ "$root" "$repo" "$HOME" \
  CUDARC_CUDA_VERSION="${CUDARC_CUDA_VERSION:-13000}" "${cainfo[@]}" \
  /root/.cargo/bin/cargo build --release --manifest-path "$repo/Cargo.toml" \
  --target-dir "$repo/target/cuda-target" --no-default-features --features "${GPU_FEATURES:-cuda,vulkan}"
say "built in $((SECONDS - started)) s"
mkdir -p target/gpu/carry
cp target/cuda-target/release/manidext target/gpu/manidext-gpu
strip target/gpu/manidext-gpu
# ldd runs in the root (its loader), on a copy there: the bind mounts ended with the build
cp target/gpu/manidext-gpu "$root/tmp/manidext-gpu"
# the libraries it loads, from the root, and their loader: run it as
#   cuda-runtime/ld-linux-x86-64.so.2 --library-path "cuda-runtime:$LD_LIBRARY_PATH" manidext-gpu ...
rm -rf target/gpu/cuda-runtime && mkdir -p target/gpu/cuda-runtime
chroot "$root" ldd /tmp/manidext-gpu | awk '$2 == "=>" && $3 ~ /^\// {print $3} $1 ~ /^\/lib64\// {print $1}' |
  while read -r lib; do cp -L "$root$lib" target/gpu/cuda-runtime/; done
rm -f "$root/tmp/manidext-gpu"
# and the libraries the driver's libcuda asks for (older drivers link them apart from libc),
# so that none of them comes from the machine's own, older glibc
for lib in libpthread.so.0 libdl.so.2 librt.so.1; do
  cp -L "$root/usr/lib/x86_64-linux-gnu/$lib" target/gpu/cuda-runtime/
done
# what scripts/gpu_check.sh carries to a GPU machine
xz -6 -T2 -c target/gpu/manidext-gpu > target/gpu/carry/manidext-gpu.xz
tar -C target/gpu -cJf target/gpu/carry/cuda-runtime.tar.xz cuda-runtime
say "target/gpu/manidext-gpu: $(du -h target/gpu/manidext-gpu | cut -f1) stripped, $(du -h target/gpu/carry/manidext-gpu.xz | cut -f1) as xz; its runtime $(du -h target/gpu/carry/cuda-runtime.tar.xz | cut -f1): $(ls target/gpu/cuda-runtime | tr '\n' ' ')"
