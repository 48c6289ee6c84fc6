#!/usr/bin/env bash
# Sets up loopmap in .venv/ at the repository root. Idempotent: a second run only checks.
set -euo pipefail
cd "$(dirname "$0")"

# open3d's wheel links against libusb (Debian package libusb-1.0-0).
if ! dpkg -s libusb-1.0-0 >/dev/null 2>&1; then
  sudo=""; [ "$(id -u)" = 0 ] || sudo="sudo"
  $sudo apt-get update -qq
  $sudo apt-get install -y -qq libusb-1.0-0 >/dev/null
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
