#!/usr/bin/env bash
# The paper's findings at laptop scale, compute-matched by the ledger, with the sfl CLI only (paper §4.2,
# §6 and Appendix G.3; docs/methods.md; plots/README.md).
#
#   experiments/laptop/run.sh            # 55 min on a shared 2-core CPU (2026-12-16): JaxNav, then Minigrid
#   experiments/laptop/run.sh --quick    # 4.6 min: JaxNav DR, PLR and SFL, tiny budgets, to try it out
#
# Every method trains to two budgets, each with 3 seeds in one compiled program: the same --step-budget of
# total_env_steps (training, scoring and evaluation env steps: the ledger) and the same --time-budget of
# wall time without compilation. One run serves both: it trains until the first budget it reaches, a copy
# of it is the checkpoint for that budget's table, and it resumes to the other budget. The runs are the
# sweep spec experiments/laptop/sweep.toml (--quick: sweep-quick.toml), trained by `sfl sweep`; the same
# spec runs on a SLURM cluster with --executor slurm (docs/sweeps.md).
# Options: --quick, --no-minigrid, --out DIR (runs and results; default experiments/laptop/out, or
# experiments/laptop/out-quick), --plots DIR (figures and their data; default plots/, or OUT/plots with
# --quick). Each step is skipped when its output exists, so a killed pipeline continues where it stopped
# (a killed training run is resumed by `sfl sweep`). Progress goes to stderr, results to OUT/results/*.json.
#
# Environment: the numbers in plots/ were measured under the versions requirements/lock-test.txt pins (jax and
# jaxlib 0.10.2, flax 0.12.8, optax 0.2.9, numpy 2.4.6, pyarrow 26.0.1, as each run's config.json records; the
# lock, sha256 f05f22440704e616d9a48decde784731c4d5b215ccb6f89f2d934f6057e36f03, was written afterwards
# from that same environment). Install it with the README's command first: this script warns when the
# installed versions are not the lock's.
set -euo pipefail

quick=0 minigrid=1 out="" plots=""
while [ $# -gt 0 ]; do
  case "$1" in
    --quick) quick=1 ;;
    --no-minigrid) minigrid=0 ;;
    --out) out="$2"; shift ;;
    --plots) plots="$2"; shift ;;
    -h|--help) sed -n '2,23p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
    *) echo "run.sh: unknown option $1 (see --help)" >&2; exit 2 ;;
  esac
  shift
done

here=$(dirname "$0")
if [ "$quick" = 1 ]; then
  out=${out:-experiments/laptop/out-quick}; plots=${plots:-$out/plots}; minigrid=0
  spec="$here/sweep-quick.toml"
  eval_levels=40; eval_episodes=4
  analysis=(--per-bin 4 --collect-batch 40 --collect-steps 500 --max-batches 2 --copies 4 --steps 256)
else
  out=${out:-experiments/laptop/out}; plots=${plots:-plots}
  spec="$here/sweep.toml"  # the runs, their budgets and settings
  eval_levels=500; eval_episodes=10
  analysis=(--per-bin 50 --collect-batch 500 --collect-steps 2000 --max-batches 10 --copies 10 --steps 512)
fi
command -v sfl > /dev/null || { echo "run.sh: no sfl command on PATH; install sfl (README: Install) or activate its environment" >&2; exit 1; }
python=$(command -v python3 || command -v python)
"$python" - "$(dirname "$0")/../../requirements/lock-test.txt" <<'EOF' >&2
import importlib.metadata, re, sys
lock = open(sys.argv[1]).read()
differ = []
for name in ("jax", "jaxlib", "flax", "optax", "numpy", "pyarrow"):
    locked = re.search(rf"^{name}==([^ ;]+)", lock, re.M)[1]
    try:
        installed = importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        installed = "none"
    if installed != locked:
        differ.append(f"{name} {installed} (locked {locked})")
if differ:
    print(f"run.sh: warning: installed {', '.join(differ)}: the published numbers were measured under "
          f"requirements/lock-test.txt (README: Install)")
EOF
mkdir -p "$out/levels" "$out/results"
# JAX's persistent compilation cache: a resumed run, and every run after the first of a kind, loads its
# programs instead of compiling them again (compilation is outside the ledger's wall time either way).
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-$out/jax-cache}
export JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=${JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS:-0}

say() { echo "[$(date +%H:%M:%S)] $*" >&2; }

load() { echo "load average $(cut -d' ' -f1-3 /proc/loadavg)"; }

# train ENV: the spec's runs of ENV, by `sfl sweep` (one after another; a finished run is skipped, a killed
# one resumed), each copied at each budget it reached into OUT/steps/NAME and OUT/time/NAME (the spec's
# snapshots); then each copy's training status into OUT/results/train-TABLE-NAME.json.
train() {
  say "train $1: sfl sweep $spec --only env=$1 ($(load))"
  sfl sweep "$spec" --out "$out" --only env="$1" > /dev/null
  local table name
  for table in steps time; do
    for name in $(names "$1" "$table"); do cp "$out/$table/$name/status.json" "$out/results/train-$table-$name.json"; done
  done
  say "train $1: done ($(load))"
}

# names ENV TABLE: the runs of ENV copied into OUT/TABLE (at that budget), in the spec's order.
names() {
  sfl sweep status "$out" --json | "$python" -c 'import json, sys
print(" ".join(row["name"] for row in json.load(sys.stdin) if row["env"] == sys.argv[1] and sys.argv[2] in row["snapshots"]))' "$1" "$2"
}

# once FILE COMMAND...: run COMMAND with stdout into FILE unless FILE exists (written atomically).
once() {
  local file=$1; shift
  if [ -s "$file" ]; then say "$(basename "$file"): done before"; return; fi
  say "${*:1:2} -> $file"
  "$@" > "$file.partial" && mv "$file.partial" "$file"
}

# evaluate TABLE ENV FIGURES NAME...: CVaR, domination (the first run against each other), test maps and
# the probe's buffer statistics, all with 95% bootstrap intervals, and the training curves.
evaluate() {
  local table=$1 env=$2 figures=$3; shift 3
  local runs=() name tag="$table-$env"
  for name in "$@"; do runs+=("$out/$table/$name"); done
  mkdir -p "$figures/data"
  local common=(--num-levels "$eval_levels" --episodes "$eval_episodes")
  local ci=(--ci 95)

  once "$out/results/$tag-cvar.json" sfl cvar "${runs[@]}" "${common[@]}" "${ci[@]}" --compare "${runs[0]}" \
    --json --plot "$figures/cvar.png" --out "$out/results/$tag-cvar"
  if [ -n "${easy_levels:-}" ]; then
    once "$out/results/$tag-easy-cvar.json" sfl cvar "${runs[@]}" --levels "$easy_levels" "${common[@]}" \
      "${ci[@]}" --compare "${runs[0]}" --json --plot "$figures/cvar-easy.png" --out "$out/results/$tag-easy-cvar"
  fi
  once "$out/results/$tag-dominate.json" sfl dominate "${runs[@]}" "${common[@]}" "${ci[@]}" --json \
    --plot "$figures/dominate.png"
  once "$out/results/$tag-test-set.json" sfl eval "${runs[@]}" --episodes "$eval_episodes" "${ci[@]}" --json \
    --plot "$figures/test-set.png"
  once "$out/results/$tag-buffers.json" sfl score-analysis --buffers "${runs[@]}" \
    --out "$figures/buffers" --plot --json
  local x metric
  for x in total_env_steps wall_seconds; do
    once "$out/results/$tag-curves-$x.json" sfl curves "${runs[@]}" --x "$x" --metric test_success \
      --metric mean_return --smooth 10 "${ci[@]}" --json --plot "$figures/curves-$x.png"
  done
  cp "$out/results/$tag"-*.json "$out/results/train-$table"-"$env"-*.json "$figures/data/"
}

# score_analysis ENV FIGURES: the paper's score-against-success analysis of the step table's PLR checkpoint.
score_analysis() {
  local env=$1 figures=$2 dir="$out/results/$1-score-analysis-plr"
  once "$out/results/$env-score-analysis-plr.json" sfl score-analysis "$out/steps/$env-plr" "${analysis[@]}" \
    --out "$dir" --plot --json
  cp "$dir"/*.png "$figures/"
  cp "$out/results/$env-score-analysis-plr.json" "$figures/data/"
}

# report TABLE ENV NAME... [-- SCORE_DIR]: the table's page, plots/laptop-ENV-TABLE-report.html (sfl report), from
# the per-level results the cvar and dominate stages cached (same levels, episodes and bootstrap options: only
# the test maps are rolled out again), with the score analysis of SCORE_DIR when given.
report() {
  local table=$1 env=$2; shift 2
  local runs=() extra=() page="$plots/laptop-$env-$table-report.html"
  while [ $# -gt 0 ]; do
    if [ "$1" = -- ]; then extra=(--score-analysis "$2"); break; fi
    runs+=("$out/$table/$1"); shift
  done
  once "$out/results/$table-$env-report.json" sfl report "${runs[@]}" --num-levels "$eval_levels" \
    --episodes "$eval_episodes" --ci 95 --smooth 10 "${extra[@]}" -o "$page" --json
  cp "$out/results/$table-$env-report.json" "$plots/laptop-$env-$table/data/report.json"
}

say "JaxNav (single robot), cpu preset; results in $out, figures in $plots/laptop-jaxnav-{steps,time}"
train jaxnav
read -r -a jaxnav_steps <<< "$(names jaxnav steps)"  # with the crossed-over scores' runs (step budget only)
read -r -a jaxnav_time <<< "$(names jaxnav time)"
# The paper's easy levels (fill ≤ 0.3, the cpu preset's training distribution), besides the shipped set.
easy_levels="$out/levels/jaxnav-easy.parquet"
[ -f "$easy_levels" ] || sfl sample-levels --env jaxnav --set fill=0.3 --solvable-only -n "$eval_levels" \
  --seed 1 -o "$easy_levels" --json > "$out/results/steps-jaxnav-easy-levels.json"
evaluate steps jaxnav "$plots/laptop-jaxnav-steps" "${jaxnav_steps[@]}"
score_analysis jaxnav "$plots/laptop-jaxnav-steps"
report steps jaxnav "${jaxnav_steps[@]}" -- "$out/results/jaxnav-score-analysis-plr"
easy_levels=""
evaluate time jaxnav "$plots/laptop-jaxnav-time" "${jaxnav_time[@]}"
report time jaxnav "${jaxnav_time[@]}"

if [ "$minigrid" = 1 ]; then
  say "Minigrid, cpu preset; figures in $plots/laptop-minigrid-{steps,time}"
  train minigrid
  read -r -a minigrid_steps <<< "$(names minigrid steps)"
  read -r -a minigrid_time <<< "$(names minigrid time)"
  evaluate steps minigrid "$plots/laptop-minigrid-steps" "${minigrid_steps[@]}"
  score_analysis minigrid "$plots/laptop-minigrid-steps"
  report steps minigrid "${minigrid_steps[@]}" -- "$out/results/minigrid-score-analysis-plr"
  evaluate time minigrid "$plots/laptop-minigrid-time" "${minigrid_time[@]}"
  report time minigrid "${minigrid_time[@]}"
fi
say "done: results in $out/results, figures in $plots, one page per table: $plots/laptop-*-report.html"
