#!/usr/bin/env bash
# The GPU check: run on a GPU machine with the cuda-built binary (scripts/setup-cuda-build.sh) and
# the repository (it needs no network). Each step has its own timeout and prints its figure as it
# finishes:
#   1. the device (nvidia-smi);
#   2. `bench net` of the paper network at 224 px: training at batch 8 and 16 and single-state
#      inference, on the GPU and on the CPU;
#   3. the tiny profile trained on the GPU and on the CPU from the same data and seed: how far the
#      weights and the evaluations differ (the CPU is the reference; a GPU has its own float order);
#   4. as much of the paper profile as fits the time left, on the GPU, printing samples/s per
#      epoch and N_ObjB when it gets there.
#
# usage: benchmarks/gpu.sh [BIN] [DEVICE] [LIMIT_S]
#   BIN default target/cuda/release/pushbox; DEVICE cuda (or cuda:N, wgpu); LIMIT_S the whole
#   script's budget in seconds (default 3600). Outputs go to $OUT (default /tmp/pushbox-gpu);
#   STEPS (default 5) and WARMUP (default 2) set the benchmarks' measured and warm-up steps.
set -uo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
bin="${1:-$root/target/cuda/release/pushbox}"
device="${2:-cuda}"
limit="${3:-3600}"
out="${OUT:-/tmp/pushbox-gpu}"
steps="${STEPS:-5}"
warmup="${WARMUP:-2}"
mkdir -p "$out"
end=$((SECONDS + limit))
left() { echo $((end - SECONDS)); }
# step NAME TIMEOUT_S COMMAND...: runs COMMAND with a timeout (never past the budget), logs it,
# and reports its exit status.
step() {
  local name="$1" seconds="$2"; shift 2
  [ "$seconds" -gt "$(left)" ] && seconds="$(left)"
  if [ "$seconds" -le 0 ]; then echo "== $name: skipped, no time left"; return 1; fi
  echo "== $name (timeout ${seconds} s)"
  timeout "$seconds" "$@" > "$out/$name.log" 2>&1
  local rc=$?
  [ $rc -eq 124 ] && echo "   timed out; see $out/$name.log" || { [ $rc -ne 0 ] && echo "   failed ($rc); see $out/$name.log"; }
  return $rc
}
result() { grep -h "RESULT\|samples/s\|ms" "$out/$1.log" | tail -"${2:-1}" | sed 's/^/   /'; }

echo "== device"
(nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>/dev/null || echo "   no nvidia-smi") | sed 's/^/   /'
echo "   binary: $bin ($("$bin" --version 2>/dev/null))"

for d in "$device" cpu; do
  for batch in 8 16; do
    step "bench-train-224-b$batch-$d" 600 "$bin" bench net --mode train --resolution 224 --front 32 --channels 64 \
      --head-kernel 7 --batch $batch --warmup "$warmup" --steps "$steps" --device "$d" && result "bench-train-224-b$batch-$d"
  done
  step "bench-infer-224-$d" 300 "$bin" bench net --mode infer --resolution 224 --front 32 --channels 64 --head-kernel 7 \
    --batch 1 --warmup "$warmup" --steps $((2 * steps)) --device "$d" && result "bench-infer-224-$d"
done

tiny="$out/tiny"
rm -rf "$tiny"
step tiny-data 300 make -C "$root" -f pipelines/Makefile PROFILE=tiny RUN="$tiny" BIN="$bin" SOURCES= "$tiny/experiences.parquet"
for d in "$device" cpu; do
  step "tiny-train-$d" 600 "$bin" train --config "$root/pipelines/tiny.toml" --data "$tiny/experiences.parquet" \
    --out "$tiny/models/$d" --device "$d" --force &&
  step "tiny-eval-$d" 300 "$bin" evaluate --config "$root/pipelines/tiny.toml" --model "$tiny/models/$d" \
    --out "$tiny/eval/$d" --device "$d" --force
done
if [ -f "$tiny/models/cpu/weights.safetensors" ] && [ -f "$tiny/models/$device/weights.safetensors" ]; then
  python3 - "$tiny/models/cpu/weights.safetensors" "$tiny/models/$device/weights.safetensors" <<'PY'
import json, struct, sys
def tensors(path):
    data = open(path, "rb").read()
    n = struct.unpack("<Q", data[:8])[0]
    header = json.loads(data[8:8 + n]); body = data[8 + n:]
    out = {}
    for name, info in header.items():
        if name == "__metadata__" or info["dtype"] != "F32":
            continue
        a, b = info["data_offsets"]
        out[name] = struct.unpack(f"<{(b - a) // 4}f", body[a:b])
    return out
cpu, gpu = tensors(sys.argv[1]), tensors(sys.argv[2])
worst = max(max(abs(x - y) / max(abs(x), 1e-3) for x, y in zip(cpu[k], gpu[k])) for k in cpu)
same = sum(cpu[k] == gpu[k] for k in cpu)
print(f"   tiny weights: {same} of {len(cpu)} tensors identical, largest relative difference {worst:.3e}")
PY
  for d in cpu "$device"; do
    [ -f "$tiny/eval/$d/summary.json" ] && python3 -c "import json,sys; m=json.load(open(sys.argv[1]))['metrics']['n_obj_b']; print(f'   tiny N_ObjB on $d: {m[\"mean\"]:.2f} {m[\"ci95\"]}')" "$tiny/eval/$d/summary.json"
  done
fi

paper="$out/paper"
step paper-profile "$(left)" make -C "$root" -f pipelines/Makefile PROFILE=paper RUN="$paper" BIN="$bin" SOURCES= DEVICE="$device" \
  "$paper/eval/mhead-visenc/summary.json"
grep -h "epoch .*samples/s" "$out/paper-profile.log" | tail -3 | sed 's/^/   /'
if [ -f "$paper/eval/mhead-visenc/summary.json" ]; then
  python3 -c "import json,sys; m=json.load(open(sys.argv[1]))['metrics']['n_obj_b']; print(f'   paper profile N_ObjB: {m[\"mean\"]:.2f} {m[\"ci95\"]}')" "$paper/eval/mhead-visenc/summary.json"
fi
echo "== done in $SECONDS s; logs in $out"
