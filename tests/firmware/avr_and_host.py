"""One program built from core sources twice, for the ATmega328P (run on simavr) and for the host: the
bit-for-bit tests of the AVR's asm paths against the portable C compare the two runs' output lines."""
import subprocess
from pathlib import Path

from bikectl import bench_cycles
from hil_sim import fixed_core

CORE = fixed_core.CORE_DIR
BENCH = CORE.parent / "bench"  # avr_io.h: the UART console on the AVR, stdout on the host


def run_on_avr_and_host(tmp_path: Path, program: Path, sources: list[Path], prefixes: tuple[str, ...]):
    """(AVR lines, host lines) of `program` + `sources`, only the lines that start with one of `prefixes`."""
    srcs = [*map(str, sources), str(program)]
    inc = ["-I", str(CORE), "-I", str(BENCH)]
    elf = tmp_path / f"{program.stem}.elf"
    subprocess.run(["avr-g++", "-std=gnu++11", "-mmcu=atmega328p", "-Os", "-Wall", "-Werror", "-ffunction-sections",
                    "-fdata-sections", "-Wl,--gc-sections", *inc, *srcs, "-o", str(elf), "-lm"], check=True)
    avr = [s for s in bench_cycles.run_simavr(elf) if s.startswith(prefixes)]
    exe = tmp_path / f"{program.stem}_host"
    subprocess.run(["g++", "-std=gnu++11", "-O2", "-Wall", "-Werror", *inc, *srcs, "-o", str(exe), "-lm"], check=True)
    out = subprocess.run([str(exe)], capture_output=True, text=True, check=True).stdout
    return avr, [s for s in out.splitlines() if s.startswith(prefixes)]
