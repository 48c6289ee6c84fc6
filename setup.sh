#!/usr/bin/env bash
# Sets up loopmap in .venv/ at the repository root. Idempotent: a second run only checks.
#   bash setup.sh           what `map` needs
#   bash setup.sh --tests   also what the test suite needs (Debian's chromium for the report tests)
set -euo pipefail
cd "$(dirname "$0")"

tests=0
for arg in "$@"; do
  case "$arg" in
    --tests) tests=1 ;;
    *) echo "usage: bash setup.sh [--tests]" >&2; exit 2 ;;
  esac
done
sudo=""; [ "$(id -u)" = 0 ] || sudo="sudo"

# open3d's wheel links against libusb (Debian package libusb-1.0-0).
if ! dpkg -s libusb-1.0-0 >/dev/null 2>&1; then
  $sudo apt-get update -qq
  $sudo apt-get install -y -qq libusb-1.0-0 >/dev/null
fi

# The report tests open report.html in headless Chromium; without it they skip, saying why.
if [ "$tests" = 1 ] && ! dpkg -s chromium >/dev/null 2>&1; then
  if ! { $sudo apt-get update -qq && DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq chromium >/dev/null 2>&1; }; then
    echo "warning: could not install chromium: the browser checks of the report will be skipped" >&2
  fi
fi

python=$(command -v python3.11 || command -v python3)
[ -x .venv/bin/python ] || "$python" -m venv .venv

# Reinstall only when the dependency list changed.
stamp=.venv/.loopmap-installed
want=$(sha256sum pyproject.toml | cut -d' ' -f1)
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  .venv/bin/python -m pip install -q --upgrade pip
  # The CPU build of torch: an unpinned torch pulls a multi-GB CUDA build.
  .venv/bin/python -m pip install -q torch==2.13.0
  .venv/bin/python -m pip install -q -e ".[test]"
  echo "$want" > "$stamp"
fi

# pip byte-compiles what it installs, but not an editable checkout: where PYTHONDONTWRITEBYTECODE
# is set (CI machines, containers) every `map` process would compile loopmap's sources again,
# ~0.1 s each (measured in docs/benchmarks.md). Up-to-date files are skipped.
.venv/bin/python -m compileall -q slam descriptors pipelines
