#!/usr/bin/env bash
# The paper's findings at laptop scale, compute-matched by the ledger, with the sfl CLI only (SPEC §5, §6;
# paper §4.2, §6; plots/README.md).
#
#   experiments/laptop/run.sh            # 55 min on a shared 2-core CPU (2026-12-16): JaxNav, then Minigrid
#   experiments/laptop/run.sh --quick    # 4.6 min: JaxNav DR, PLR and SFL, tiny budgets, to try it out
#
# Every method trains to two budgets, each with 3 seeds in one compiled program: the same --step-budget of
# total_env_steps (training, scoring and evaluation env steps: the ledger) and the same --time-budget of
# wall time without compilation. One run serves both: it trains until the first budget it reaches, a copy
# of it is the checkpoint for that budget's table, and it resumes to the other budget.
# Options: --quick, --no-minigrid, --out DIR (runs and results; default experiments/laptop/out, or
# experiments/laptop/out-quick), --plots DIR (figures and their data; default plots/, or OUT/plots with
# --quick). Each step is skipped when its output exists, so a killed pipeline continues where it stopped
# (a killed training run resumes with --resume). Progress goes to stderr, results to OUT/results/*.json.
set -euo pipefail

quick=0 minigrid=1 out="" plots=""
while [ $# -gt 0 ]; do
  case "$1" in
    --quick) quick=1 ;;
    --no-minigrid) minigrid=0 ;;
    --out) out="$2"; shift ;;
    --plots) plots="$2"; shift ;;
    -h|--help) sed -n '2,16p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
    *) echo "run.sh: unknown option $1 (see --help)" >&2; exit 2 ;;
  esac
  shift
done

if [ "$quick" = 1 ]; then
  out=${out:-experiments/laptop/out-quick}; plots=${plots:-$out/plots}; minigrid=0
  jaxnav_methods=(sfl dr plr) jaxnav_crossover=() minigrid_methods=(sfl dr plr)
  jaxnav_steps=1000000 jaxnav_time=20s
  jaxnav_train=(--updates 200 --set probe.every=5 --set probe.levels=8 --set eval.every=5)
  minigrid_steps=1000000 minigrid_time=20s
  minigrid_train=(--updates 200 --set probe.every=5 --set probe.levels=8 --set eval.every=5)
  eval_levels=40; eval_episodes=4
  analysis=(--per-bin 4 --collect-batch 40 --collect-steps 500 --max-batches 2 --copies 4 --steps 256)
else
  out=${out:-experiments/laptop/out}; plots=${plots:-plots}
  jaxnav_methods=(sfl dr plr accel perfect-regret)
  jaxnav_crossover=("sfl-pvl sfl --score pvl" "plr-learnability plr --score learnability")
  minigrid_methods=(sfl dr plr)
  # --updates: the lr anneal's length, beyond what any budget reaches, so that the budgets stop every run.
  # The probe (32 levels, and as many of the buffer, 10 episodes each) every 40 / 25 updates: a few probes
  # in every run, at a tenth to a quarter of its total_env_steps.
  jaxnav_steps=3000000 jaxnav_time=3m
  jaxnav_train=(--updates 1000 --set probe.every=40 --set probe.levels=32)
  minigrid_steps=2000000 minigrid_time=2m
  minigrid_train=(--updates 1000 --set probe.every=25 --set probe.levels=32)
  eval_levels=500; eval_episodes=10
  analysis=(--per-bin 50 --collect-batch 500 --collect-steps 2000 --max-batches 10 --copies 10 --steps 512)
fi
command -v sfl > /dev/null || { echo "run.sh: no sfl command on PATH; install sfl (README: Install) or activate its environment" >&2; exit 1; }
python=$(command -v python3 || command -v python)
mkdir -p "$out/runs" "$out/steps" "$out/time" "$out/levels" "$out/results"
# JAX's persistent compilation cache: a resumed run, and every run after the first of a kind, loads its
# programs instead of compiling them again (compilation is outside the ledger's wall time either way).
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-$out/jax-cache}
export JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=${JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS:-0}

say() { echo "[$(date +%H:%M:%S)] $*" >&2; }

# budget_reached RUN: "steps" when the run's total_env_steps reached its step budget, else "time".
budget_reached() {
  "$python" -c 'import json, sys; status = json.load(open(sys.argv[1] + "/status.json")); budget = status["step_budget"]
print("steps" if budget is not None and status["total_env_steps"] >= budget else "time")' "$1"
}
load() { echo "load average $(cut -d' ' -f1-3 /proc/loadavg)"; }

# snapshot RUN TABLE: a copy of RUN (its checkpoint at the budget just reached) into OUT/TABLE/, atomically.
snapshot() {
  local run=$1 table=$2 name; name=$(basename "$1")
  rm -rf "$out/$table/.$name.partial"
  cp -r "$run" "$out/$table/.$name.partial"
  mv "$out/$table/.$name.partial" "$out/$table/$name"
  cp "$out/$table/$name/status.json" "$out/results/train-$table-$name.json"
  say "$name: $table budget reached ($(load))"
}

# train ENV NAME METHOD [ARGS...]: NAME trained to the first budget it reaches, copied into that budget's
# table (OUT/steps or OUT/time), then resumed to the other budget. With STEPS_ONLY=1: the step budget only.
train() {
  local env=$1 name=$2 method=$3; shift 3
  local run="$out/runs/$name" steps_only=${STEPS_ONLY:-0} step_budget time_budget train_args
  if [ "$env" = jaxnav ]; then step_budget=$jaxnav_steps time_budget=$jaxnav_time train_args=("${jaxnav_train[@]}")
  else step_budget=$minigrid_steps time_budget=$minigrid_time train_args=("${minigrid_train[@]}"); fi
  [ "$steps_only" = 1 ] && time_budget=""
  if [ -d "$out/steps/$name" ] && { [ -z "$time_budget" ] || [ -d "$out/time/$name" ]; }; then
    say "train $name: done before"; return
  fi
  if [ ! -f "$run/status.json" ]; then
    say "train $name: to the first of $step_budget total env steps and ${time_budget:-no} wall time"
    sfl train --env "$env" --method "$method" --preset cpu --seeds 3 --out "$run" "${train_args[@]}" "$@" \
      --step-budget "$step_budget" --time-budget "$time_budget" > /dev/null
  elif grep -q '"state": "running"' "$run/status.json"; then
    say "train $name: resuming a killed run"; sfl train --resume "$run" > /dev/null
  fi
  local reached
  reached=$(budget_reached "$run")
  if [ "$reached" = time ]; then
    [ -d "$out/time/$name" ] || snapshot "$run" time
    if [ ! -d "$out/steps/$name" ]; then
      say "train $name: resume to the step budget ($(load))"
      sfl train --resume "$run" --time-budget "" > /dev/null
      snapshot "$run" steps
    fi
  else
    [ -d "$out/steps/$name" ] || snapshot "$run" steps
    if [ -n "$time_budget" ] && [ ! -d "$out/time/$name" ]; then
      say "train $name: resume to the time budget ($(load))"
      sfl train --resume "$run" --step-budget 0 > /dev/null
      snapshot "$run" time
    fi
  fi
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
jaxnav_names=()
for method in "${jaxnav_methods[@]}"; do train jaxnav "jaxnav-$method" "$method"; jaxnav_names+=("jaxnav-$method"); done
crossover_names=()
for spec in "${jaxnav_crossover[@]}"; do
  read -r -a words <<< "$spec"
  STEPS_ONLY=1 train jaxnav "jaxnav-${words[0]}" "${words[@]:1}"; crossover_names+=("jaxnav-${words[0]}")
done
# The paper's easy levels (fill ≤ 0.3, the cpu preset's training distribution), besides the shipped set.
easy_levels="$out/levels/jaxnav-easy.parquet"
[ -f "$easy_levels" ] || sfl sample-levels --env jaxnav --set fill=0.3 --solvable-only -n "$eval_levels" \
  --seed 1 -o "$easy_levels" --json > "$out/results/steps-jaxnav-easy-levels.json"
evaluate steps jaxnav "$plots/laptop-jaxnav-steps" "${jaxnav_names[@]}" "${crossover_names[@]}"
score_analysis jaxnav "$plots/laptop-jaxnav-steps"
report steps jaxnav "${jaxnav_names[@]}" "${crossover_names[@]}" -- "$out/results/jaxnav-score-analysis-plr"
easy_levels=""
evaluate time jaxnav "$plots/laptop-jaxnav-time" "${jaxnav_names[@]}"
report time jaxnav "${jaxnav_names[@]}"

if [ "$minigrid" = 1 ]; then
  say "Minigrid, cpu preset; figures in $plots/laptop-minigrid-{steps,time}"
  minigrid_names=()
  for method in "${minigrid_methods[@]}"; do train minigrid "minigrid-$method" "$method"; minigrid_names+=("minigrid-$method"); done
  evaluate steps minigrid "$plots/laptop-minigrid-steps" "${minigrid_names[@]}"
  score_analysis minigrid "$plots/laptop-minigrid-steps"
  report steps minigrid "${minigrid_names[@]}" -- "$out/results/minigrid-score-analysis-plr"
  evaluate time minigrid "$plots/laptop-minigrid-time" "${minigrid_names[@]}"
  report time minigrid "${minigrid_names[@]}"
fi
say "done: results in $out/results, figures in $plots, one page per table: $plots/laptop-*-report.html"
