"""Cycle-exact marked regions, CPU load, stack high-water mark, and the exit codes of the limits."""
import json

import pytest

from hil_sim.vuno import (EXIT_BAD_ACCESS, EXIT_CRASH, EXIT_OK, EXIT_SIM_LIMIT, EXIT_USAGE, EXIT_WALL_LIMIT,
                          VirtualUno, VunoError, binary_path)

pytestmark = pytest.mark.vuno


def test_marked_region_exact_cycles_and_stack(firmware, tmp_path):
    out = tmp_path / "p.json"
    uno = VirtualUno(firmware("regions"), lockstep=False, wall_timeout=30, profile_json=out)
    assert uno.wait(30) == EXIT_OK  # the fixture ends with cli; sleep
    uno.close()
    p = json.loads(out.read_text())
    r3, r4 = p["regions"]["3"], p["regions"]["4"]
    # 10 nop + ldi + 100 x (dec, brne) - 1 for the last brne not taken = 310 cycles, every time
    assert (r3["count"], r3["min"], r3["max"], r3["mean"]) == (3, 310, 310, 310.0)
    assert (r4["count"], r4["min"], r4["max"]) == (3, 0, 0)  # an empty marker pair costs nothing
    # deep() has a 300-byte local array: the painted stack shows at least that much used
    assert 300 <= p["stack"]["used"] < 340
    assert p["stack"]["ramend"] == 0x8FF


def test_cpu_load_and_profile_over_the_channel(firmware):
    with VirtualUno(firmware("spin")) as uno:
        uno.run_cycles(16_000_000 // 10)  # 100 ms: 1 kHz tick -> about 100 control steps
        p = uno.profile()
        r1 = p["regions"]["1"]
        assert 98 <= r1["count"] <= 100
        assert r1["min"] == r1["max"]  # the same float loop every tick
        # the load is region 1's cycles over the cycles since it first opened
        assert p["cpu_load"] == pytest.approx(r1["count"] * r1["mean"] / (p["cycles"] - 16_000), rel=0.03)


def test_profile_reset_windows_the_statistics(firmware):
    """`profile reset`: count, min, max, mean and cpu_load cover only what ran after it (an armed stretch
    without the boot), the stack's high-water mark is kept."""
    with VirtualUno(firmware("spin")) as uno:
        uno.run_cycles(16_000_000 // 10)
        before = uno.profile()
        uno.profile_reset()
        after_reset = uno.profile()
        assert after_reset["regions"]["1"]["count"] == 0 and after_reset["stack"] == before["stack"]
        uno.run_cycles(16_000_000 // 20)  # 50 ms: about 50 ticks
        p = uno.profile()
        r1 = p["regions"]["1"]
        assert 49 <= r1["count"] <= 51
        assert (r1["min"], r1["max"]) == (before["regions"]["1"]["min"], before["regions"]["1"]["max"])
        assert r1["total"] == pytest.approx(r1["count"] * r1["mean"])
        assert p["cpu_load"] == pytest.approx(r1["total"] / (p["cycles"] - after_reset["cycles"]), rel=0.03)
        with pytest.raises(VunoError, match="profile reset"):
            uno.command("profile bogus")


@pytest.mark.parametrize("args,code", [
    (["--max-cycles", "100000"], EXIT_SIM_LIMIT),
    (["--max-seconds", "0.01"], EXIT_SIM_LIMIT),
    (["--wall-timeout", "0.3"], EXIT_WALL_LIMIT),
])
def test_limits_exit_codes(firmware, args, code):
    uno = VirtualUno(firmware("spin"), lockstep=False, extra_args=args)
    assert uno.wait(30) == code
    if "--max-cycles" in args:
        assert "100000 cycles" in uno.stderr  # stops exactly at the limit... or the next instruction
    uno.close()


def test_invalid_memory_access_exit_code(firmware):
    uno = VirtualUno(firmware("badwrite"), lockstep=False, wall_timeout=30)
    assert uno.wait(30) == EXIT_BAD_ACCESS
    assert "invalid memory access" in uno.stderr and "0a00" in uno.stderr
    uno.close()


def test_crash_exit_code_in_lockstep(firmware):
    """Recursive interrupts (an ISR that re-enables them) overflow the stack into the registers."""
    with VirtualUno(firmware("overflow")) as uno:
        step = uno.run_cycles(2_000_000)
        assert step.exit_code in (EXIT_BAD_ACCESS, EXIT_CRASH)


def test_usage_errors(tmp_path):
    import subprocess
    r = subprocess.run([str(binary_path()), str(tmp_path / "missing.elf")], capture_output=True, text=True)
    assert r.returncode == EXIT_USAGE and "cannot read firmware" in r.stderr
    with pytest.raises(VunoError, match="firmware not found"):
        VirtualUno(tmp_path / "missing.elf")
    bad = tmp_path / "bad.hex"
    bad.write_text(":10000000ZZ\n")
    with pytest.raises(VunoError, match="did not start"):
        VirtualUno(bad)


def test_stack_low_water_mark_is_exact(firmware):
    """SP tracked after every instruction: the lowest SP is the one the program saw at its deepest point,
    although the deepest frame is a buffer written only at its top (which fooled the old top-down paint
    scan); the deepest interrupt is measured from its entry; the painted bottom-up scan, the second method,
    sees only what was written, so it reports less, never more."""
    from hil_sim.vuno import symbol_address
    elf = firmware("stack")
    with VirtualUno(elf) as uno:
        uno.run_cycles(200_000)
        got = {n: int.from_bytes(uno.peek(symbol_address(elf, n), 2), "little")
               for n in ("deep_sp", "isr_sp", "wait_sp")}
        s = uno.profile()["stack"]
    assert s["lowest_sp"] == got["deep_sp"]
    assert s["used"] == 0x8FF - got["deep_sp"] and s["main_used"] == s["used"]
    assert s["isr_max"] == got["wait_sp"] - got["isr_sp"] > 2
    assert s["bound_used"] == s["used"] + s["isr_max"]
    assert s["free"] == got["deep_sp"] + 1 - s["painted_from"]
    # the buffer's unwritten bytes (199 of 200) are invisible to the paint
    assert s["painted"]["lowest"] >= got["deep_sp"] + 1 + 190
    assert s["painted"]["used"] <= s["used"] - 190
