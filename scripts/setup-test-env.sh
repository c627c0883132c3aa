#!/usr/bin/env bash
# Installs the test-time checkers (Python readers of our MCAP/Parquet files) into a cached venv.
# Idempotent: reinstalls only when tests/checkers/requirements.txt changes. A failed install is an
# error: the tests never skip a missing checker.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
venv="${PUSHBOX_VENV:-$HOME/.cache/pushbox/venv}"
requirements="$root/tests/checkers/requirements.txt"
stamp="$venv/.pushbox-requirements.sha256"
want="$(sha256sum "$requirements" | cut -d' ' -f1)"
if [ -x "$venv/bin/python" ] && [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ]; then
  exit 0
fi
echo "setting up the test checkers in $venv" >&2
python3 -m venv "$venv"
"$venv/bin/pip" install --quiet --disable-pip-version-check -r "$requirements"
# The checkers run offline; keep Rerun from asking about analytics.
"$venv/bin/rerun" analytics disable >/dev/null 2>&1 || true
echo "$want" > "$stamp"
