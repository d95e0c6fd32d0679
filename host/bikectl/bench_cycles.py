"""Cycle counts of the firmware core on the simulated ATmega328P (Debian's simavr), fixed vs float.

Builds firmware/bench/bench.cpp with the core and the float twin (avr-g++ -Os), runs it on
``simavr -m atmega328p -f 16000000`` and parses its "cycles <stage> <fixed> <float>" lines. The
counts come from Timer1 at prescaler 1 minus the cost of an empty measurement, worst case over a
400-step run (the first step, which seeds the filter and computes the constants cached per loop
period, is its own row, control_step_first); they are deterministic.
"""
from __future__ import annotations

import re
import shutil
import subprocess
import tempfile
from pathlib import Path

from .errors import BikectlError

REPO = Path(__file__).resolve().parents[2]
FIRMWARE = REPO / "firmware"
BUDGET_CYCLES = 4000
# The steps the budget holds for: the paper's controller (outer tick, the others, the first, all 9 rules firing)
# and our low-speed extension (with the default memberships and with all 9 rules firing)
BUDGET_STAGES = ("control_step", "control_step_inner", "control_step_first", "control_step_all_rules",
                 "control_step_lowspeed", "control_step_lowspeed_all_rules")
_ANSI = re.compile(r"\x1b\[[0-9;]*m")


def _need(tool: str) -> str:
    path = shutil.which(tool)
    if path is None:
        raise BikectlError(f"{tool} not found: install Debian's gcc-avr/avr-libc and simavr (scripts/setup.sh)")
    return path


def build_avr(program: str, out_dir: Path, extra_sources: list[Path] | None = None) -> Path:
    """Compile firmware/bench/<program>.cpp with every core file for the ATmega328P; returns the ELF."""
    gxx = _need("avr-g++")
    out_dir.mkdir(parents=True, exist_ok=True)
    elf = out_dir / f"{program}.elf"
    srcs = sorted((FIRMWARE / "core").glob("*.cpp")) + [FIRMWARE / "bench" / f"{program}.cpp"]
    srcs += extra_sources or []
    # unused functions and data (the ctypes API, say) are dropped, as in the PlatformIO firmware build:
    # the benchmark's RAM (2 KB with the float twin) then keeps room for its stack
    cmd = [gxx, "-std=gnu++11", "-mmcu=atmega328p", "-Os", "-Wall", "-ffunction-sections", "-fdata-sections",
           "-Wl,--gc-sections", "-I", str(FIRMWARE / "core"), *map(str, srcs), "-o", str(elf), "-lm"]
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        raise BikectlError(f"avr-g++ failed for {program}:\n{res.stderr}")
    return elf


def run_simavr(elf: Path, timeout: float = 300.0) -> list[str]:
    """Run an ELF that prints on UART0 and ends by sleeping with interrupts off; returns its lines."""
    simavr = _need("simavr")
    try:
        res = subprocess.run([simavr, "-m", "atmega328p", "-f", "16000000", str(elf)],
                             capture_output=True, text=True, timeout=timeout, errors="replace")
    except subprocess.TimeoutExpired as exc:
        raise BikectlError(f"simavr did not finish {elf.name} within {timeout} s") from exc
    lines = []
    for raw in (res.stdout + "\n" + res.stderr).splitlines():
        s = _ANSI.sub("", raw).strip()
        if s.endswith("."):  # simavr's UART console terminates each line with '.'
            s = s[:-1]
        lines.append(s)
    if "done" not in lines:
        raise BikectlError(f"{elf.name} did not report 'done' on simavr:\n" + "\n".join(lines[-20:]))
    return lines


# RAM the benchmark's stack must never have reached (bytes): below it the run's figures are suspect
STACK_MARGIN_MIN = 32


def check_stack_margin(lines: list[str]) -> int:
    """The "stack_margin <bytes>" the benchmark reports; BikectlError if missing or below the minimum."""
    for s in lines:
        parts = s.split()
        if len(parts) == 2 and parts[0] == "stack_margin" and parts[1].isdigit():
            margin = int(parts[1])
            if margin < STACK_MARGIN_MIN:
                raise BikectlError(f"the benchmark's stack came within {margin} B of its data (minimum "
                                   f"{STACK_MARGIN_MIN} B): its figures are unreliable; reduce the RAM of "
                                   "firmware/bench/bench.cpp")
            return margin
    raise BikectlError("the benchmark reported no stack_margin line: rebuild firmware/bench/bench.cpp")


def _run_bench(work_dir: str | Path | None) -> list[str]:
    with tempfile.TemporaryDirectory() as tmp:
        elf = build_avr("bench", Path(work_dir or tmp), [FIRMWARE / "bench" / "float_twin.cpp"])
        lines = run_simavr(elf)
        check_stack_margin(lines)
        # the low-speed extension's rows: their own program (bench.cpp with its float twin fills the flash)
        lines += run_simavr(build_avr("bench_lowspeed", Path(work_dir or tmp)))
    return lines


def measure_cycles(work_dir: str | Path | None = None) -> dict:
    """{stage: {"fixed": cycles, "float": cycles}} including "control_step" (an outer-loop tick)."""
    lines = _run_bench(work_dir)
    out = {}
    for s in lines:
        parts = s.split()
        if len(parts) == 4 and parts[0] == "cycles":
            out[parts[1]] = {"fixed": int(parts[2]), "float": int(parts[3])}
    if "control_step" not in out:
        raise BikectlError("the benchmark printed no control_step figure")
    return out


def measure_step_phases(work_dir: str | Path | None = None, row: str = "phase") -> list[int]:
    """The fixed control step's worst cycles at each step of the outer period (index 0: the outer tick);
    row "phase_lowspeed": the low-speed extension's step with all 9 rules firing."""
    phases = {}
    for s in _run_bench(work_dir):
        parts = s.split()
        if len(parts) == 3 and parts[0] == row:
            phases[int(parts[1])] = int(parts[2])
    if not phases:
        raise BikectlError("the benchmark printed no per-phase figures")
    return [phases[k] for k in sorted(phases)]


def format_table(res: dict) -> str:
    rows = [f"{'stage':<34}{'fixed':>8}{'float':>8}   (cycles at 16 MHz, worst of a 400-step run)"]
    for k, v in res.items():
        # the low-speed extension's rows have no float twin (0): shown as "-"
        rows.append(f"{k:<34}{v['fixed']:>8}{(v['float'] or '-'):>8}")
    # the budget holds for every step: an outer tick's fuzzy work runs on the steps after it; the first
    # step counts too (the bench prepares the loop period as the firmware does), and so does the fuzzy
    # tick's worst case (all 9 rules firing)
    budget_stages = [k for k in BUDGET_STAGES if k in res]
    fx = max(res[k]["fixed"] for k in budget_stages)
    rows.append(f"budget for every control step (fixed): {BUDGET_CYCLES} -> "
                f"{'OK' if fx <= BUDGET_CYCLES else 'OVER'} (worst {fx}, {fx / 16:.0f} us, over "
                f"{', '.join(budget_stages)})")
    variants = {"control_step_compensated": "with the compensated accelerometer roll (speed, IMU height set)",
                "control_step_lowspeed_compensated": "the low-speed extension with the compensated roll (5 km/h)"}
    for stage, what in variants.items():
        if stage in res:
            fc = res[stage]["fixed"]
            rows.append(f"  {what}: {'OK' if fc <= BUDGET_CYCLES else 'OVER'} (worst {fc}, {fc / 16:.0f} us)")
    return "\n".join(rows)
