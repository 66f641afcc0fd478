#!/usr/bin/env bash
# The comparison from video (README "From one misaligned video", issue 35), seed by seed so
# that a session that stops leaves every column with the same seeds. Run from a worktree at
# the sweep's commit (its code and its docs/protocol-video/inputs); rerunning it skips the
# finished runs and resumes the others from their last checkpoint.
#   usage: bash benchmarks/video_sweep.sh RUNS_DIR [SEEDS...]        (default seeds 0 1 2 3 4)
#          bash benchmarks/video_sweep.sh --export RUNS_DIR DOCS_DIR  (copy the finished runs)
set -euo pipefail
cd "$(dirname "$0")/.."
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
IN=docs/protocol-video/inputs
TASKS=(door-close-v3 button-press-v3 window-open-v3 door-unlock-v3)
COMMON=(--tasks "${TASKS[@]}" --steps 50000 --eval-every 10000 --eval-episodes 10
        --agent-opt update_every=2 --reward-input pixels --reward-size 64 --no-shadows
        --lite-render --encoder "$IN/encoders/{task}.pt" --demo "$IN/{task}.pt" --jobs 2)
sweep_a() { python -m orca_torch protocol --out "$1/video" \
    --rewards orca temporal_ot temporal_ot:25000,orca "${COMMON[@]}" "${@:2}"; }
sweep_b() { python -m orca_torch protocol --out "$1/video-paper" \
    --rewards orca --scale first_episode "${COMMON[@]}" "${@:2}"; }

if [ "${1:-}" = "--export" ]; then
    runs="$2" docs="$3"
    sweep_a "$runs" --seeds 5 --export "$docs" > /dev/null
    sweep_b "$runs" --seeds 5 --export "$docs" --export-label orca_first_episode > /dev/null
    exit 0
fi
runs="${1:?usage: video_sweep.sh RUNS_DIR [SEEDS...]}"
shift
seeds=("${@:-0 1 2 3 4}")
for s in ${seeds[@]}; do
    sweep_a "$runs" --seeds "$s-$s"
    sweep_b "$runs" --seeds "$s-$s"
done
