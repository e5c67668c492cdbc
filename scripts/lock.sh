#!/usr/bin/env bash
# Regenerate the locks in requirements/ from pyproject.toml: the exact versions (with their hashes) that
# the README's install gives, CI tests and every number in the docs was measured with (docs/install.md).
# Updating them is a deliberate step: rerun the test tiers, and the measurements you quote, under the new lock.
#
#   scripts/lock.sh                          # add or remove what pyproject.toml changed; keeps every other pin
#   scripts/lock.sh --upgrade-package jax    # move one package (and what it needs) to its newest allowed version
#   scripts/lock.sh --upgrade                # move everything to the newest allowed versions
#
# requirements/lock-test.txt: the package's dependencies and its `test` extra (which holds the wandb and
# tensorboard trackers), for every platform, resolved for Python 3.11 upwards with the fewest versions (one
# version of each package for every Python). requirements/lock-cuda.txt: the same plus the `cuda` extra,
# constrained to lock-test.txt's versions (a GPU install differs from the CPU one by the CUDA pieces only).
# Uses uv through scripts/uv.sh (the `uv` on PATH, or the version pinned there).
set -euo pipefail
cd "$(dirname "$0")/.."
uv=scripts/uv.sh
common=(--generate-hashes --no-strip-extras --universal --fork-strategy fewest --python-version 3.11 --quiet
        --custom-compile-command "scripts/lock.sh")
"$uv" pip compile pyproject.toml --extra test "${common[@]}" -o requirements/lock-test.txt "$@"
"$uv" pip compile pyproject.toml --extra test --extra cuda -c requirements/lock-test.txt "${common[@]}" \
  -o requirements/lock-cuda.txt "$@"
echo "wrote requirements/lock-test.txt and requirements/lock-cuda.txt with $("$uv" --version)" >&2
