#!/usr/bin/env bash
# The speed suite on CUDA, one command, about 3-5 minutes on one GPU:
#
#     bash benchmarks/run_gpu.sh [OUT_DIR]        # default OUT_DIR: benchmarks/results
#
# writes OUT_DIR/speed_cuda.json (every reward method, cost_matrix, the streaming step and
# the encoders on CUDA, float32 and float64, the default sweep), OUT_DIR/memory_cuda.json
# (torch.cuda.max_memory_allocated per case), OUT_DIR/speed_cuda_compile.json (eager vs
# torch.compile, after the rest, under its own time limit) and the tables and plots made
# from them (OUT_DIR/speed_cuda.md, OUT_DIR/speed_cuda_*_cuda.png). The loop references are
# CPU numpy loops: they are not re-timed here; a CPU JSON in OUT_DIR (speed_cpu.json) is
# merged into the tables and plots when present.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT="${1:-benchmarks/results}"
mkdir -p "$OUT"
python -c "import sys, torch; sys.exit(0 if torch.cuda.is_available() else 'CUDA is not available')"
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader || true
start=$(date +%s)

ORCA_BENCH_DEVICES=cuda ORCA_BENCH_REFERENCE=0 ORCA_BENCH_COMPILE=0 \
    timeout 240 python -m pytest benchmarks/test_speed_suite.py -q -p no:cacheprovider \
    --benchmark-json "$OUT/speed_cuda.json" --benchmark-columns=median,rounds

timeout 60 python benchmarks/test_memory.py --device cuda --out "$OUT/memory_cuda.json" \
    || echo "memory run did not finish in 60 s"

# torch.compile takes 10-60 s per method and shape: last, with what time is left
left=$(( 290 - ($(date +%s) - start) ))
if [ "$left" -gt 30 ]; then
    ORCA_BENCH_DEVICES=cuda ORCA_BENCH_REFERENCE=0 ORCA_BENCH_COMPILE=1 \
        timeout "$left" python -m pytest benchmarks/test_speed_suite.py -q -p no:cacheprovider \
        -k test_compile --benchmark-json "$OUT/speed_cuda_compile.json" \
        || echo "compile cases did not finish in ${left} s"
fi

inputs=("$OUT/speed_cuda.json")
[ -f "$OUT/speed_cuda_compile.json" ] && inputs+=("$OUT/speed_cuda_compile.json")
[ -f "$OUT/speed_cpu.json" ] && inputs+=("$OUT/speed_cpu.json")
python benchmarks/plots.py "${inputs[@]}" --out "$OUT/speed_cuda" > /dev/null
echo "done in $(( $(date +%s) - start )) s: $OUT/speed_cuda.json, $OUT/speed_cuda.md"
