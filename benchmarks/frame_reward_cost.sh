#!/usr/bin/env bash
# Issue 35's cost check: a 50k-step state-SAC run with the frame reward (the trained encoder,
# 64 px, no shadows, --lite-render) against the same command with the state reward, both
# at once, one torch thread each (one core each on a 2-core machine; nothing else running).
# Their result.json files hold wall_s (benchmarks/results/frame_reward_cost.json).
#   usage: bash benchmarks/frame_reward_cost.sh [OUT_DIR]     (default runs/cost)
set -euo pipefail
cd "$(dirname "$0")/.."
out="${1:-runs/cost}"
mkdir -p "$out"
COMMON=(--task door-close-v3 --reward orca --misaligned fast:2 --fast --steps 50000
        --agent-opt update_every=2 --threads 1 --eval-every 10000 --seed 0 --no-progress)
orca-torch train "${COMMON[@]}" --out "$out/state" > "$out-state.log" 2>&1 &
orca-torch train "${COMMON[@]}" --reward-input pixels --reward-size 64 --no-shadows \
    --lite-render --encoder docs/protocol-video/inputs/encoders/door-close-v3.pt \
    --out "$out/pixels" > "$out-pixels.log" 2>&1 &
wait
grep -h '"wall_s"' "$out/state/result.json" "$out/pixels/result.json"
