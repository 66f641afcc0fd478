#!/usr/bin/env bash
# Issue 38, the Humanoid pose tasks: two stages, each seed by seed so that a session that
# stops leaves every column with the same seeds. Run from a worktree at the sweep's commit,
# after the video sweep (they share the 2 cores); rerunning skips finished runs and resumes
# the others from their last checkpoint.
#
# Decided before any run (README "Humanoid pose tasks"):
#  stage 1, the episode rule: tuned ORCA (the progress scale), state reward, demo misaligned
#    fast:2, on humanoid-arms-up-down and humanoid-bow, seeds 0-1, 50k steps, once with
#    --episode-end fall (Humanoid-v5's rule) and once with --episode-end horizon. The rule
#    with the higher mean final success over those 4 runs (ties: mean final normalised
#    return) becomes the tasks' default (PoseTask.ends_on_fall). Those two tasks are then
#    tuning tasks of stage 2 (roles.json says so).
#  stage 2, the comparison: tuned ORCA, TemporalOT and the paper's ORCA (first_episode), with
#    the rule stage 1 chose (RULE), on humanoid-reach-left-right and humanoid-twist (both
#    held out: nothing was chosen on them), seeds 0-2, 100k steps; 18 runs, about 25 min
#    each at 2 runs at once (benchmarks/results/humanoid_cost_*.json), so about 4 h.
#   usage: bash benchmarks/humanoid_sweep.sh rule RUNS_DIR [SEEDS...]     (default 0 1)
#          bash benchmarks/humanoid_sweep.sh compare RUNS_DIR RULE [SEEDS...] (default 0 1 2)
#          bash benchmarks/humanoid_sweep.sh --export RUNS_DIR DOCS_DIR RULE
set -euo pipefail
cd "$(dirname "$0")/.."
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
COMMON=(--eval-every 10000 --eval-episodes 10 --agent-opt update_every=2 --jobs 2
        --misaligned fast:2)
RULE_TASKS=(humanoid-arms-up-down humanoid-bow)
TASKS=(humanoid-reach-left-right humanoid-twist)
rule_runs() {  # $1 runs dir, $2 fall|horizon, then protocol flags
    python -m orca_torch protocol --out "$1/humanoid-rule-$2" --tasks "${RULE_TASKS[@]}" \
        --rewards orca --steps 50000 --episode-end "$2" "${COMMON[@]}" "${@:3}"; }
compare_a() {  # $1 runs dir, $2 rule
    python -m orca_torch protocol --out "$1/humanoid" --tasks "${TASKS[@]}" \
        --rewards orca temporal_ot --steps 100000 --episode-end "$2" "${COMMON[@]}" "${@:3}"; }
compare_b() {
    python -m orca_torch protocol --out "$1/humanoid-paper" --tasks "${TASKS[@]}" \
        --rewards orca --scale first_episode --steps 100000 --episode-end "$2" \
        "${COMMON[@]}" "${@:3}"; }

case "${1:-}" in
    rule)
        runs="${2:?usage: humanoid_sweep.sh rule RUNS_DIR [SEEDS...]}"; shift 2
        seeds=("${@:-0 1}")
        for s in ${seeds[@]}; do
            for r in fall horizon; do rule_runs "$runs" "$r" --seeds "$s-$s"; done
        done ;;
    compare)
        runs="${2:?usage: humanoid_sweep.sh compare RUNS_DIR RULE [SEEDS...]}"
        rule="${3:?the rule stage 1 chose: fall or horizon}"; shift 3
        seeds=("${@:-0 1 2}")
        for s in ${seeds[@]}; do
            compare_a "$runs" "$rule" --seeds "$s-$s"
            compare_b "$runs" "$rule" --seeds "$s-$s"
        done ;;
    --export)
        runs="$2" docs="$3" rule="$4"
        for r in fall horizon; do
            rule_runs "$runs" "$r" --seeds 2 --export "$docs/rule" \
                --export-label "orca_$r" > /dev/null || true
        done
        compare_a "$runs" "$rule" --seeds 3 --export "$docs" > /dev/null || true
        compare_b "$runs" "$rule" --seeds 3 --export "$docs" \
            --export-label orca_first_episode > /dev/null || true ;;
    *)
        echo "usage: humanoid_sweep.sh rule|compare|--export ..." >&2; exit 2 ;;
esac
