"""The core on the AVR: every file compiles with avr-g++, and test vectors run on simavr bit-exact
with the host build (catches 16-bit int bugs a 64-bit host hides). Also the sanitizer build."""
import os
import subprocess
import sys
from pathlib import Path

import pytest

from bikectl import bench_cycles
from hil_sim import fixed_core as fc

CORE = fc.CORE_DIR
BENCH = CORE.parent / "bench"


@pytest.mark.parametrize("src", sorted(p.name for p in CORE.glob("*.cpp")))
def test_every_core_file_compiles_for_the_atmega328p(tmp_path, src):
    res = subprocess.run(["avr-g++", "-std=gnu++11", "-mmcu=atmega328p", "-Os", "-Wall", "-Wextra", "-Werror",
                          "-c", str(CORE / src), "-o", str(tmp_path / "x.o")], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr


def _vector_lines(lines):
    return [s for s in lines if s.split(" ")[0] in ("mul", "add", "atan", "mf", "step", "state", "a", "done")]


@pytest.mark.vuno
def test_vectors_on_simavr_match_host(tmp_path):
    elf = bench_cycles.build_avr("vectors", tmp_path)
    avr = _vector_lines(bench_cycles.run_simavr(elf))
    host_exe = tmp_path / "vectors_host"
    subprocess.run(["g++", "-std=gnu++11", "-O2", "-I", str(CORE), *map(str, sorted(CORE.glob("*.cpp"))),
                    str(BENCH / "vectors.cpp"), "-o", str(host_exe)], check=True)
    host = subprocess.run([str(host_exe)], capture_output=True, text=True, check=True).stdout.splitlines()
    assert len(host) > 2000
    assert avr == host


def test_sanitizer_build_runs_the_vectors_clean(tmp_path):
    exe = tmp_path / "vectors_asan"
    subprocess.run(["g++", "-std=gnu++11", "-O1", "-g", "-fsanitize=undefined,address", "-fno-sanitize-recover=all",
                    "-I", str(CORE), *map(str, sorted(CORE.glob("*.cpp"))), str(BENCH / "vectors.cpp"),
                    "-o", str(exe)], check=True)
    res = subprocess.run([str(exe)], capture_output=True, text=True)
    assert res.returncode == 0 and "runtime error" not in res.stderr and "AddressSanitizer" not in res.stderr, \
        res.stderr[-3000:]
    assert res.stdout.strip().endswith("done")


def test_sanitizer_build_of_the_library_under_the_reference_tests(tmp_path):
    # the ctypes library built with ASan/UBSan, driven by a step-by-step comparison in a subprocess
    lib = fc.build_library(tmp_path, sanitize=True)
    asan = subprocess.run(["g++", "-print-file-name=libasan.so"], capture_output=True, text=True).stdout.strip()
    code = (
        "import math, numpy as np\n"
        "from hil_sim import fixed_core as fc\n"
        "from hil_sim.control.fuzzy import CriticNeuroFuzzy\n"
        f"lib = fc.load_library({str(lib)!r})\n"
        "core = fc.FixedCore(lib=lib); f = fc.FixedFuzzy(lib=lib); r = CriticNeuroFuzzy()\n"
        "for k in range(3000): core.step(int(3000*math.sin(k/100)), 16000, (k*37)%4000-2000, k%90-45, 1000)\n"
        "for phi in np.linspace(-0.3, 0.3, 200): assert abs(f.step(0, phi) - r.step(0, phi)) < 6e-4\n"
        "for x in (2**31-1, -2**31): lib.fxc_mul(x, x, 1); lib.fxc_add(x, x); lib.fxc_atan2_deg(x, x)\n"
        "print('clean')\n")
    env = dict(os.environ, LD_PRELOAD=asan, ASAN_OPTIONS="detect_leaks=0",
               UBSAN_OPTIONS="halt_on_error=1:print_stacktrace=1",
               PYTHONPATH=os.pathsep.join([str(CORE.parents[1] / "host"), str(CORE.parents[1])]))
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert res.returncode == 0 and "clean" in res.stdout, res.stderr[-3000:]
