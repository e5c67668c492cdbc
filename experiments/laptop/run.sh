#!/usr/bin/env bash
# The paper's findings at laptop scale, with the sfl CLI only (SPEC §5, §6; paper §4.2, §6).
#
#   experiments/laptop/run.sh            # ~2 h on a 2-core CPU: JaxNav, then Minigrid
#   experiments/laptop/run.sh --quick    # ~15 min: JaxNav only, tiny budgets, to try it out
#
# Options: --quick, --no-minigrid, --out DIR (runs and results; default experiments/laptop/out, or
# experiments/laptop/out-quick), --plots DIR (figures; default plots/, or OUT/plots with --quick).
# Each step is skipped when its output exists, so a killed pipeline continues where it stopped
# (a killed training run resumes with --resume). Progress goes to stderr, results to OUT/results/*.json.
set -euo pipefail

quick=0 minigrid=1 out="" plots=""
while [ $# -gt 0 ]; do
  case "$1" in
    --quick) quick=1 ;;
    --no-minigrid) minigrid=0 ;;
    --out) out="$2"; shift ;;
    --plots) plots="$2"; shift ;;
    -h|--help) sed -n '2,10p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
    *) echo "run.sh: unknown option $1 (see --help)" >&2; exit 2 ;;
  esac
  shift
done

if [ "$quick" = 1 ]; then
  out=${out:-experiments/laptop/out-quick}; plots=${plots:-$out/plots}; minigrid=0
  jaxnav_train=(--updates 30 --time-budget 1m)  # per method, 3 seeds in one program
  minigrid_train=(--updates 30 --time-budget 1m)
  eval_levels=100; eval_episodes=5
  analysis=(--per-bin 10 --collect-batch 200 --collect-steps 1000 --max-batches 3 --copies 5 --steps 256)
else
  out=${out:-experiments/laptop/out}; plots=${plots:-plots}
  jaxnav_train=(--time-budget 8m)  # the cpu preset's 400 updates, cut at equal wall time
  minigrid_train=(--updates 400 --time-budget 5m)
  eval_levels=500; eval_episodes=10
  analysis=(--per-bin 50 --collect-batch 500 --collect-steps 2000 --max-batches 10 --copies 10 --steps 512)
fi
command -v sfl > /dev/null || { echo "run.sh: no sfl command on PATH; install sfl (README: Install) or activate its environment" >&2; exit 1; }
mkdir -p "$out/runs" "$out/levels" "$out/results"

say() { echo "[$(date +%H:%M:%S)] $*" >&2; }

# train ENV METHOD [ARGS...]: 3 seeds in one compiled program, into $out/runs/ENV-METHOD.
train() {
  local env=$1 method=$2 dir="$out/runs/$1-$2"; shift 2
  if [ -f "$dir/status.json" ] && ! grep -q '"state": "running"' "$dir/status.json"; then
    say "train $env $method: done before ($dir)"; return
  fi
  say "train $env $method"
  if [ -f "$dir/status.json" ]; then
    sfl train --resume "$dir" "$@" --json > "$out/results/train-$env-$method.json"
  else
    sfl train --env "$env" --method "$method" --preset cpu --seeds 3 --out "$dir" "$@" \
      --json > "$out/results/train-$env-$method.json"
  fi
}

# once FILE COMMAND...: run COMMAND with stdout into FILE unless FILE exists (written atomically).
once() {
  local file=$1; shift
  if [ -s "$file" ]; then say "$(basename "$file"): done before"; return; fi
  say "${*:1:2} -> $file"
  "$@" > "$file.partial" && mv "$file.partial" "$file"
}

# evaluate ENV FIGURES METHOD...: CVaR (shipped and easy levels), domination, test maps, score analysis.
evaluate() {
  local env=$1 figures=$2; shift 2
  local runs=() method
  for method in "$@"; do runs+=("$out/runs/$env-$method"); done
  mkdir -p "$figures"
  local common=(--num-levels "$eval_levels" --episodes "$eval_episodes")

  once "$out/results/$env-cvar.json" sfl cvar "${runs[@]}" "${common[@]}" --json \
    --plot "$figures/cvar.png" --out "$out/results/$env-cvar"
  if [ -n "${easy_levels:-}" ]; then
    once "$out/results/$env-easy-cvar.json" sfl cvar "${runs[@]}" --levels "$easy_levels" "${common[@]}" \
      --json --plot "$figures/cvar-easy.png" --out "$out/results/$env-easy-cvar"
  fi
  # SFL (first) against each baseline; pass A is reused from the cvar step.
  once "$out/results/$env-dominate.json" sfl dominate "${runs[@]}" "${common[@]}" --json \
    --plot "$figures/dominate.png"
  once "$out/results/$env-test-set.json" sfl eval "${runs[@]}" --episodes "$eval_episodes" --json \
    --plot "$figures/test-set.png"

  local plr="$out/runs/$env-plr" analysis_dir="$out/results/$env-score-analysis-plr"
  once "$out/results/$env-score-analysis-plr.json" sfl score-analysis "$plr" "${analysis[@]}" \
    --out "$analysis_dir" --plot --json
  cp "$analysis_dir"/*.png "$figures/"
  once "$out/results/$env-buffers.json" sfl score-analysis --buffers "${runs[@]}" \
    --out "$figures/buffers" --plot --json
  mkdir -p "$figures/data"  # the numbers behind the figures, next to them
  cp "$out/results/$env"-*.json "$out/results/train-$env"-*.json "$figures/data/"
}

say "JaxNav (single robot), cpu preset; results in $out, figures in $plots/laptop-jaxnav"
for method in sfl dr plr accel perfect-regret; do train jaxnav "$method" "${jaxnav_train[@]}"; done
# The paper's easy levels (fill ≤ 0.3, the cpu preset's training distribution), besides the shipped set.
easy_levels="$out/levels/jaxnav-easy.parquet"
[ -f "$easy_levels" ] || sfl sample-levels --env jaxnav --set fill=0.3 --solvable-only -n "$eval_levels" \
  --seed 1 -o "$easy_levels" --json > "$out/results/jaxnav-easy-levels.json"
evaluate jaxnav "$plots/laptop-jaxnav" sfl dr plr accel perfect-regret

if [ "$minigrid" = 1 ]; then
  say "Minigrid, cpu preset; figures in $plots/laptop-minigrid"
  for method in sfl dr plr; do train minigrid "$method" "${minigrid_train[@]}"; done
  easy_levels=""
  evaluate minigrid "$plots/laptop-minigrid" sfl dr plr
fi
say "done: results in $out/results, figures in $plots"
