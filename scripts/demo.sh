#!/usr/bin/env bash
# The main job on the embedded defaults: set up, then simulate the demo line.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/lubtwin simulate --config demo --trains 5 --out out/demo "$@"
