#!/usr/bin/env bash
# Idempotent set-up: Debian packages (when root), a venv, the pinned pip packages.
set -euo pipefail
PY=${1:-python3}
VENV=${2:-.venv}

# open3d needs libusb at import time.
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  if [ "$(id -u)" = 0 ]; then
    echo "[setup] installing Debian package libusb-1.0-0"
    (apt-get update -qq && apt-get install -y -qq libusb-1.0-0) >/dev/null
  else
    echo "[setup] ERROR: open3d needs the Debian package libusb-1.0-0." >&2
    echo "        Run: sudo apt-get install libusb-1.0-0   (then re-run make)" >&2
    exit 1
  fi
fi

if [ ! -x "$VENV/bin/python" ]; then
  echo "[setup] creating $VENV"
  "$PY" -m venv "$VENV"
  "$VENV/bin/pip" install -q --upgrade pip
fi
# torch first and pinned: an unpinned resolve would pull a multi-GB CUDA build.
"$VENV/bin/pip" install -q "torch==2.13.0"
# constraints.txt pins every dependency to the versions the committed data was made with.
"$VENV/bin/pip" install -q -c constraints.txt -e ".[dev,ray]"
"$VENV/bin/pip" freeze > "$VENV/bidex-versions.txt"
echo "[setup] done; versions recorded in $VENV/bidex-versions.txt"
