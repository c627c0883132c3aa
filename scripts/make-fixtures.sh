#!/usr/bin/env bash
# Rebuilds fixtures/tiny/ with the release binary: the tiny profile's episode logs, the tables
# extracted from them and a model trained on them, all with paths relative to the fixture folder
# and the recorded revision fixed, as the golden-output test runs them. Run it only for a
# deliberate format change, and commit the new fixtures with the reason.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
bin="${PUSHBOX_BIN:-$root/target/release/pushbox}"
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
cp "$root/pipelines/tiny.toml" "$work/tiny.toml"
cd "$work"
export PUSHBOX_RECORDED_REVISION=golden
"$bin" simulate --config tiny.toml --out episodes
"$bin" extract --episodes episodes --out data
"$bin" train --config tiny.toml --data data/experiences.parquet --out model
rm -rf model/checkpoint
rm -rf "$root/fixtures/tiny"
mkdir -p "$root/fixtures/tiny"
cp -r episodes data model tiny.toml "$root/fixtures/tiny/"
echo "fixtures written to $root/fixtures/tiny" >&2
