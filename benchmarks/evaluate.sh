#!/usr/bin/env bash
# Evaluation speed: pushes/s of a model policy (the paper network, F 32, C 64, 7x7 heads, MHead
# VisEnc) and of the toward-box baseline on the same scenarios, split into policy (network
# inference) and simulation time, and the inference latency of one state beside
# benchmarks/torch_hourglass.py infer with identical settings, in one run.
# Usage: benchmarks/evaluate.sh [SCENARIOS] [RESOLUTIONS...]   (default 4 scenarios, 64 224)
# TORCH_PYTHON: a Python with torch installed (optional; a multi-GB download, never a CI step).
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
scenarios="${1:-4}"; shift || true
resolutions=("${@:-64 224}"); resolutions=(${resolutions[@]})
bin="$root/target/release/pushbox"
work="${BENCH_DIR:-/tmp/pushbox-bench-evaluate}"
threads="${THREADS:-1}"
mkdir -p "$work"
for res in "${resolutions[@]}"; do
  dir="$work/r$res"
  if [ ! -f "$dir/model/config.json" ]; then
    rm -rf "$dir"; mkdir -p "$dir"
    sed -e "s/^heightmap_resolution = .*/heightmap_resolution = $res/" \
        -e "s/^front_channels = .*/front_channels = 32/" -e "s/^channels = .*/channels = 64/" \
        -e "s/^head_kernel = .*/head_kernel = 7/" -e "s/^batch_size = .*/batch_size = 2/" \
        -e "s/^# max_batches_per_epoch = .*/max_batches_per_epoch = 1/" "$root/pipelines/quick.toml" > "$dir/config.toml"
    "$bin" simulate --config "$dir/config.toml" --out "$dir/episodes" --episodes 2 --seed 3 >/dev/null 2>&1
    "$bin" extract --episodes "$dir/episodes" --out "$dir" >/dev/null 2>&1
    "$bin" train --config "$dir/config.toml" --data "$dir/experiences.parquet" --out "$dir/model" --epochs 1 >/dev/null 2>&1
  fi
  for policy in model toward-box; do
    if [ "$policy" = model ]; then who=(--model "$dir/model"); else who=(--policy toward-box); fi
    "$bin" evaluate --config "$dir/config.toml" "${who[@]}" --out "$dir/eval-$policy" --scenarios "$scenarios" \
      --record 0 --jobs "$threads" --force >/dev/null 2>&1
    python3 - "$dir/eval-$policy/summary.json" "$res" "$policy" <<'PY'
import json, sys
t = json.load(open(sys.argv[1]))["timing"]
print(f"res {sys.argv[2]:>3} {sys.argv[3]:<10} {t['pushes']:>4} pushes  {t['pushes_per_s']:7.2f} pushes/s  "
      f"policy {t['policy_ms_per_push']:8.2f} ms/push  simulation {t['simulation_ms_per_push']:6.2f} ms/push")
PY
  done
  "$bin" bench net --mode infer --resolution "$res" --front 32 --channels 64 --head-kernel 7 --batch 1 --warmup 2 --steps 10 --jobs "$threads"
  if [ -n "${TORCH_PYTHON:-}" ]; then
    OMP_NUM_THREADS="$threads" "$TORCH_PYTHON" -c "import torch; torch.set_num_threads($threads); import runpy, sys; sys.argv=['torch_hourglass.py','infer','$res','32','64','64','1','2','10','7']; runpy.run_path('$root/benchmarks/torch_hourglass.py', run_name='__main__')" | grep RESULT
  fi
done
