#!/usr/bin/env bash
# Sets up everything the tests need beyond cargo, idempotently:
# 1. system packages (Debian): python3 with venv, make, and headless Chromium for the report
#    test; installed with apt-get when missing and running as root, otherwise it stops at once
#    with the exact command to run;
# 2. the test-time checkers (Python readers of our MCAP/Parquet files) in a cached venv,
#    reinstalled only when tests/checkers/requirements.txt changes. A failed install is an error:
#    the tests never skip a missing checker.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"

missing=()
command -v python3 >/dev/null && python3 -c 'import venv, ensurepip' 2>/dev/null || missing+=(python3 python3-venv)
command -v make >/dev/null || missing+=(make)
# The report test renders index.html in a real browser (or the one PUSHBOX_TEST_CHROMIUM names).
if [ -z "${PUSHBOX_TEST_CHROMIUM:-}" ] && ! command -v chromium >/dev/null && ! command -v chromium-browser >/dev/null; then
  missing+=(chromium)
fi
if [ ${#missing[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "installing the system packages the tests need: ${missing[*]}" >&2
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >&2
  else
    echo "the tests need these system packages: ${missing[*]}" >&2
    echo "install them with:  sudo apt-get install -y ${missing[*]}" >&2
    exit 1
  fi
fi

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
