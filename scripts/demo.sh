#!/usr/bin/env bash
# Set up (if needed) and run the main job on the embedded simulator.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/nolo demo "$@"
