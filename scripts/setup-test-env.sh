#!/usr/bin/env bash
# Sets up everything the tests need beyond cargo, idempotently:
# 1. system packages (Debian): python3 with venv, make, and headless Chromium for the report
#    test; installed with apt-get when missing and running as root, otherwise it stops at once
#    with the exact command to run;
# 2. the test-time checkers (Python readers of our MCAP/Parquet files) in a cached venv,
#    reinstalled only when tests/checkers/requirements.txt changes;
# 3. PyTorch, safetensors and onnxruntime for the PyTorch loader's test in a venv of their own
#    (tests/checkers/torch-requirements.txt; torch from PyPI is a multi-GB download, made once per
#    machine and kept until the requirements change).
# A failed install is an error: the tests never skip a missing checker.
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

# setup_venv DIR REQUIREMENTS WHAT: (re)creates DIR from REQUIREMENTS unless its stamp
# says they are installed.
setup_venv() {
  local venv="$1" requirements="$2" what="$3"
  local stamp="$venv/.pushbox-requirements.sha256"
  local want
  want="$(sha256sum "$requirements" | cut -d' ' -f1)"
  if [ -x "$venv/bin/python" ] && [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ]; then
    return 0
  fi
  echo "setting up $what in $venv" >&2
  local started=$SECONDS
  python3 -m venv "$venv"
  "$venv/bin/pip" install --quiet --disable-pip-version-check -r "$requirements"
  echo "$want" > "$stamp"
  echo "$what installed in $((SECONDS - started)) s" >&2
}

venv="${PUSHBOX_VENV:-$HOME/.cache/pushbox/venv}"
setup_venv "$venv" "$root/tests/checkers/requirements.txt" "the test checkers"
# The checkers run offline; keep Rerun from asking about analytics.
"$venv/bin/rerun" analytics disable >/dev/null 2>&1 || true
setup_venv "${PUSHBOX_TORCH_VENV:-$HOME/.cache/pushbox/torch-venv}" "$root/tests/checkers/torch-requirements.txt" \
  "PyTorch for the loader test"
