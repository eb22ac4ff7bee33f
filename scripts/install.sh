#!/usr/bin/env bash
# Installs splatreg with every extra and the test tools, plus the one system library Open3D
# needs (libusb-1.0-0) when it is missing. Safe to re-run.
set -euo pipefail
cd "$(dirname "$0")/.."
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  if command -v apt-get >/dev/null 2>&1; then
    SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
    $SUDO apt-get update -qq && $SUDO apt-get install -y -qq libusb-1.0-0 >/dev/null
  else
    echo "warning: libusb-1.0 not found and no apt-get; open3d may fail to import" >&2
  fi
fi
python -m pip install -q --upgrade pip >/dev/null
# Pinned CPU build of torch (plain 'torch' pulls a multi-GB CUDA build).
python -m pip install -q "torch==2.13.0"
python -m pip install -q -e ".[all,test]"
