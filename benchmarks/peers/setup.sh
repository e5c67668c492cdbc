#!/usr/bin/env bash
# Make the peers' virtual environment for benchmarks/bench_peers.py from benchmarks/peers/requirements.txt and the
# three checkouts (installed without their own, unpinned, requirements), cloned into PEERS_DIR if not there yet:
#   PEERS_DIR/sampling-for-learnability   github.com/amacrutherford/sampling-for-learnability (the paper's code)
#   PEERS_DIR/jaxued                      github.com/DramaCow/jaxued
#   PEERS_DIR/xland-minigrid              github.com/dunnolab/xland-minigrid
# Usage: benchmarks/peers/setup.sh PEERS_DIR [--jax VERSION] [--python PYTHON] [--only REGEX] [--pins "PKG==V ..."]
#   default: PEERS_DIR/.venv, the pinned JAX of the peers' time (the lines marked [jax-era]);
#   --jax VERSION: PEERS_DIR/.venv-jax-VERSION (bench_peers.py runs xland-minigrid in .venv-jax-0.6.2, made with
#   --jax 0.6.2 --python python3.10: its training scripts need Python 3.10): jax/jaxlib VERSION and the newest flax, optax, chex, distrax
#   (on tfp-nightly), orbax-checkpoint, numpy and scipy that fit it, the other pins as they are;
#   --only REGEX: only the requirements whose comment matches REGEX or says "all peers" (xland-minigrid's
#   Python 3.10 environment: --only 'xminigrid|xland-minigrid'; JaxMARL 0.2.0 needs Python 3.11);
#   --pins: the JAX family's versions for --jax instead of the newest, installed by pip's legacy resolver (its
#   default resolver searched for more than 5 minutes on the list below).
# xland-minigrid's environment, with the versions its checkout's uv.lock resolves on Python 3.10 (etils 1.7 and
# importlib_resources: orbax-checkpoint's, the newest etils needs Python 3.11):
#   setup.sh PEERS_DIR --jax 0.6.2 --python python3.10 --only 'xminigrid|xland-minigrid' --pins "flax==0.10.7
#   optax==0.2.6 chex==0.1.90 distrax==0.1.5 tensorflow-probability==0.25.0 orbax-checkpoint==0.11.31 numpy==2.2.6
#   scipy==1.15.3 etils==1.7.0 importlib_resources==7.1.0"
set -euo pipefail
if [ $# -lt 1 ]; then echo "usage: $0 PEERS_DIR [--jax VERSION] [--python PYTHON]" >&2; exit 2; fi
peers=$(mkdir -p "$1" && cd "$1" && pwd); shift
jax=""; python=python3; only=""; pins_given=""; pins="flax optax chex distrax tfp-nightly orbax-checkpoint numpy scipy"
while [ $# -gt 0 ]; do
  case "$1" in
    --jax) jax=$2; shift 2;;
    --python) python=$2; shift 2;;
    --only) only=$2; shift 2;;
    --pins) pins=$2; pins_given=1; shift 2;;
    *) echo "unknown option $1" >&2; exit 2;;
  esac
done
here=$(cd "$(dirname "$0")" && pwd)
for repo in amacrutherford/sampling-for-learnability DramaCow/jaxued dunnolab/xland-minigrid; do
  name=${repo#*/}
  if [ ! -d "$peers/$name" ]; then git clone --depth 1 "https://github.com/$repo" "$peers/$name"; fi
done
venv="$peers/.venv${jax:+-jax-$jax}"
"$python" -m venv "$venv"
grep -v '^#' "$here/requirements.txt" | grep -E "${only:-.}|all peers" > "$venv/requirements-used.txt"
if [ -z "$jax" ]; then
  "$venv/bin/pip" install -q -r "$venv/requirements-used.txt"
else
  grep -v '\[jax-era\]' "$venv/requirements-used.txt" > "$venv/requirements-rest.txt"
  # --pins gives every version, so pip's legacy resolver (no search) installs them as they are
  resolver=""; if [ -n "$pins_given" ]; then resolver="--use-deprecated=legacy-resolver"; fi
  # shellcheck disable=SC2086
  "$venv/bin/pip" install -q $resolver -r "$venv/requirements-rest.txt" "jax==$jax" "jaxlib==$jax" $pins
fi
"$venv/bin/pip" install -q --no-deps -e "$peers/sampling-for-learnability" -e "$peers/jaxued" -e "$peers/xland-minigrid"
"$venv/bin/pip" freeze > "$venv/freeze.txt"
echo "peers' environment ready: $venv (versions: $venv/freeze.txt)"
