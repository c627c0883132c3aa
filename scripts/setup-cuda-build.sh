#!/usr/bin/env bash
# Builds pushbox with burn's CUDA backend (`--features cuda`) from the package registries alone,
# idempotently, into target/cuda/release/pushbox (apart from the CPU build in target/release).
#
# burn 0.22's cuda backend depends on cubecl-llvm, which links LLVM through tracel-llvm-bundler;
# that crate's build script downloads an LLVM 23 bundle from outside the registries unless its
# install directory holds the marker `.tracel-llvm-installed`. Debian's LLVM 22 serves instead:
# the directory gets an `llvm-config` that runs Debian's and rewrites the absolute libz3.so path it
# prints into `-lz3` (the bundler would otherwise link a library named "libz3"). The CUDA driver
# and NVRTC are loaded at run time, so no CUDA toolkit is needed: CUDARC_CUDA_VERSION fixes the
# driver API version the build targets.
#
# usage: bash scripts/setup-cuda-build.sh        (then: target/cuda/release/pushbox bench net --device cuda ...)
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
llvm_version=22
packages=("llvm-${llvm_version}-dev" "libpolly-${llvm_version}-dev" libzstd-dev libz3-dev)
missing=()
for p in "${packages[@]}"; do
  dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "installing ${missing[*]}" >&2
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >&2
  else
    echo "the cuda build needs: sudo apt-get install -y ${missing[*]}" >&2
    exit 1
  fi
fi

# The bundler's install directory (dirs::data_local_dir(): $XDG_DATA_HOME or ~/.local/share).
bundle="${XDG_DATA_HOME:-$HOME/.local/share}/tracel/tracel-llvm-23.1.0-4"
mkdir -p "$bundle/bin"
debian_config="/usr/lib/llvm-${llvm_version}/bin/llvm-config"
cat > "$bundle/bin/llvm-config" <<WRAPPER
#!/bin/sh
# Debian's LLVM ${llvm_version} standing in for the tracel bundle (scripts/setup-cuda-build.sh).
"$debian_config" "\$@" | sed -e 's#[^ ]*/libz3\.so[^ ]*#-lz3#g'
WRAPPER
chmod +x "$bundle/bin/llvm-config"
touch "$bundle/.tracel-llvm-installed"

cd "$root"
started=$SECONDS
CUDARC_CUDA_VERSION="${CUDARC_CUDA_VERSION:-12080}" CARGO_TARGET_DIR="$root/target/cuda" \
  cargo build --release --locked --features cuda
echo "built target/cuda/release/pushbox with --features cuda in $((SECONDS - started)) s" >&2
