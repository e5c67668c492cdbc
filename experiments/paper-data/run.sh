#!/usr/bin/env bash
# The SFL paper's published per-level results through sfl's own evaluation: plots/paper-data/.
#
#   experiments/paper-data/run.sh SRC
#
# SRC is a local copy of the paper's repository (amacrutherford/sampling-for-learnability on GitHub), at
# least its folders sfl/data/eval/results/ and xland/eval/data/results/. This script calls only the `sfl` CLI:
# `sfl import-results` reads each env's CSVs into imported-results directories (in a temporary folder), then
# `sfl cvar --ci 95 --compare sfl` and `sfl dominate --ci 95` write the --json data under
# plots/paper-data/data/ and the figures as PNG under plots/paper-data/; the README's tables are made from
# the JSON by experiments/paper-data/tables.py, and `sfl report` one page per env, plots/paper-data/ENV-report.html
# (the same statistics, from the same imported results). No CSV is copied into the repository. Measured: 479 s to
# 785 s for all four envs on this project's 2-core machine (shared with other work); reruns give the same files.
set -euo pipefail
if [ $# -ne 1 ] || [ ! -d "$1" ]; then
    echo "usage: $0 SRC (a local copy of the SFL paper's repository)" >&2
    exit 2
fi
SRC=$(cd "$1" && pwd)
ROOT=$(cd "$(dirname "$0")/../.." && pwd)
OUT="$ROOT/plots/paper-data"
WORK=$(mktemp -d)
trap 'rm -rf "$WORK"' EXIT
mkdir -p "$OUT/data"
CI="--ci 95 --bootstrap-samples 2000 --bootstrap-seed 0"

# name, env in sfl, results folder, the paper figure's methods (SFL first), the ablations of the appendix and
# the one they are compared with
run_env() {
    local name=$1 env=$2 folder=$3 main=$4 ablation=$5 reference=${6:-sfl}
    echo "== $name" >&2
    sfl import-results "$SRC/$folder" --env "$env" --out "$WORK/$name" --json > "$WORK/$name-import.json"
    (
        cd "$WORK/$name"
        # shellcheck disable=SC2086
        sfl cvar $main --compare sfl $CI --json --plot "$OUT/$name-cvar.png" > "$WORK/$name-cvar.json"
        # shellcheck disable=SC2086
        sfl dominate $main $CI --json --plot "$OUT/$name-dominate.png" > "$WORK/$name-dominate.json"
        if [ -n "$ablation" ]; then
            # shellcheck disable=SC2086
            sfl cvar sfl $ablation --compare "$reference" $CI --json --plot "$OUT/$name-ablation-cvar.png" \
                > "$WORK/$name-ablation-cvar.json"
        fi
        # shellcheck disable=SC2086
        sfl report $main --baseline sfl $CI -o "$OUT/$name-report.html" --json > "$WORK/$name-report.json"
    )
    mv "$WORK/$name"-*cvar.json "$WORK/$name-dominate.json" "$OUT/data/"  # whole files only
}

run_env jaxnav-single jaxnav sfl/data/eval/results/jaxnav-single \
    "sfl dr plr-maxmc plr-pvl plr-l1vl accel-maxmc robust-plr-maxmc robust-accel-maxmc perfect-regret" \
    "sfl-peak-0.2 sfl-peak-0.4 sfl-peak-0.5 sfl-peak-0.6 sfl-peak-0.7 sfl-peak-0.8 sfl-peak-0.9 sfl-peak-0.99" \
    sfl-peak-0.6
run_env jaxnav-multi jaxnav-multi sfl/data/eval/results/jaxnav-multi \
    "sfl dr plr-maxmc plr-pvl accel-maxmc" ""
run_env minigrid minigrid sfl/data/eval/results/minigrid \
    "sfl dr plr-maxmc plr-pvl plr-l1vl accel-maxmc robust-plr-maxmc robust-accel-maxmc" "sfl-v1"
run_env xland xland xland/eval/data/results \
    "sfl dr plr" "sfl-uniform sfl-linear-0 sfl-linear-1"

python "$ROOT/experiments/paper-data/tables.py" --write
echo "wrote $OUT" >&2
