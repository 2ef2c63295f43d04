#!/usr/bin/env bash
# The LeRobot interop environment, a quick no-op when already done: a venv with lerobot==0.4.4.
# Its own venv because LeRobot pins torch<2.11 and av<16, which the project's .venv cannot share.
# It lives outside the clone (default ~/.cache/pandora/lerobot-0.4.4, or $PANDORA_LEROBOT_VENV) so that
# every clone on a machine shares its ~8 GB; prints the venv's path as its last line.
# Usage: scripts/setup_lerobot.sh
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON="${PYTHON:-python3}"
LEROBOT_VERSION="0.4.4"
VENV="${PANDORA_LEROBOT_VENV:-$HOME/.cache/pandora/lerobot-$LEROBOT_VERSION}"
HASH="$(sha256sum scripts/setup_lerobot.sh | cut -c1-16)"
STAMP="$VENV/.lerobot-setup-$HASH"

if [ -f "$STAMP" ]; then
  echo "$VENV"
  exit 0
fi
if [ ! -x "$VENV/bin/python" ]; then
  echo "setup_lerobot: creating $VENV with $($PYTHON --version)" >&2
  mkdir -p "$(dirname "$VENV")"
  $PYTHON -m venv "$VENV"
fi
PIP="$VENV/bin/python -m pip"
$PIP install -q --upgrade pip 2>&1 | grep -v "^WARNING: Location" >&2 || true
echo "setup_lerobot: pip install lerobot==$LEROBOT_VERSION (several GB, ~10 minutes the first time)" >&2
$PIP install -q "lerobot==$LEROBOT_VERSION" 2>&1 | grep -v "^WARNING: Location" >&2 || true
"$VENV/bin/python" -c "import lerobot.datasets.lerobot_dataset" \
  || { echo "setup_lerobot: lerobot does not import; see the pip output above" >&2; exit 1; }
find "$VENV" -maxdepth 1 -name '.lerobot-setup-*' ! -name ".lerobot-setup-$HASH" -delete
touch "$STAMP"
echo "setup_lerobot: done" >&2
echo "$VENV"
