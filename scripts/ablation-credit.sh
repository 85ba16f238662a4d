#!/usr/bin/env bash
# The credit-assignment study of issue #16 (paper §V-C): five training variants × three
# seeds at one equal budget, then `murmur eval --suite ablation --runs ...` (learning
# curves, the final policies through the paper grid, the statement against the paper).
#
#   scripts/ablation-credit.sh [EPISODES] [RUNS_DIR] [RESULTS_DIR]
#
# EPISODES     episodes per run (default 4000 = 2 M world-steps of 500 steps; the budget)
# RUNS_DIR     where the 15 run directories go (default runs/ablation-credit)
# RESULTS_DIR  the evaluation's output (default docs/results/ablation-credit)
#
# Environment: SEEDS (default "1 2 3"), VARIANTS (default all five), MURMUR (the binary,
# default target/release/murmur), NICE (niceness of the runs, default 0), EVAL_SEEDS
# (evaluation seeds per paper-grid cell, default 10), EVAL (0: train only; to train seed by
# seed with SEEDS=1, SEEDS=2, ... and evaluate once at the end), RECIPES (the directory of
# VARIANT.toml recipes, default policies/recipes/ablation-credit; the action-attention
# ablation of issue #12 is RECIPES=policies/recipes/ablation-aa VARIANTS="ppo-aa ppo").
#
# Stop it at any time (Ctrl-C, kill, a reboot) and run the same command again: every run
# resumes bit for bit from its newest checkpoint (written every 10 batches), a finished run
# is skipped, and the evaluation runs once all 15 are done.
set -euo pipefail

EPISODES=${1:-4000}
RUNS=${2:-runs/ablation-credit}
RESULTS=${3:-docs/results/ablation-credit}
SEEDS=${SEEDS:-"1 2 3"}
VARIANTS=${VARIANTS:-"ppo-local ppo-global mappo ippo qmix"}
MURMUR=${MURMUR:-target/release/murmur}
NICE=${NICE:-0}
EVAL_SEEDS=${EVAL_SEEDS:-10}
EVAL=${EVAL:-1}
RECIPES=${RECIPES:-policies/recipes/ablation-credit}

cd "$(dirname "$0")/.."
if [ ! -x "$MURMUR" ]; then
    echo "ablation-credit: $MURMUR is missing; build it with: cargo build --release" >&2
    exit 1
fi

# The newest complete checkpoint of a run directory (none: empty).
newest() {
    local d
    for d in $(ls -d "$1"/checkpoints/batch-[0-9]* 2>/dev/null | grep -v '\.tmp$' | sort -r); do
        if [ -f "$d/state.json" ]; then
            echo "$d"
            return
        fi
    done
}

# Episodes a checkpoint has trained.
trained() {
    sed -n 's/.*"episodes": *\([0-9]*\).*/\1/p' "$1/state.json"
}

spec=""
for v in $VARIANTS; do
    dirs=""
    for s in $SEEDS; do
        out="$RUNS/$v/seed-$s"
        mkdir -p "$out"
        ckpt=$(newest "$out")
        resume=()
        if [ -n "$ckpt" ]; then
            if [ "$(trained "$ckpt")" -ge "$EPISODES" ] && [ -f "$out/policy.safetensors" ]; then
                echo "ablation-credit: $v seed $s done ($ckpt)"
                dirs="$dirs${dirs:+,}$out"
                continue
            fi
            resume=(--resume "$ckpt")
            echo "ablation-credit: $v seed $s resumes from $ckpt"
        else
            # Nothing to resume: a run killed before its first checkpoint left only partial
            # files, which `murmur train` refuses to overwrite; start it afresh.
            find "$out" -mindepth 1 ! -name train.log -delete
            echo "ablation-credit: $v seed $s starts"
        fi
        start=$(date +%s)
        nice -n "$NICE" "$MURMUR" train --config "$RECIPES/$v.toml" --seed "$s" \
            --episodes "$EPISODES" --out "$out" "${resume[@]}" 2>>"$out/train.log"
        echo "ablation-credit: $v seed $s trained in $(( $(date +%s) - start )) s (this call)"
        dirs="$dirs${dirs:+,}$out"
    done
    spec="$spec${spec:+;}$v=$dirs"
done

if [ "$EVAL" = 0 ]; then
    echo "ablation-credit: trained; EVAL=0, so no evaluation"
    exit 0
fi
echo "ablation-credit: evaluating $spec"
"$MURMUR" eval --suite ablation --seeds "$EVAL_SEEDS" --runs "$spec" --out "$RESULTS"
