#!/usr/bin/env bash
# Test the lower bounds of pyproject.toml: install the lowest version of every direct dependency that it
# allows (with the `test` extra; what they need at its newest), into a fresh venv, and run a CI-sized part
# of the suite there (docs/install.md says how long it takes). Not part of .ci/run: it downloads a second
# environment (about 1.6 GB installed).
#
#   scripts/test_floor.sh [VENV] [PYTEST ARGS...]   # VENV: default /tmp/sfl-floor (replaced)
set -euo pipefail
cd "$(dirname "$0")/.."
venv=${1:-/tmp/sfl-floor}; shift || true
tests=(tests/test_statistics.py tests/test_levelsets.py tests/test_minigrid_levels.py tests/test_minigrid_jaxued.py
       tests/test_train.py tests/test_evaluate.py tests/test_trackers.py)
uv=scripts/uv.sh
rm -rf "$venv"
python3 -m venv "$venv"
"$uv" pip compile pyproject.toml --extra test --resolution lowest-direct --python "$venv/bin/python" --quiet \
  -o "$venv/floor.txt"
grep -E '^(jax|jaxlib|flax|optax|numpy|scipy|pyarrow|xminigrid|pandas)==' "$venv/floor.txt" | tr '\n' ' ' >&2; echo >&2
"$uv" pip install --python "$venv/bin/python" --quiet -r "$venv/floor.txt"
"$uv" pip install --python "$venv/bin/python" --quiet --no-deps -e .
. "$venv/bin/activate"
python -m pytest "${tests[@]}" "$@"
