#!/usr/bin/env bash
# The speed suite on CUDA, under 9 minutes on one GPU (run_gpu.sh --suite runs it after the
# GPU check):
#
#     bash benchmarks/run_gpu_suite.sh [OUT_DIR]  # default OUT_DIR: benchmarks/results
#
# writes, in OUT_DIR:
#   speed_cuda.json          every reward method and the DRAM floor on CUDA, float32 and
#                            float64, the default B/T/N sweep
#   speed_cuda_misc.json     cost_matrix over F, orca_stream_step for B envs, the encoders
#   memory_cuda.json (.md)   torch.cuda.max_memory_allocated per memory case
#   orca_gpu_sweep.json (.md) ORCA: triton vs the torch scan on CUDA vs the native CPU
#                            kernels, forward and forward+backward, B = 1 .. 65536 at 100x100
#   speed_cuda_compile.json  eager vs torch.compile (last, with the time that is left)
#   speed_cuda.md, speed_cuda_*_cuda.png   tables and plots of all of them
# Each part has its own time limit (SIGINT: pytest still writes the cases done) and JSON,
# so a slow part cannot lose the others. The
# loop references are CPU numpy loops and are not re-timed here: a CPU run in
# OUT_DIR/speed_cpu.json is merged into the tables and plots when present.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT="${1:-benchmarks/results}"
mkdir -p "$OUT"
python -c "import sys, torch; sys.exit(0 if torch.cuda.is_available() else 'CUDA is not available')"
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader || true
start=$(date +%s)
export ORCA_BENCH_DEVICES=cuda ORCA_BENCH_REFERENCE=0 ORCA_BENCH_BUDGET="${ORCA_BENCH_BUDGET:-0.25}"
suite() {  # suite SECONDS JSON PYTEST-ARGS...
    local limit=$1 json=$2
    shift 2
    timeout -s INT -k 15 "$limit" python -m pytest benchmarks/test_speed_suite.py -q -p no:cacheprovider \
        --benchmark-json "$json" --benchmark-columns=median,rounds "$@" \
        || echo "part $json: stopped or failed (limit ${limit} s)"
}
ORCA_BENCH_COMPILE=0 suite 150 "$OUT/speed_cuda.json" -k "test_reward or test_floor"
ORCA_BENCH_COMPILE=0 suite 60 "$OUT/speed_cuda_misc.json" \
    -k "test_cost_matrix or test_stream_step or encoder"
timeout 30 python benchmarks/test_memory.py --device cuda --out "$OUT/memory_cuda.json" \
    > /dev/null || echo "memory part stopped or failed (limit 30 s)"
# ORCA's backends against each other over B (triton needs `pip install -e .[triton]`)
ORCA_BENCH_GPU=1 timeout -s INT -k 15 240 python -m pytest benchmarks/test_orca_bench.py -q \
    -p no:cacheprovider -k gpu_batch_sweep --benchmark-json "$OUT/orca_gpu_sweep.json" \
    --benchmark-columns=median,rounds || echo "ORCA GPU sweep: stopped or failed (limit 240 s)"
[ -s "$OUT/orca_gpu_sweep.json" ] && python benchmarks/report.py "$OUT/orca_gpu_sweep.json" \
    > "$OUT/orca_gpu_sweep.md"
# torch.compile takes 10-60 s per method and shape: last, with what time is left
left=$(( 525 - ($(date +%s) - start) ))
if [ "$left" -gt 30 ]; then
    ORCA_BENCH_COMPILE=1 suite "$left" "$OUT/speed_cuda_compile.json" -k test_compile
fi
inputs=()
for f in speed_cuda speed_cuda_misc speed_cuda_compile speed_cpu; do
    [ -s "$OUT/$f.json" ] && inputs+=("$OUT/$f.json")
done
[ "${#inputs[@]}" -gt 0 ] && python benchmarks/plots.py "${inputs[@]}" --out "$OUT/speed_cuda" > /dev/null
echo "done in $(( $(date +%s) - start )) s; results in $OUT/speed_cuda*.json, $OUT/speed_cuda.md"
