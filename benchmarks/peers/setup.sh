#!/usr/bin/env bash
# Make the peers' virtual environment for benchmarks/bench_peers.py from benchmarks/peers/requirements.txt and the
# three checkouts (installed without their own, unpinned, requirements), cloned into PEERS_DIR if not there yet:
#   PEERS_DIR/sampling-for-learnability   github.com/amacrutherford/sampling-for-learnability (the paper's code)
#   PEERS_DIR/jaxued                      github.com/DramaCow/jaxued
#   PEERS_DIR/xland-minigrid              github.com/dunnolab/xland-minigrid
# Usage: benchmarks/peers/setup.sh PEERS_DIR [--jax VERSION] [--python PYTHON]
#   default: PEERS_DIR/.venv, the pinned JAX of the peers' time (the lines marked [jax-era]);
#   --jax VERSION: PEERS_DIR/.venv-jax-VERSION, jax/jaxlib VERSION and the newest flax, optax, chex, distrax
#   (on tfp-nightly), orbax-checkpoint, numpy and scipy that fit it, the other pins as they are.
set -euo pipefail
if [ $# -lt 1 ]; then echo "usage: $0 PEERS_DIR [--jax VERSION] [--python PYTHON]" >&2; exit 2; fi
peers=$(mkdir -p "$1" && cd "$1" && pwd); shift
jax=""; python=python3
while [ $# -gt 0 ]; do
  case "$1" in
    --jax) jax=$2; shift 2;;
    --python) python=$2; shift 2;;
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
if [ -z "$jax" ]; then
  "$venv/bin/pip" install -q -r "$here/requirements.txt"
else
  grep -v '\[jax-era\]' "$here/requirements.txt" > "$venv/requirements-rest.txt"
  "$venv/bin/pip" install -q -r "$venv/requirements-rest.txt" "jax==$jax" "jaxlib==$jax" flax optax chex \
    distrax tfp-nightly orbax-checkpoint numpy scipy
fi
"$venv/bin/pip" install -q --no-deps -e "$peers/sampling-for-learnability" -e "$peers/jaxued" -e "$peers/xland-minigrid"
"$venv/bin/pip" freeze > "$venv/freeze.txt"
echo "peers' environment ready: $venv (versions: $venv/freeze.txt)"
