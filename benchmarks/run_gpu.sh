#!/usr/bin/env bash
# The GPU check, one command (a few minutes on one GPU):
#
#     bash benchmarks/run_gpu.sh [OUT_DIR]          # default OUT_DIR: benchmarks/results/gpu/<GPU name>
#     bash benchmarks/run_gpu.sh --dry-run [OUT_DIR] # every part at tiny size on the CPU (CI)
#     bash benchmarks/run_gpu.sh --suite [OUT_DIR]   # then the full speed suite (below), ~9 min more
#
# (a) exactness.json  the Triton ORCA kernels against the torch path on random ragged batches:
#                     hard forward and backward bit for bit, smooth against float64 torch
#                     (benchmarks/gpu_check.py exact)
# (b) timing.json     every reward path (each method; ORCA on torch, triton and native CPU)
#                     forward and forward+backward, and its ratio to ORCA's torch path
# (c) train/          a short state-SAC run with --device cuda (result.json, log.csv,
#                     config.json), train.json (its wall time), then that run resumed with
#                     --device cpu (a run resumes on another device)
# (c2) pixels/         the paper's setting, short: pixel DrQ-v2 with the frame reward (ORCA
#                     over ResNet-50 layer-4 features of 224x224 frames, cosine; weights from
#                     $ORCA_RESNET50_WEIGHTS, else random), --no-shadows, --device cuda;
#                     pixels.json: env steps/s, update ms, reward ms per episode, peak GPU MB
# (d) device.txt, summary.json  the device and each part's status and seconds
# The dry run (--dry-run) runs the same parts on the CPU at tiny size: Triton under
# TRITON_INTERPRET=1, a 500-step training and a 125-step resume, into a temporary folder.
# Each part has its own time limit (ORCA_GPU_CHECK_LIMIT seconds: 900 for a dry run, which took
# 82 s quiet and hit 300 s a part on a loaded 2-core machine; 600 on a GPU); a failed part is
# reported and the others still run; the exit status is 1 when any part failed.
set -euo pipefail
cd "$(dirname "$0")/.."
dry=0
suite=0
OUT=""
for arg in "$@"; do
    case "$arg" in
        --dry-run) dry=1 ;;
        --suite) suite=1 ;;
        -h|--help) sed -n '2,25p' "$0"; exit 0 ;;
        -*) echo "run_gpu.sh: unknown option $arg (see --help)" >&2; exit 2 ;;
        *) OUT="$arg" ;;
    esac
done
start=$(date +%s)
if [ "$dry" = 1 ]; then
    export TRITON_INTERPRET=1  # before triton is imported: its CPU interpreter
    device=cpu
    tiny=--tiny
    OUT="${OUT:-$(mktemp -d "${TMPDIR:-/tmp}/orca-gpu-check.XXXXXX")/cpu-dry-run}"
    steps=500 more=625 limit="${ORCA_GPU_CHECK_LIMIT:-900}"  # each part; 82 s in all, quiet
    train_opts=(--agent-opt random_steps=125 --agent-opt hidden=32 --agent-opt batch_size=32
                --eval-every 250 --checkpoint-every 250 --eval-episodes 1 --threads 1)
    pixel_steps=250
    pixel_opts=(--pixel-size 24 --reward-size 24 --agent-opt random_steps=125
                --agent-opt hidden=16 --agent-opt batch_size=8 --agent-opt feature_dim=8
                --agent-opt channels=4 --agent-opt buffer_size=400 --eval-every 250
                --checkpoint-every 250 --eval-episodes 1 --threads 1)
else
    python -c "import sys, torch; sys.exit(0 if torch.cuda.is_available() else \
'CUDA is not available (use --dry-run to check the script on a CPU)')"
    device=cuda
    tiny=""
    name=$(python -c "import re, torch; print(re.sub(r'[^A-Za-z0-9._-]+', '_', \
torch.cuda.get_device_name(0)).strip('_'))")
    OUT="${OUT:-benchmarks/results/gpu/$name}"
    steps=5000 more=5500 limit="${ORCA_GPU_CHECK_LIMIT:-600}"
    train_opts=(--agent-opt random_steps=1000 --eval-every 2500 --checkpoint-every 2500
                --eval-episodes 2)
    pixel_steps=2500
    pixel_opts=(--agent-opt random_steps=1000 --eval-every 2500 --checkpoint-every 2500
                --eval-episodes 2)
fi
mkdir -p "$OUT"
echo "GPU check ($([ "$dry" = 1 ] && echo "dry run, CPU" || echo "$device")) -> $OUT"
{ python -c "import torch; print('torch', torch.__version__, 'cuda', torch.version.cuda)"
  if [ "$device" = cuda ]; then nvidia-smi --query-gpu=name,memory.total,driver_version \
      --format=csv,noheader || true; else echo "cpu: $(nproc) cores (dry run)"; fi
} > "$OUT/device.txt"
failed=0
parts=()
part() {  # part NAME SECONDS COMMAND...: runs it under a limit, records status and seconds
    local name=$1 secs=$2 t0 rc=0
    shift 2
    t0=$(date +%s)
    timeout -k 15 "$secs" "$@" || rc=$?
    [ "$rc" = 0 ] || { echo "part $name FAILED (exit $rc; limit $secs s)"; failed=1; }
    parts+=("\"$name\": {\"exit\": $rc, \"seconds\": $(( $(date +%s) - t0 ))}")
}
part exactness "$limit" python benchmarks/gpu_check.py exact --device "$device" --out "$OUT" $tiny
part timing "$limit" python benchmarks/gpu_check.py time --device "$device" --out "$OUT" $tiny
run=$(mktemp -d "${TMPDIR:-/tmp}/orca-gpu-train.XXXXXX")
train_run() {  # a short state-SAC run on the device, then resumed on the CPU
    local t0
    t0=$(date +%s)
    python -m orca_torch train --task door-close-v3 --reward orca --misaligned fast:2 --fast \
        --steps "$steps" --device "$device" --no-progress --out "$run/run" $TRAIN_OPTS
    local t1
    t1=$(date +%s)
    python -m orca_torch train --resume --out "$run/run" --steps "$more" --device cpu \
        --no-progress
    mkdir -p "$OUT/train"
    cp "$run/run/result.json" "$run/run/log.csv" "$run/run/config.json" "$OUT/train/"
    python - "$OUT/train.json" "$device" "$steps" "$((t1 - t0))" "$more" "$(( $(date +%s) - t1 ))" \
        "$run/run/result.json" <<'EOF'
import json, sys
out, device, steps, secs, more, resume_secs, result = sys.argv[1:]
r = json.load(open(result))
json.dump({"device": device, "steps": int(steps), "seconds": int(secs),
           "resumed_on": "cpu", "resumed_to": int(more), "resume_seconds": int(resume_secs),
           "final": {k: r.get(k) for k in ("step", "success_rate", "norm_return", "q_abs_max")}},
          open(out, "w"), indent=1)
EOF
}
export -f train_run
export device steps more run OUT TRAIN_OPTS="${train_opts[*]}"
part train "$limit" bash -c train_run
pixels_run() {  # the frame reward end to end: DrQ-v2 on pixels, ORCA on ResNet-50 features
    python -m orca_torch train --task door-close-v3 --reward orca --misaligned fast:2 \
        --agent drqv2 --reward-input pixels --encoder "${ORCA_RESNET50_WEIGHTS:-resnet50:random}" \
        --no-shadows --steps "$pixel_steps" --device "$device" --no-progress \
        --out "$run/pixels" $PIXEL_OPTS
    mkdir -p "$OUT/pixels"
    cp "$run/pixels/result.json" "$run/pixels/log.csv" "$run/pixels/config.json" "$OUT/pixels/"
    python - "$OUT/pixels.json" "$device" "$run/pixels" <<'EOF'
import csv, json, sys
out, device, run = sys.argv[1:]
r = json.load(open(f"{run}/result.json"))
last = list(csv.DictReader(open(f"{run}/log.csv")))[-1]
num = lambda k: float(last[k]) if last.get(k) not in (None, "") else None
json.dump({"device": device, "steps": r["step"], "wall_s": r["wall_s"],
           "env_steps_per_s": round(r["step"] / r["wall_s"], 2),
           "update_ms": num("update_ms"), "reward_ms_per_episode": num("reward_ms_per_episode"),
           "device_memory_mb": num("device_memory_mb"),
           "encoder_weights": json.load(open(f"{run}/config.json"))["encoder_weights"],
           "final": {k: r.get(k) for k in ("success_rate", "norm_return")}},
          open(out, "w"), indent=1)
EOF
}
export -f pixels_run
export pixel_steps PIXEL_OPTS="${pixel_opts[*]}"
part pixels "$limit" bash -c pixels_run
rm -rf "$run"
summary="{\"device\": \"$device\", \"dry_run\": $([ "$dry" = 1 ] && echo true || echo false), "
summary+="\"seconds\": $(( $(date +%s) - start )), \"parts\": {$(IFS=,; echo "${parts[*]}")}}"
echo "$summary" > "$OUT/summary.json"
if [ "$suite" = 1 ]; then
    if [ "$dry" = 1 ]; then echo "--suite: not in a dry run"; else
        bash benchmarks/run_gpu_suite.sh "$OUT/suite" || failed=1
    fi
fi
echo "GPU check done in $(( $(date +%s) - start )) s ($([ "$failed" = 0 ] && echo "all parts passed" \
    || echo "a part FAILED")); results in $OUT"
exit "$failed"
