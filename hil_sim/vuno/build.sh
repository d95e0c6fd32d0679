#!/usr/bin/env bash
# Builds the virtual UNO (build/vuno/vuno) and optiboot (build/vuno/optiboot_atmega328.hex) when their
# sources changed. Idempotent: a stamp holds the hash of the sources and of the compiler command.
set -euo pipefail
HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
ROOT="$(cd "$HERE/../.." && pwd)"
OUT="${VUNO_BUILD_DIR:-$ROOT/build/vuno}"
mkdir -p "$OUT"
CC="${CC:-gcc}"
FLAGS="$(pkg-config --cflags simavr simavrparts 2>/dev/null || echo -I/usr/include/simavr)"
LIBS="$(pkg-config --libs simavr 2>/dev/null || echo -lsimavr) -lelf"
CMD="$CC -std=gnu11 -O2 -Wall -Wextra -Wno-unused-parameter $FLAGS -o $OUT/vuno $HERE/vuno.c $HERE/pty_bridge.c $HERE/mpu6050.c $HERE/profiler.c $HERE/twi.c $HERE/uart_line.c $HERE/eeprom_timing.c $LIBS"
want="$(cat "$HERE"/*.c "$HERE"/*.h | sha256sum | cut -d' ' -f1) $(echo "$CMD" | sha256sum | cut -d' ' -f1)"
if [ -x "$OUT/vuno" ] && [ "$(cat "$OUT/vuno.stamp" 2>/dev/null)" = "$want" ]; then
  echo "vuno: up to date ($OUT/vuno)"
else
  echo "vuno: building $OUT/vuno"
  $CMD
  echo "$want" > "$OUT/vuno.stamp"
fi
"$HERE/optiboot.sh" "$OUT"
