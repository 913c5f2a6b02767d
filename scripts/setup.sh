#!/usr/bin/env bash
# Installs PrefLab into ./.venv on a fresh Debian/Ubuntu machine: the system libraries MuJoCo needs
# for off-screen rendering (Mesa EGL, OSMesa), ffmpeg, and with --test the Chromium the UI tests drive,
# the PostgreSQL the multi-host tests start, and Ray for the runner test.
# Usage: bash scripts/setup.sh [--test]
set -euo pipefail
cd "$(dirname "$0")/.."

pkgs=(libegl1 libgl1 libgl1-mesa-dri libegl-mesa0 libosmesa6 ffmpeg)
extras=""
if [[ "${1:-}" == "--test" ]]; then
  pkgs+=(chromium fonts-liberation postgresql)
  extras="[test,ray]"  # CI runs one small sweep on a real local Ray
fi

missing=()
for p in "${pkgs[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if ((${#missing[@]})); then
  echo "setup: installing system packages: ${missing[*]}"
  as_root=""
  [[ $(id -u) -eq 0 ]] || as_root="sudo"
  $as_root apt-get update -q
  DEBIAN_FRONTEND=noninteractive $as_root apt-get install -y -q --no-install-recommends "${missing[@]}"
fi

[[ -x .venv/bin/python ]] || python3 -m venv .venv
# constraints.txt pins the tested versions; its torch pin takes the CPU wheel where one is served.
.venv/bin/python -m pip install -q --disable-pip-version-check -c constraints.txt -e ".${extras}"
echo "setup: done (.venv)"
