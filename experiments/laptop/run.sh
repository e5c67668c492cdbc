#!/usr/bin/env bash
# The paper's findings at laptop scale, in the paper's regime (its level distributions, evaluation on the
# distribution trained on), compute-matched by the ledger, with the sfl CLI only (paper §4.2, §6 and
# Appendix G.3; docs/methods.md; docs/train.md#laptop; plots/README.md).
#
#   experiments/laptop/run.sh                          # every group, one after another (hours; see below)
#   experiments/laptop/run.sh --only minigrid-60walls  # one group: an env on one level distribution
#   experiments/laptop/run.sh --quick                  # minutes: JaxNav DR, PLR and SFL, tiny budgets
#
# Groups (GROUP = ENV-DISTRIBUTION): minigrid-60walls and jaxnav-fill0.6 (the paper's distributions),
# minigrid-25walls and jaxnav-fill0.3 (easier ones). The runs are the sweep spec experiments/laptop/sweep.toml
# (--quick: sweep-quick.toml), trained by `sfl sweep` (on a SLURM cluster: --executor slurm, docs/sweeps.md).
# Every method trains with 3 seeds in one compiled program to the same --step-budget of total_env_steps
# (training, scoring and evaluation env steps: the ledger) and the same --time-budget of wall time without
# compilation; one run serves both, copied at a quarter, a half and the whole of each budget.
# Per group, into PLOTS/laptop-GROUP-{steps,time}/ (figures) and their data/ (every --json):
#   distribution.json   the distribution's unsolvable fraction (`sfl sample-levels`, plain draws)
#   budgets.json        the spec's budgets of each run: when they grow, the group's evaluations are made again
#   train-*.json        each run's ledger at each budget (status.json) and its snapshot's load average
#   TABLE-FRACTION-GROUP-cvar.json   CVaR and mean success with 95 % intervals, SFL against each method, at
#                       each budget fraction, on the shipped level set of the distribution trained on
#   TABLE-GROUP-{dominate,test-set,buffers,curves-*}.json and report.json at the whole budgets
#   TABLE-GROUP-hardest.json  success by quartile of the levels' shortest path (hardest_levels.py)
#   GROUP-policy-spread.json  JaxNav: DR's log-std and its success acting on samples and on the mean
# and PLOTS/laptop-GROUP-budgets.png (SFL − DR and SFL − PLR at CVaR@10 % and the mean, by budget).
# Every output is skipped when it exists, so the pipeline runs in parts, on different days: commit PLOTS
# after each group (--commit does: one commit per finished step), and a rerun continues where it stopped (a
# killed training run is resumed by `sfl sweep`). The runs live in OUT, which is not committed; after each run
# and when stopped (SIGTERM), their directories and snapshots, less the snapshots' checkpoints, are copied to
# STATE (experiments/laptop/state, committed with --commit; experiments/laptop/state.py), and a new OUT (a new
# clone, another machine) starts from them: the interrupted run resumes, the finished ones are not trained again.
# Each group's CPU time (user + system, this script and its children) is appended to PLOTS/laptop-cpu-time.log.
# Options: --quick, --only GROUP (repeatable), --commit, --out DIR (runs; default experiments/laptop/out, or
# experiments/laptop/out-quick), --plots DIR (default plots/, or OUT/plots with --quick), --state DIR (default
# experiments/laptop/state; none with --quick; --state '' trains from nothing but what OUT holds).
#
# Environment: install the README's locked versions first (requirements/lock-test.txt); this script warns
# when the installed jax, jaxlib, flax, optax, numpy or pyarrow differ from the lock's.
set -euo pipefail
shopt -s inherit_errexit

quick=0 out="" plots="" state=unset commit=0 only=()
while [ $# -gt 0 ]; do
  case "$1" in
    --quick) quick=1 ;;
    --only) only+=("$2"); shift ;;
    --commit) commit=1 ;;
    --out) out="$2"; shift ;;
    --plots) plots="$2"; shift ;;
    --state) state="$2"; shift ;;
    -h|--help) awk 'NR > 1 && !/^#/ {exit} NR > 1 {sub(/^# ?/, ""); print}' "$0"; exit 0 ;;
    *) echo "run.sh: unknown option $1 (see --help)" >&2; exit 2 ;;
  esac
  shift
done

here=$(dirname "$0")
if [ "$quick" = 1 ]; then
  out=${out:-experiments/laptop/out-quick}; plots=${plots:-$out/plots}
  spec="$here/sweep-quick.toml"; groups=(jaxnav-fill0.3)
  eval_levels=40; eval_episodes=4; draws=200
  analysis=(--per-bin 4 --collect-batch 40 --collect-steps 500 --max-batches 2 --copies 4 --steps 256)
  [ "$state" != unset ] || state=""
else
  out=${out:-experiments/laptop/out}; plots=${plots:-plots}
  spec="$here/sweep.toml"; groups=(minigrid-60walls jaxnav-fill0.6 minigrid-25walls jaxnav-fill0.3)
  eval_levels=1000; eval_episodes=10; draws=10000
  analysis=(--per-bin 50 --collect-batch 500 --collect-steps 2000 --max-batches 10 --copies 10 --steps 512)
  [ "$state" != unset ] || state="$here/state"
fi
if [ ${#only[@]} -gt 0 ]; then
  for group in "${only[@]}"; do
    [[ " ${groups[*]} " == *" $group "* ]] || { echo "run.sh: unknown group $group; choose from ${groups[*]}" >&2; exit 2; }
  done
  groups=("${only[@]}")
fi
command -v sfl > /dev/null || { echo "run.sh: no sfl command on PATH; install sfl (README: Install) or activate its environment" >&2; exit 1; }
python=$(command -v python3 || command -v python)
"$python" - "$(dirname "$0")/../../requirements/lock-test.txt" <<'EOF' >&2
import importlib.metadata, re, sys
lock = open(sys.argv[1]).read()
differ = []
for name in ("jax", "jaxlib", "flax", "optax", "numpy", "pyarrow"):
    locked = re.search(rf"^{name}(?:\[[^\]]*\])?==([^ ;]+)", lock, re.M)[1]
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

# once FILE COMMAND...: run COMMAND with stdout into FILE unless FILE exists (written atomically).
once() {
  local file=$1; shift
  if [ -s "$file" ]; then return; fi
  say "${*:1:2} -> $file ($(cut -d' ' -f1-3 /proc/loadavg))"
  mkdir -p "$(dirname "$file")"
  if ! "$@" > "$file.partial"; then rm -f "$file.partial"; say "failed: $* (see above)"; return 1; fi
  mv "$file.partial" "$file"
  commit_files "$(basename "$file")" "$file" "$(dirname "$file")"/..
}

# commit_files WHAT PATH...: with --commit, commit PATHs (under PLOTS) as "laptop artifact: WHAT".
commit_files() {
  [ "$commit" = 1 ] || return 0
  local what=$1 path; shift
  for path in "$@"; do  # one at a time: a path that does not exist (yet) would make `git add` add none
    [ ! -e "$path" ] || git add -- "$path" > /dev/null 2>&1 || true
  done
  git commit -q -m "laptop artifact: $what" -- "$plots" > /dev/null 2>&1 || true
}

# save_state GROUP: STATE's copy of the group's runs made what OUT holds (with --commit, committed).
save_state() {
  [ -n "$state" ] || return 0
  "$python" "$here/state.py" save "$out" "$state" "$1"
  [ "$commit" = 1 ] || return 0
  git add -A -- "$state" > /dev/null 2>&1 || true
  git commit -q -m "laptop artifact: $1's training state" -- "$state" > /dev/null 2>&1 || true
}

# names GROUP LABEL: the group's runs with a snapshot LABEL (steps, time-0.5, ...), GROUP-sfl first (the reference
# of every comparison), then the others in the spec's order.
names() {
  sfl sweep status "$out" --json | "$python" -c 'import fnmatch, json, sys
group, label = sys.argv[1:]
names = [row["name"] for row in json.load(sys.stdin)
         if fnmatch.fnmatchcase(row["name"], group + "-*") and label in row["snapshots"]]
print(" ".join(sorted(names, key=lambda name: name != group + "-sfl")))' "$1" "$2"
}

# evaluate GROUP TABLE FRACTION: CVaR and mean success of every run of the group copied at that budget fraction,
# SFL first (the reference of --compare), on the level set `sfl cvar` picks for what the runs trained on.
evaluate() {
  local group=$1 table=$2 fraction=$3 label figures="$plots/laptop-$1-$2"
  label=$table; [ "$fraction" = 1 ] || label="$table-$fraction"
  local runs=() name
  mkdir -p "$figures/data"
  for name in $(names "$group" "$label"); do runs+=("$out/$label/$name"); done
  [ ${#runs[@]} -gt 0 ] || { say "no run of $group reached $label"; return; }
  for name in "${runs[@]}"; do
    local copy="$figures/data/train-$label-$(basename "$name").json"
    [ -s "$copy" ] || "$python" -c 'import json, sys
status = json.load(open(sys.argv[1] + "/status.json")); status["snapshot"] = json.load(open(sys.argv[1] + "/snapshot.json"))
print(json.dumps(status, indent=1))' "$name" > "$copy"
  done
  local common=(--num-levels "$eval_levels" --episodes "$eval_episodes" --ci 95)
  local cvar_plot=(); [ "$fraction" = 1 ] && cvar_plot=(--plot "$figures/cvar.png")
  once "$figures/data/$label-$group-cvar.json" sfl cvar "${runs[@]}" "${common[@]}" --compare "${runs[0]}" --json \
    "${cvar_plot[@]}" --out "$out/results/$label-$group-cvar"
  [ "$fraction" = 1 ] || return 0
  # Which levels bound success: by quartile of the shortest path (from the per-level results just written)
  if [ -s "$out/results/$label-$group-cvar/per_level.parquet" ]; then
    once "$figures/data/$table-$group-hardest.json" "$python" "$here/hardest_levels.py" "$out/results/$label-$group-cvar"
  fi
  once "$figures/data/$table-$group-dominate.json" sfl dominate "${runs[@]}" "${common[@]}" --json \
    --plot "$figures/dominate.png"
  once "$figures/data/$table-$group-test-set.json" sfl eval "${runs[@]}" --episodes "$eval_episodes" --ci 95 --json \
    --plot "$figures/test-set.png"
  once "$figures/data/$table-$group-buffers.json" sfl score-analysis --buffers "${runs[@]}" \
    --out "$figures/buffers" --plot --json
  local x
  for x in total_env_steps wall_seconds; do
    once "$figures/data/$table-$group-curves-$x.json" sfl curves "${runs[@]}" --x "$x" --metric probe_success_mean \
      --metric probe_learnability_mean --metric test_success --smooth 10 --ci 95 --json --plot "$figures/curves-$x.png"
  done
  local extra=()
  [ -d "$out/results/$group-score-analysis-plr" ] && [ "$table" = steps ] && extra=(--score-analysis "$out/results/$group-score-analysis-plr")
  once "$figures/data/report.json" sfl report "${runs[@]}" "${common[@]}" --smooth 10 "${extra[@]}" \
    -o "$plots/laptop-$group-$table-report.html" --json
}

# score_analysis GROUP: the paper's score-against-success analysis of the step table's PLR checkpoint.
score_analysis() {
  local group=$1 figures="$plots/laptop-$1-steps" dir="$out/results/$1-score-analysis-plr"
  [ -d "$out/steps/$group-plr" ] || return 0
  once "$figures/data/$group-score-analysis-plr.json" sfl score-analysis "$out/steps/$group-plr" "${analysis[@]}" \
    --out "$dir" --plot --json
  cp "$dir"/*.png "$figures/" 2> /dev/null || true
}

# group GROUP: train its runs, describe its distribution, evaluate every budget, draw the budget figure.
group() {
  local group=$1 env=${1%%-*} table fraction
  local params  # the distribution's env params, as the spec's variants set them
  case "$group" in
    minigrid-*walls) params="--set n_walls=${group#minigrid-}"; params=${params%walls} ;;
    jaxnav-fill*) params="--set fill=${group#jaxnav-fill}" ;;
    *) echo "run.sh: no distribution for group $group" >&2; return 2 ;;
  esac
  # shellcheck disable=SC2086
  once "$plots/laptop-$group-steps/data/distribution.json" sfl sample-levels --env "$env" $params -n "$draws" --seed 7 \
    -o "$out/levels/$group-draws.parquet" --force --json
  # The spec's budgets of the group's runs: when they have grown (docs/sweeps.md: the runs continue, their
  # snapshots move to the new fractions), every evaluation of the group is made again; the per-level results
  # stay cached in the snapshots that moved.
  local stamp="$plots/laptop-$group-steps/data/budgets.json" listing budgets
  listing=$(sfl sweep "$spec" --out "$out" --only "name=$group-*" --dry-run --json)
  budgets=$("$python" -c 'import json, sys
print(json.dumps({row["name"]: [row["step_budget"], row["time_budget"]] for row in json.loads(sys.argv[1])["runs"]}, sort_keys=True))' "$listing")
  if [ -s "$stamp" ] && [ "$(cat "$stamp")" != "$budgets" ]; then
    say "the budgets of $group changed ($(cat "$stamp") -> $budgets): its evaluations are made again"
    find "$plots/laptop-$group-steps/data" "$plots/laptop-$group-time/data" -name '*.json' ! -name distribution.json \
      ! -name budgets.json -delete 2> /dev/null || true
    rm -rf "$out/results/"*"$group-"* "$plots/laptop-$group-steps/buffers" "$plots/laptop-$group-time/buffers"
  fi
  echo "$budgets" > "$stamp"
  commit_files "$group's budgets" "$plots/laptop-$group-steps/data" "$plots/laptop-$group-time/data"
  if [ ! -s "$plots/laptop-$group-time/data/report.json" ]; then
    local run
    # One run at a time, in the spec's order, each saved to STATE when it stops.
    for run in $("$python" -c 'import json, sys; print(" ".join(row["name"] for row in json.loads(sys.argv[1])["runs"]))' "$listing"); do
      say "train $run: sfl sweep $spec --only name=$run ($(cut -d' ' -f1-3 /proc/loadavg))"
      sfl sweep "$spec" --out "$out" --only "name=$run" > /dev/null
      save_state "$group"
    done
  fi
  score_analysis "$group"
  case "$group" in  # JaxNav's Gaussian policy: does its spread bound its success? (policy_spread.py)
    jaxnav-*) [ ! -d "$out/runs/$group-dr" ] || once "$plots/laptop-$group-steps/data/$group-policy-spread.json" \
      "$python" "$here/policy_spread.py" "$out/runs/$group-dr" -n "$eval_levels" --episodes "$eval_episodes" ;;
  esac
  for table in steps time; do
    for fraction in 0.25 0.5 1; do evaluate "$group" "$table" "$fraction"; done
  done
  "$python" "$here/tables.py" --plots "$plots" --budget-figure "$group"
  commit_files "$group's budget figure and report pages" "$plots/laptop-$group-budgets.png" \
    "$plots/laptop-$group-steps-report.html" "$plots/laptop-$group-time-report.html"
}

mkdir -p "$out/levels" "$out/results" "$plots"
[ -z "$state" ] || "$python" "$here/state.py" restore "$state" "$out"
# JAX's persistent compilation cache: a resumed run, and every run after the first of a kind, loads its
# programs instead of compiling them again (compilation is outside the ledger's wall time either way).
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-$out/jax-cache}
export JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=${JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS:-0}
# CPU seconds (user + system) of this shell and of its children that have ended (/proc/PID/stat fields 14-17).
cpu_seconds() { awk -v tick="$(getconf CLK_TCK)" '{printf "%.1f", ($14 + $15 + $16 + $17) / tick}' "/proc/$$/stat"; }
# One line per group and call of this script, one interrupted or ended by an error too (marked): a group's total is
# the sum of its lines.
current=""
record_time() {
  [ -n "$current" ] || return 0
  echo "$(date -u +%FT%TZ) $current wall $((SECONDS - wall_before)) s, CPU $(awk -v a="$(cpu_seconds)" -v b="$cpu_before" \
    'BEGIN {printf "%.0f", a - b}') s (user + system, $(nproc) cores)$1" >> "$plots/laptop-cpu-time.log"
  commit_files "$current's CPU time" "$plots/laptop-cpu-time.log"
  current=""
}
# wait_for_training: until no `sfl train` of OUT runs, at most 10 minutes. A signal to this script's process
# group reaches `sfl sweep`, which passes it on to its `sfl train` (in a session of its own), waits for it to
# checkpoint at its next update boundary and exits (so the trainer's CPU time is counted here). Should the
# sweep have died without waiting (killed), its trainer stops the same way on its own: wait for that too.
wait_for_training() {
  local runs i
  runs="$(cd "$out" && pwd)/runs/"
  for i in $(seq 600); do
    pgrep -f "sfl_cli train .*$runs" > /dev/null || return 0
    sleep 1
  done
}
# The EXIT trap's line says why the call ended: a signal (143, 130) is an interruption, any other status an error.
trap 'code=$?; [ -z "$current" ] || { wait_for_training; save_state "$current"; }
      case $code in 130|143) record_time ", interrupted" ;; *) record_time ", ended by an error (exit $code)" ;; esac' EXIT
trap 'exit 143' TERM INT
for name in "${groups[@]}"; do
  say "group $name; results in $out, figures in $plots/laptop-$name-{steps,time}"
  cpu_before=$(cpu_seconds) wall_before=$SECONDS current=$name
  group "$name"
  record_time ""
done
say "done: figures and data in $plots/laptop-*, one page per table: $plots/laptop-*-report.html"
