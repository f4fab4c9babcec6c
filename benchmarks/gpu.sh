#!/usr/bin/env bash
# The GPU rows of the README, in four device calls of under 10 minutes each (from the repository root):
#
#   bash benchmarks/gpu.sh planner   # single plans; single plans with 128, 256 and 512 samples a round
#   bash benchmarks/gpu.sh batches   # batches of 1024 and 256
#   bash benchmarks/gpu.sh profile   # a batch of 16, a 1024-slot round's profile
#   bash benchmarks/gpu.sh kernels   # fits, kNN, observe, check_points, servo at the one-H100 sizes; cold start
#
# Each batch size compiles its own programs (about 100 s on an H200 at fe82b8e), hence the limits below.
#
# VMRRT_COMMIT names the commit that runs (the device's copy has no git); result files are copied to $OUT
# after every step, so a call cut off at its time limit keeps what finished.
set -u
part=${1:?"planner, batches, profile or kernels"}
commit=${VMRRT_COMMIT:?"set VMRRT_COMMIT to the commit that runs"}
c=${commit:0:7}
gpu=$(python -c "import sys; sys.path.insert(0, 'benchmarks'); import results_io; print(results_io.device_tag())")
out=${OUT:-benchmarks/results}
mkdir -p "$out"
step() {  # step SECONDS SCRIPT ARGS...: one benchmark under a time limit, its files copied out after
  local limit=$1; shift
  echo "== $(date +%T) $*"
  timeout "$limit" python "$@"
  echo "== rc $?"
  [ "$out" = benchmarks/results ] || cp benchmarks/results/*"${gpu}"_*"$c"*.json "$out"/ 2>/dev/null
  return 0
}
case $part in
  planner)
    step 200 benchmarks/bench_planner.py --seeds 30 --outliers 0 0.2 --tag "${gpu}_device_$c"
    # a single GPU plan is bound by its rounds' launch latency, not arithmetic: fewer, larger rounds
    for b in 128 256 512; do
      step 110 benchmarks/bench_planner.py --seeds 30 --outliers 0.2 --set batch=$b fit_slots=$((b / 2)) \
        connect_slots=$((b / 4)) connect_fit_slots=$((b / 8)) explore_per_round=$((b / 8)) --tag "${gpu}_device_b${b}_$c"
    done
    ;;
  batches)
    step 300 benchmarks/bench_planner.py --batch 1024 --problems 1024 --seeds 1024 --outliers 0.2 --cold-rounds 2 \
      --tag "${gpu}_batch1024_$c"
    step 220 benchmarks/bench_planner.py --batch 256 --problems 256 --seeds 512 --outliers 0.2 --cold-rounds 2 \
      --tag "${gpu}_batch256_$c"
    ;;
  profile)
    step 160 benchmarks/bench_planner.py --batch 16 --problems 16 --seeds 64 --outliers 0.2 --cold-rounds 2 \
      --tag "${gpu}_batch16_$c"
    step 180 benchmarks/profile_round.py --slots 1024 --rounds 5 --out "$out/profile_round_${gpu}_slots1024_$c.json"
    ;;
  kernels)
    step 400 benchmarks/run.py --large --only fits knn observe validity servo --out "$out" --tag "_$c"
    step 180 benchmarks/run.py --only cold_start --out "$out" --tag "_$c"
    ;;
  *) echo "unknown part $part (planner, batches, profile or kernels)" >&2; exit 2 ;;
esac
