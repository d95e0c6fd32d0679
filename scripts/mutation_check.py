#!/usr/bin/env python3
"""Our own mutation check: plants small, realistic bugs, one at a time, in a copy of this checkout, runs the
tests that are meant to catch each, and fails if any bug survives (docs/firmware.md, "Mutation check").

    .venv/bin/python scripts/mutation_check.py              # every mutant (about 10 min on 2 cores)
    .venv/bin/python scripts/mutation_check.py --list       # names, files, the tests that must fail
    .venv/bin/python scripts/mutation_check.py stale_late fall_motor_late
    .venv/bin/python scripts/mutation_check.py --baseline   # first: the same tests pass unmutated

Each mutant is exact text replaced in the copy: when the code it names has changed, the check says so
(update the mutant, never delete it quietly). The copy reuses this checkout's venv (PYTHONPATH puts the
copy first), PlatformIO core and virtual UNO build; nothing in this checkout is changed.
"""
from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import List, Tuple

REPO = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Mutant:
    name: str
    why: str
    edits: Tuple[Tuple[str, str, str], ...]   # (file, old text, new text)
    tests: Tuple[str, ...]                     # pytest arguments: files and -k selections


MUTANTS: List[Mutant] = [
    Mutant("eeprom_range", "a CRC-valid image is taken without the range check of its values (all or nothing)",
           (("firmware/src/params.cpp", "good = proto_param_check(i, v[i], false) == 0;",
             "good = true || proto_param_check(i, v[i], false) == 0;"),),
           ("tests/firmware/test_firmware_params.py", "-k", "refused_whole and pid_kp")),
    Mutant("crc_header_only", "the image's CRC covers the header only: a reset mid-save boots a mix of values",
           (("firmware/src/params.cpp", "    return proto_crc16((const uint8_t*)vals, 4 * PROTO_PARAM_COUNT, crc);",
             "    (void)vals;\n    return crc;"),),
           ("tests/firmware/test_firmware_params.py", "-k", "reset_during")),
    Mutant("stale_late", "IMU_STALE one tick late (>= made >)",
           (("firmware/src/sensor.cpp", "if (same_ticks >= stale_ticks) {", "if (same_ticks > stale_ticks) {"),),
           ("tests/firmware/test_firmware_bike.py", "-k", "tick_of_the_fault")),
    Mutant("fall_motor_late", "FALL latched, but the motor still driven in the tick that finds it",
           (("firmware/src/tick.cpp", "    if (safety.armed) {\n        int32_t a = ctl.phi < 0 ? -ctl.phi : ctl.phi;",
             "    bool armed_before = safety.armed;\n    if (safety.armed) {\n        int32_t a = ctl.phi < 0 ? -ctl.phi : ctl.phi;"),
            ("firmware/src/tick.cpp", "    bool run = safety.armed && sensor::ok()", "    bool run = armed_before && sensor::ok()")),
           ("tests/hil/test_hil.py", "-k", "ends_safe and push_fall")),
    Mutant("add_wraps", "the host build's saturating add wraps instead",
           (("firmware/core/fixed.h", "    if (__builtin_add_overflow(a, b, &r)) return a < 0 ? INT32_MIN : INT32_MAX;\n    return r;",
             "    (void)__builtin_add_overflow(a, b, &r);\n    return r;"),),
           ("tests/firmware/test_core_kalman.py", "-k", "saturat or add")),
    Mutant("critic_current_e", "the critic's update (eq 20-24) with the current e, de instead of the previous ones",
           (("hil_sim/control/fuzzy.py", "        x_prev = np.array([1.0, self._e, self._de])",
             "        x_prev = np.array([1.0, e, de])"),),
           ("tests/hil_sim/test_results.py", "-k", "pinned and case1")),
    Mutant("crc_not_counted", "a frame with a bad CRC is dropped without being counted",
           (("firmware/src/proto/link.cpp", "        c_.crc_errors++;", "        ;"),),
           ("tests/firmware/test_link_fuzz.py", "-k", "whole_command_path and uno-1")),
    Mutant("finite_by_compare", "finite as a compare against 3.4e38: FLT_MAX called NOT_FINITE",
           (("firmware/src/proto/link.cpp", "    return (u & 0x7F800000UL) != 0x7F800000UL;",
             "    return value == value && value < 3.4e38f && value > -3.4e38f;"),),
           ("tests/firmware/test_firmware_limits.py", "-k", "ieee")),
    Mutant("set_mode_unchecked", "SET_MODE takes any finite ref_deg in BALANCE (a huge one: an unwritten integer)",
           (("firmware/src/reference.cpp",
             "    if ((err = field_error(c.ref_deg, PROTO_MIN_COMMAND_REF_DEG, PROTO_MAX_COMMAND_REF_DEG))) { *detail = 3; return err; }",
             "    if (!proto_finite(c.ref_deg)) { *detail = 3; return PROTO_ERROR_NOT_FINITE; }"),),
           ("tests/firmware/test_firmware_limits.py", "-k", "refuses_a_field and BALANCE")),
    Mutant("stack_untracked", "the vuno's profiler stops tracking SP (the old top-down paint scan's blindness)",
           (("hil_sim/vuno/profiler.h", "\tif (sp < p->min_sp) {", "\tif (0 && sp < p->min_sp) {"),),
           ("tests/hil_sim/vuno/test_vuno_profile_limits.py", "-k", "low_water")),
    Mutant("orphans", "SIGTERM ends bikectl at once and its children are not tied to it",
           (("host/bikectl/cli.py", "        with children.command_scope():",
             "        with __import__('contextlib').nullcontext():"),
            ("host/bikectl/children.py", 'threading.active_count() == 1:', 'threading.active_count() == -1:')),
           ("tests/host/test_children.py", "-k", "flash_leaves")),
]
# Equivalent mutants, listed so that nobody plants them expecting a failure: no test can tell them apart.
EQUIVALENT = {
    "crc_first": "params.cpp writing the CRC before the values: with the CRC over header and values, every reset "
                 "point leaves a mismatch either way (DEFAULTS_CORRUPT), so a reset test cannot see the order; "
                 "test_a_reset_during_param_save_never_boots_a_mix checks the property the order serves.",
}


def copy_checkout(dest: Path) -> None:
    """The working tree's files (tracked and new, not ignored) and the built virtual UNO."""
    files = subprocess.run(["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=REPO, check=True,
                           capture_output=True).stdout.split(b"\0")
    for f in files:
        if not f:
            continue
        src = REPO / os.fsdecode(f)
        if src.is_file():
            out = dest / os.fsdecode(f)
            out.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, out)
    if (REPO / "build" / "vuno").is_dir():
        shutil.copytree(REPO / "build" / "vuno", dest / "build" / "vuno", dirs_exist_ok=True)


def apply(m: Mutant, root: Path) -> None:
    for rel, old, new in m.edits:
        p = root / rel
        text = p.read_text()
        if text.count(old) != 1:
            raise SystemExit(f"mutant {m.name}: {rel} no longer holds the text it replaces "
                             f"({text.count(old)} matches): update the mutant in scripts/mutation_check.py")
        p.write_text(text.replace(old, new))


def run_tests(m: Mutant, root: Path) -> Tuple[int, str]:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(root / "host"), str(root)]),
               BIKECTL_PIO_CORE_DIR=str(REPO / ".pio-core"), PYTHONDONTWRITEBYTECODE="1")
    env.pop("VUNO_BIN", None)
    env.pop("VUNO_BUILD_DIR", None)
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", *m.tests],
                       cwd=root, env=env, capture_output=True, text=True)
    return r.returncode, (r.stdout + r.stderr)[-1500:]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="plant each bug in a copy and check that a test fails")
    ap.add_argument("names", nargs="*", help="mutants to run (default: all)")
    ap.add_argument("--list", action="store_true", help="list the mutants and stop")
    ap.add_argument("--baseline", action="store_true", help="first run each mutant's tests on the unmutated copy")
    ap.add_argument("--keep", action="store_true", help="keep the copies (their paths are printed)")
    a = ap.parse_args(argv)
    chosen = [m for m in MUTANTS if not a.names or m.name in a.names]
    unknown = set(a.names) - {m.name for m in MUTANTS}
    if unknown:
        raise SystemExit(f"unknown mutants {sorted(unknown)}; known: {', '.join(m.name for m in MUTANTS)}")
    if a.list:
        for m in MUTANTS:
            print(f"{m.name}: {m.why}\n    in {', '.join(sorted({e[0] for e in m.edits}))}; must fail: "
                  f"pytest {' '.join(m.tests)}")
        for name, why in EQUIVALENT.items():
            print(f"{name} (equivalent, not planted): {why}")
        return 0
    survived = []
    for m in chosen:
        tmp = Path(tempfile.mkdtemp(prefix=f"mutant-{m.name}-"))
        t0 = time.monotonic()
        try:
            copy_checkout(tmp)
            if a.baseline:
                rc, out = run_tests(m, tmp)
                if rc != 0:
                    print(f"{m.name}: BASELINE FAILS (the tests fail without the bug):\n{out}")
                    survived.append(m.name)
                    continue
            apply(m, tmp)
            rc, out = run_tests(m, tmp)
            caught = rc == 1 and ("failed" in out or "FAILED" in out)
            print(f"{m.name}: {'caught' if caught else 'SURVIVED'} ({time.monotonic() - t0:.0f} s) - {m.why}",
                  flush=True)
            if not caught:
                survived.append(m.name)
                print(out)
        finally:
            if a.keep:
                print(f"  copy kept at {tmp}")
            else:
                shutil.rmtree(tmp, ignore_errors=True)
    if survived:
        print(f"{len(survived)} of {len(chosen)} mutants survived: {', '.join(survived)}")
        return 1
    print(f"all {len(chosen)} mutants caught")
    return 0


if __name__ == "__main__":
    sys.exit(main())
