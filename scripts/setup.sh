#!/usr/bin/env bash
# Set up animaface from nothing on Debian/Ubuntu, idempotently: system packages, then a
# virtual environment in .venv with the project installed (editable) and its extras.
#   scripts/setup.sh            runtime only
#   scripts/setup.sh dev        runtime + test tools
#   scripts/setup.sh dev,train  + torch (large: about 5 GB)
set -euo pipefail
cd "$(dirname "$0")/.."
extras="${1:-}"

# Rendering, audio I/O and video; the speech engines the training corpus is made with; real
# recordings (codec2-examples) to evaluate the model on people; the PWM bridge firmware's toolchain
# and simulator (firmware/: avr-gcc, avr-libc, simavr, and a host C compiler for its tests).
apt_packages=(ffmpeg libegl1 libegl-mesa0 libgl1 libosmesa6 libportaudio2 libsndfile1
              espeak-ng flite festival festvox-kallpc16k festvox-kdlpc16k festvox-rablpc16k festvox-us-slt-hts
              codec2-examples
              make gcc libc6-dev gcc-avr binutils-avr avr-libc simavr libsimavr-dev
              asterisk-core-sounds-en asterisk-core-sounds-en-g722 asterisk-moh-opsound-g722 openttd-opensfx
              asterisk-core-sounds-fr-g722 asterisk-core-sounds-it-g722 asterisk-core-sounds-ru-g722
              asterisk-prompt-fr-armelle asterisk-prompt-es-co asterisk-prompt-it-menardi-gsm sound-theme-freedesktop)
# (the last three lines: Allison's asterisk prompts, real speech for the evaluation; real recorded
# noise: OpenSFX, asterisk music and other languages' prompts for babble, freedesktop's sounds)
# MBROLA voices (diphones of human recordings) live in Debian's contrib/non-free: optional.
mbrola_packages=(mbrola mbrola-us1 mbrola-us2 mbrola-us3 mbrola-en1)
python3 -c 'import ensurepip, venv' 2>/dev/null || apt_packages+=(python3-venv)

missing() {
  for pkg in "$@"; do
    dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || echo "$pkg"
  done
}
sudo_cmd=""
[ "$(id -u)" -eq 0 ] || sudo_cmd="sudo"
export DEBIAN_FRONTEND=noninteractive
need=($(missing "${apt_packages[@]}"))
need_mbrola=($(missing "${mbrola_packages[@]}"))
if [ ${#need[@]} -gt 0 ] || [ ${#need_mbrola[@]} -gt 0 ]; then
  src=/etc/apt/sources.list.d/debian.sources
  if [ ${#need_mbrola[@]} -gt 0 ] && [ -f "$src" ] && grep -q '^Components: main$' "$src"; then
    echo "setup: enabling Debian's contrib and non-free components for the MBROLA voices"
    $sudo_cmd sed -i 's/^Components: main$/Components: main contrib non-free/' "$src"
  fi
  $sudo_cmd apt-get update -qq
  if [ ${#need[@]} -gt 0 ]; then
    echo "setup: installing system packages: ${need[*]}"
    $sudo_cmd apt-get install -y -qq --no-install-recommends "${need[@]}"
  fi
  if [ ${#need_mbrola[@]} -gt 0 ]; then
    echo "setup: installing MBROLA voices: ${need_mbrola[*]}"
    $sudo_cmd apt-get install -y -qq --no-install-recommends "${need_mbrola[@]}" ||
      echo "setup: MBROLA voices are not available from this machine's apt sources; the corpus uses the other engines"
  fi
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
