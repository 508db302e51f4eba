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
exec .venv/bin/python -m pytest -q "$@"
