#!/usr/bin/env bash
# Set up (if needed) and run the whole test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
# the report page is checked in a real headless browser (the test skips without one)
if ! command -v chromium >/dev/null 2>&1; then
  echo "[test] installing Debian's chromium for the report-page test"
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  ($SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq chromium >/dev/null) \
    || echo "[test] chromium could not be installed; the browser test will be skipped"
fi
# the cross-engine labeling tests render a short ViZDoom and MuJoCo video (they skip without them)
if ! .venv/bin/python -c "import vizdoom, mujoco" >/dev/null 2>&1; then
  echo "[test] installing the engines extra (ViZDoom, MuJoCo) for the cross-engine labeling tests"
  .venv/bin/pip install -q -e ".[engines]" || echo "[test] the engines extra could not be installed; those tests will be skipped"
fi
exec .venv/bin/python -m pytest -q "$@"
