#!/usr/bin/env bash
# The one test command: installs the test checkers if needed, then runs every test (unit tests and
# integration tests that drive the real binary on the tiny profile) in release mode.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
bash "$root/scripts/setup-test-env.sh"
export PUSHBOX_TEST_PYTHON="${PUSHBOX_VENV:-$HOME/.cache/pushbox/venv}/bin/python"
export PUSHBOX_TORCH_PYTHON="${PUSHBOX_TORCH_VENV:-$HOME/.cache/pushbox/torch-venv}/bin/python"
cd "$root"
# Which kernel copies the tests can run here (the AVX-512 ones need avx512f).
echo "CPU vector features: $(grep -m1 -o -w -E 'avx512f|avx2|fma' /proc/cpuinfo 2>/dev/null | sort -u | tr '\n' ' ')"
cargo test --release --locked "$@"
