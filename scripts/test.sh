#!/usr/bin/env bash
# The one test command: installs the test checkers if needed, then runs every test (unit tests and
# integration tests that drive the real binary on the tiny profile) in release mode.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
bash "$root/scripts/setup-test-env.sh"
export PUSHBOX_TEST_PYTHON="${PUSHBOX_VENV:-$HOME/.cache/pushbox/venv}/bin/python"
cd "$root"
cargo test --release --locked "$@"
