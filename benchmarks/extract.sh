#!/usr/bin/env bash
# Extract throughput: pushbox (all cores and one core) against benchmarks/extract_py.py (mcap +
# pyarrow) and against merely reading the logs (cat > /dev/null), on the same logs in one run.
# Usage: benchmarks/extract.sh [EPISODES_PER_RESOLUTION] [RESOLUTIONS...]   (default 40 episodes, 64 224)
# Each time is the median of REPS runs (default 5).
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
episodes="${1:-40}"; shift || true
resolutions=("${@:-64 224}"); resolutions=(${resolutions[@]})
python="${PUSHBOX_TEST_PYTHON:-${PUSHBOX_VENV:-$HOME/.cache/pushbox/venv}/bin/python}"
bin="${PUSHBOX_BIN:-$root/target/release/pushbox}"
work="${BENCH_DIR:-/tmp/pushbox-bench-extract}"
reps="${REPS:-5}"
mkdir -p "$work"
median() { sort -g | awk '{a[NR]=$1} END {print (NR%2) ? a[(NR+1)/2] : (a[NR/2]+a[NR/2+1])/2}'; }
timed() { local s e; s=$(date +%s.%N); "$@" >/dev/null 2>&1; e=$(date +%s.%N); echo "$e - $s" | bc -l; }
printf "%-5s %7s %9s %12s %12s %12s %12s %10s %10s\n" res pushes "HM MB" "cat s" "pushbox s" "1-core s" "python s" "vs python" "vs cat"
for res in "${resolutions[@]}"; do
  dir="$work/r$res"
  if [ ! -f "$dir/episodes/simulate.json" ]; then
    rm -rf "$dir"; mkdir -p "$dir"
    sed "s/^heightmap_resolution = .*/heightmap_resolution = $res/" "$root/pipelines/quick.toml" > "$dir/config.toml"
    "$bin" simulate --config "$dir/config.toml" --out "$dir/episodes" --episodes "$episodes" --seed 3 >/dev/null 2>&1
  fi
  pushes=$("$python" -c "import json;print(json.load(open('$dir/episodes/simulate.json'))['pushes'])")
  hm_mb=$(echo "$pushes * $res * $res * 8 / 1000000" | bc -l)
  cat_s=$(for i in $(seq "$reps"); do timed sh -c "cat $dir/episodes/*.mcap > /dev/null"; done | median)
  px_s=$(for i in $(seq "$reps"); do timed "$bin" extract --episodes "$dir/episodes" --out "$dir/run" --force; done | median)
  p1_s=$(for i in $(seq "$reps"); do timed "$bin" extract --episodes "$dir/episodes" --out "$dir/run1" --force --jobs 1; done | median)
  py_s=$(for i in $(seq "$reps"); do timed "$python" "$root/benchmarks/extract_py.py" "$dir/episodes" "$dir/py.parquet"; done | median)
  printf "%-5s %7d %9.1f %12.3f %12.3f %12.3f %12.3f %9.1fx %9.1fx\n" "$res" "$pushes" "$hm_mb" "$cat_s" "$px_s" "$p1_s" "$py_s" \
    "$(echo "$py_s / $px_s" | bc -l)" "$(echo "$px_s / $cat_s" | bc -l)"
done
echo "throughput = pushes / pushbox s; MB/s = HM MB / pushbox s (heightmap and next_heightmap, float32)"
