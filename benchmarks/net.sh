#!/usr/bin/env bash
# Network speed: training steps and single-state inference of the reference MHead network with
# pushbox's fast kernels, with burn's own ops, and (when TORCH_PYTHON is set) with
# benchmarks/torch_hourglass.py, all in one run with the same threads, for the quick
# network (F 16, C 32, 3x3 heads) and the paper network (F 32, C 64, 7x7 heads).
# Usage: benchmarks/net.sh [TRAIN_RESOLUTION] [INFER_RESOLUTIONS...]   (default 64; 64 224)
# THREADS (default 2), STEPS (default 5). Prints the RESULT lines of each run.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
train_res="${1:-64}"; shift || true
infer_res=("${@:-64 224}"); infer_res=(${infer_res[@]})
threads="${THREADS:-2}"
steps="${STEPS:-5}"
bin="$root/target/release/pushbox"
torch_script="$root/benchmarks/torch_hourglass.py"
torch() {
  [ -n "${TORCH_PYTHON:-}" ] || return 0
  OMP_NUM_THREADS="$threads" "$TORCH_PYTHON" -c "import torch; torch.set_num_threads($threads); import runpy, sys; sys.argv=['torch_hourglass.py'] + sys.argv[1:]; runpy.run_path('$torch_script', run_name='__main__')" "$@" | grep RESULT
}
for net in "16 32 3" "32 64 7"; do
  read -r f c k <<<"$net"
  for kernels in fast burn; do
    "$bin" bench net --mode train --resolution "$train_res" --front "$f" --channels "$c" --head-kernel "$k" \
      --batch 16 --warmup 1 --steps "$steps" --jobs "$threads" --kernels "$kernels" | grep RESULT
  done
  torch train "$train_res" "$f" "$c" "$c" 16 1 "$steps" "$k"
  for res in "${infer_res[@]}"; do
    for kernels in fast burn; do
      "$bin" bench net --mode infer --resolution "$res" --front "$f" --channels "$c" --head-kernel "$k" \
        --batch 1 --warmup 2 --steps $((steps * 2)) --jobs "$threads" --kernels "$kernels" | grep RESULT
    done
    torch infer "$res" "$f" "$c" "$c" 1 2 $((steps * 2)) "$k"
  done
done
