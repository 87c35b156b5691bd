#!/usr/bin/env bash
# Set up animaface from nothing on Debian/Ubuntu, idempotently: system packages, then a
# virtual environment in .venv with the project installed (editable) and its extras.
#   scripts/setup.sh            runtime only
#   scripts/setup.sh dev        runtime + test tools
#   scripts/setup.sh dev,train  + torch (large: about 5 GB)
set -euo pipefail
cd "$(dirname "$0")/.."
extras="${1:-}"

apt_packages=(ffmpeg libegl1 libegl-mesa0 libgl1 libosmesa6 libportaudio2 libsndfile1)
python3 -c 'import ensurepip, venv' 2>/dev/null || apt_packages+=(python3-venv)

missing=()
for pkg in "${apt_packages[@]}"; do
  dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || missing+=("$pkg")
done
if [ ${#missing[@]} -gt 0 ]; then
  echo "setup: installing system packages: ${missing[*]}"
  sudo_cmd=""
  [ "$(id -u)" -eq 0 ] || sudo_cmd="sudo"
  export DEBIAN_FRONTEND=noninteractive
  $sudo_cmd apt-get update -qq
  $sudo_cmd apt-get install -y -qq --no-install-recommends "${missing[@]}"
fi

python3 -c 'import sys; sys.exit(sys.version_info < (3, 11))' || {
  echo "setup: animaface needs Python 3.11 or newer; found $(python3 --version)" >&2; exit 1; }
[ -x .venv/bin/python ] || python3 -m venv .venv

# Reinstall only when the project's requirements or the requested extras changed.
stamp=".venv/.animaface-setup"
want="$(sha256sum pyproject.toml | cut -d' ' -f1) extras=${extras}"
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  echo "setup: installing Python packages into .venv${extras:+ (extras: $extras)}"
  .venv/bin/python -m pip install -q --upgrade pip
  .venv/bin/python -m pip install -q -e ".${extras:+[$extras]}"
  echo "$want" > "$stamp"
fi
