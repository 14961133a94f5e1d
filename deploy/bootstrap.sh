#!/usr/bin/env bash
# Set up a development/appliance environment on Debian: apt packages (as root),
# a virtual environment in .venv, and the project installed into it.
#   deploy/bootstrap.sh            runtime + test dependencies
#   deploy/bootstrap.sh --train    also the training extra (Ultralytics + CPU-run torch)
set -euo pipefail
cd "$(dirname "$0")/.."

# chromium + chromium-driver: the display's kiosk browser, and what its tests drive (selenium).
APT_PACKAGES=(libegl1 libgl1 libegl-mesa0 libgl1-mesa-dri libsystemd-dev pkg-config
              libusb-1.0-0 gcc python3-dev python3-venv systemd chromium chromium-driver)
VENV=${VENV:-.venv}
PY=${PYTHON:-python3}
TRAIN=0
[[ "${1:-}" == "--train" ]] && TRAIN=1

missing=()
for p in "${APT_PACKAGES[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
# python3-dev/venv are not needed when the interpreter is not Debian's (pyenv etc.).
if ! "$PY" -c 'import sys; sys.exit(sys.prefix.startswith("/usr"))'; then
  missing=("${missing[@]/python3-dev}"); missing=("${missing[@]/python3-venv}")
fi
read -r -a missing <<< "${missing[*]:-}"
if ((${#missing[@]})); then
  if [[ $(id -u) == 0 ]]; then
    echo "bootstrap: installing apt packages: ${missing[*]}"
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq
    apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
  else
    echo "bootstrap: missing apt packages: ${missing[*]}" >&2
    echo "bootstrap: install them with: sudo apt-get install ${missing[*]}" >&2
    exit 1
  fi
fi

if [[ ! -x "$VENV/bin/python" ]]; then
  echo "bootstrap: creating $VENV"
  "$PY" -m venv "$VENV"
fi
stamp="$VENV/.installed-$(cat pyproject.toml requirements.lock | sha256sum | cut -c1-16)-$TRAIN"
if [[ ! -e "$stamp" ]]; then
  "$VENV/bin/pip" install -q --upgrade pip
  if ((TRAIN)); then
    # torch first and pinned: an unpinned torch makes pip pull a several-GB CUDA stack.
    "$VENV/bin/pip" install -q "torch==2.14.1" "torchvision==0.29.1"
    # the training extra is not in the lock (torch is pinned above, Ultralytics by pyproject)
    "$VENV/bin/pip" install -q -c requirements.lock -e ".[test,train]"
  else
    "$VENV/bin/pip" install -q -c requirements.lock -e ".[test]"
  fi
  rm -f "$VENV"/.installed-*; touch "$stamp"
fi
echo "bootstrap: ready ($VENV)"
