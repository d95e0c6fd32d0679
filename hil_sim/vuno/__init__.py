"""The virtual UNO: the real firmware binary on simavr's ATmega328P (see docs/vuno.md)."""
from .runner import (EXIT_BAD_ACCESS, EXIT_CRASH, EXIT_MEANING, EXIT_OK, EXIT_SIM_LIMIT, EXIT_USAGE,
                     EXIT_WALL_LIMIT, F_CPU, Step, VirtualUno, VunoError, bench, bench_lockstep,
                     binary_path, bootloader_path, symbol_address)

__all__ = ["VirtualUno", "VunoError", "Step", "bench", "bench_lockstep", "binary_path", "bootloader_path",
           "symbol_address", "F_CPU", "EXIT_OK", "EXIT_USAGE", "EXIT_SIM_LIMIT", "EXIT_WALL_LIMIT",
           "EXIT_CRASH", "EXIT_BAD_ACCESS", "EXIT_MEANING"]
