#!/usr/bin/env bash
# One-time set-up, a quick no-op when already done: Debian packages, .venv, pip installs.
# Usage: scripts/setup.sh [extras]   (extras e.g. "dev,depth,scale")
set -euo pipefail
cd "$(dirname "$0")/.."
EXTRAS="${1:-dev}"
PYTHON="${PYTHON:-python3}"
APT_PKGS="portaudio19-dev libfluidsynth3 libegl1 libgl1 libglib2.0-0 libgomp1"
HASH="$(cat pyproject.toml scripts/setup.sh | sha256sum | cut -c1-16)"
STAMP=".venv/.pandora-setup-$HASH-${EXTRAS//,/_}"

if [ -f "$STAMP" ]; then
  exit 0
fi

missing=""
for p in $APT_PKGS; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing="$missing $p"
done
if [ -n "$missing" ]; then
  if [ "$(id -u)" = "0" ]; then
    echo "setup: installing Debian packages:$missing"
    export DEBIAN_FRONTEND=noninteractive
    apt-get install -y -q $missing >/dev/null 2>&1 || { apt-get update -q >/dev/null && apt-get install -y -q $missing >/dev/null; }
  else
    echo "setup: missing Debian packages:$missing" >&2
    echo "setup: run as root once: sudo apt-get install -y$missing" >&2
    exit 1
  fi
fi

if [ ! -x .venv/bin/python ]; then
  echo "setup: creating .venv with $($PYTHON --version)"
  if ! $PYTHON -m venv .venv 2>/dev/null; then
    if [ "$(id -u)" = "0" ]; then apt-get install -y -q python3-venv >/dev/null; $PYTHON -m venv .venv
    else echo "setup: python venv module missing: sudo apt-get install -y python3-venv" >&2; exit 1; fi
  fi
fi
PIP=".venv/bin/python -m pip"
$PIP install -q --upgrade pip 2>&1 | grep -v "^WARNING: Location" || true
# torch first and pinned: an unpinned torch (pulled in by another package) is a multi-GB CUDA build.
echo "setup: pip install torch==2.13.0 and pandora[$EXTRAS] (a minute or two the first time)"
$PIP install -q torch==2.13.0 2>&1 | grep -v "^WARNING: Location" || true
$PIP install -q -e ".[$EXTRAS]" 2>&1 | grep -v "^WARNING: Location" || true
.venv/bin/python -c "import cv2, mediapipe, mujoco, mink, robopianist, torch, pyarrow, typer, av" \
  || { echo "setup: the installed packages do not import; see the pip output above" >&2; exit 1; }
find .venv -maxdepth 1 -name '.pandora-setup-*' ! -name ".pandora-setup-$HASH-*" -delete
touch "$STAMP"
echo "setup: done"
