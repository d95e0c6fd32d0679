#!/usr/bin/env bash
# Builds the project's native parts from its own sources, each step skipped when up to date.
# Each part adds one line here; every step must be idempotent and print what it did.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
.venv/bin/python scripts/pio_offline/prepare.py      # offline PlatformIO core (.pio-core): docs/build.md
hil_sim/vuno/build.sh                                # virtual UNO (build/vuno/vuno) + optiboot: docs/vuno.md
