#!/usr/bin/env bash
# Prepare a fresh machine: .venv with the package (and its native core) installed.
#   scripts/setup.sh          runtime install
#   scripts/setup.sh dev      with the [dev] extras (tests, benchmarks)
set -euo pipefail
cd "$(dirname "$0")/.."

extras=""
[ "${1:-}" = "dev" ] && extras="[dev]"

# open3d needs this system library; the rest of the tool works without it.
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "setup: installing Debian package libusb-1.0-0 (needed by open3d)"
    (apt-get install -y -q libusb-1.0-0 >/dev/null 2>&1 ||
      { apt-get update -q >/dev/null 2>&1 && apt-get install -y -q libusb-1.0-0 >/dev/null 2>&1; }) ||
      echo "setup: could not install libusb-1.0-0; point-cloud export will be unavailable" >&2
  else
    echo "setup: libusb-1.0-0 missing (apt-get install libusb-1.0-0); point-cloud export will be unavailable" >&2
  fi
fi

if [ ! -x .venv/bin/python ]; then
  echo "setup: creating .venv"
  python3 -m venv .venv
  .venv/bin/python -m pip install -q --upgrade pip
fi
echo "setup: installing p35p_sfm${extras} (builds the native core)"
.venv/bin/python -m pip install -q ".${extras}"
