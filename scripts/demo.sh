#!/usr/bin/env bash
# The main job on the embedded defaults: set up, then run the whole demo — the twin daemon with
# an in-process Zenoh session, the bundled demo day replayed onto the bus at high speed, the API
# and the live page at http://127.0.0.1:8000. Ctrl-C stops it. Extra arguments go to
# `lubtwin demo` (e.g. --speed 60, --asap, --keep, --http 127.0.0.1:8080).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/lubtwin demo "$@"
