#!/usr/bin/env bash
# uv, as scripts/lock.sh and scripts/test_floor.sh run it: the `uv` on PATH, or else uv UV_VERSION, installed
# from PyPI into a venv of its own under ${XDG_CACHE_HOME:-~/.cache}/sfl-lock on first use.
#   scripts/uv.sh ARGS...   # = uv ARGS...
set -euo pipefail
UV_VERSION=0.13.8
if command -v uv > /dev/null; then exec uv "$@"; fi
tool="${XDG_CACHE_HOME:-$HOME/.cache}/sfl-lock/uv-$UV_VERSION"
[ -x "$tool/bin/uv" ] || { python3 -m venv "$tool" && "$tool/bin/pip" install --quiet "uv==$UV_VERSION"; }
exec "$tool/bin/uv" "$@"
