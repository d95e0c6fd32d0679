#!/usr/bin/env bash
# Rebuilds optiboot for the ATmega328P from the source in Debian's arduino-core-avr, without the LED
# flashes: the packaged optiboot_atmega328.hex runs past the end of flash and cannot be used, and the
# flashes would only cost boot time. Same flags as the package's Makefile target `atmega328`.
# Usage: optiboot.sh OUTDIR  -> OUTDIR/optiboot_atmega328.hex (496 bytes at 0x7E00)
set -euo pipefail
OUT="${1:?usage: optiboot.sh OUTDIR}"
SRC="${OPTIBOOT_SRC:-/usr/share/arduino/hardware/arduino/avr/bootloaders/optiboot}"
mkdir -p "$OUT"
CMD="avr-gcc -g -Wall -Os -fno-inline-small-functions -fno-split-wide-types -mshort-calls -mmcu=atmega328p \
 -DF_CPU=16000000L -DLED_START_FLASHES=0 -DBAUD_RATE=115200 -I$SRC \
 -Wl,--section-start=.text=0x7e00 -Wl,--section-start=.version=0x7ffe -Wl,--relax -Wl,--gc-sections \
 -nostartfiles -nostdlib -o $OUT/optiboot_atmega328.elf $SRC/optiboot.c"
want="$(cat "$SRC/optiboot.c" "$SRC/boot.h" "$SRC/pin_defs.h" "$SRC/stk500.h" | sha256sum | cut -d' ' -f1) $(echo "$CMD" | sha256sum | cut -d' ' -f1)"
if [ -f "$OUT/optiboot_atmega328.hex" ] && [ "$(cat "$OUT/optiboot.stamp" 2>/dev/null)" = "$want" ]; then
  echo "optiboot: up to date ($OUT/optiboot_atmega328.hex)"
  exit 0
fi
echo "optiboot: building $OUT/optiboot_atmega328.hex from $SRC"
$CMD 2>"$OUT/optiboot.warnings" || { cat "$OUT/optiboot.warnings" >&2; exit 1; }
avr-objcopy -j .text -j .data -j .version --set-section-flags .version=alloc,load -O ihex \
  "$OUT/optiboot_atmega328.elf" "$OUT/optiboot_atmega328.hex.tmp"
# drop the start-address record (type 03): simavr's HEX reader does not know it and says so
grep -v '^:04000003' "$OUT/optiboot_atmega328.hex.tmp" > "$OUT/optiboot_atmega328.hex"
rm -f "$OUT/optiboot_atmega328.hex.tmp"
size=$(avr-size -A "$OUT/optiboot_atmega328.elf" | awk '$1==".text"{print $2}')
echo "optiboot: .text is $size bytes"
if [ "$size" -gt 512 ]; then echo "optiboot: $size bytes do not fit the 512-byte boot section" >&2; exit 1; fi
echo "$want" > "$OUT/optiboot.stamp"
