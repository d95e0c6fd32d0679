#!/usr/bin/env bash
# One idempotent set-up for everything the project needs, used by both README commands and by CI.
# Installs what is missing and nothing else, so a second run takes seconds:
#   1. Debian packages (through sudo when not root),
#   2. the project virtual environment (.venv) with the Python packages of pyproject.toml,
#   3. the native helpers that are built from source here (see scripts/build_native.sh).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"

# Debian packages: compilers for the host build of the firmware core, the AVR toolchain and Arduino core
# for the offline PlatformIO build, simavr for the virtual UNO, avrdude for flashing; Tk for the live plot's
# window (bikectl monitor/replay) and Xvfb, the X server the window tests draw on.
DEB_PACKAGES=(
  python3 python3-venv python3-dev gcc g++ make pkg-config
  gcc-avr avr-libc binutils-avr arduino-core-avr avrdude
  simavr libsimavr-dev libsimavrparts1 libsimavr-examples libelf-dev
  python3-tk xvfb
)
missing=()
for p in "${DEB_PACKAGES[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if ((${#missing[@]})); then
  echo "setup: installing Debian packages: ${missing[*]}"
  SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo"
  export DEBIAN_FRONTEND=noninteractive
  $SUDO apt-get update -q
  $SUDO apt-get install -y -q --no-install-recommends "${missing[@]}"
fi

# Python: one virtual environment in the project, the package installed editable with its test extras.
# The stamp holds a hash of pyproject.toml: pip runs again only when the dependencies changed.
PY="${PYTHON:-python3}"
if [ ! -x .venv/bin/python ]; then
  echo "setup: creating .venv"
  "$PY" -m venv .venv
fi
stamp=".venv/.bikectl-installed"
want="$(sha256sum pyproject.toml | cut -d' ' -f1)"
if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
  echo "setup: installing Python packages into .venv"
  .venv/bin/python -m pip install -q --upgrade pip
  .venv/bin/python -m pip install -q -e ".[test]"
  echo "$want" > "$stamp"
fi

# Native parts built from this repository's sources (virtual UNO, offline PlatformIO core, ...).
if [ -x scripts/build_native.sh ]; then
  scripts/build_native.sh
fi
