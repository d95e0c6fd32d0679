"""SLEEP as on the chip (docs/vuno.md, "Sleep and the run step"): idle mode stops only the CPU, Timer1 counts
on and its interrupt wakes the core 4 cycles later than it interrupts a running one; SLEEP with SE clear is
a no-op; the sleeping core's cycles are skipped, not simulated, and the run step that executes many
instructions per call gives the same cycles as stepping one instruction at a time (--check-stack). The
stack figures of the SP write hooks equal those of SP looked at after every instruction."""
from hil_sim.vuno import VirtualUno, symbol_address


def _sleep_run(elf, extra=()):
    with VirtualUno(elf, extra_args=extra) as uno:
        uno.run_cycles(40_000)
        lat = list(uno.peek(symbol_address(elf, "lat"), 24))
        passes = int.from_bytes(uno.peek(symbol_address(elf, "passes_se_clear"), 2), "little")
        return lat, passes, uno.profile()


def test_idle_sleep_wakes_four_cycles_later(firmware):
    elf = firmware("sleep_wake")
    lat, passes, prof = _sleep_run(elf)
    awake, asleep, se_clear = lat[:8], lat[8:16], lat[16:]
    # awake in one-cycle nops the interrupt is taken right after the match's cycle; asleep the same + 4
    # (datasheet "Interrupt Response Time": 4 cycles more from sleep, no start-up time from idle)
    assert min(awake) == max(awake)
    assert asleep == [awake[0] + 4] * 8, lat
    # SE clear: SLEEP is a no-op, the loop ran hundreds of times between the 8 interrupts and never slept
    assert passes > 300 and min(se_clear) == awake[0]
    # the 8 sleeps of phase 2 took most of its 8,000 cycles; Timer1 counted through them (8 interrupts)
    assert 7000 < prof["sleep_cycles"] < 8000
    # stepping one instruction per run step (--check-stack) gives the same cycles everywhere
    lat1, passes1, prof1 = _sleep_run(elf, ("--check-stack",))
    assert (lat1, passes1, prof1["sleep_cycles"]) == (lat, passes, prof["sleep_cycles"])
    assert prof1["stack_check"] == {k: prof1["stack"][k] for k in ("used", "main_used", "isr_max")}


def test_stack_hooks_agree_with_per_instruction_tracking(firmware):
    """The deepest frame, the interrupt's depth and the bound: from the SPL/SPH write hooks (stack) and from
    SP after every instruction (stack_check), in the same run."""
    elf = firmware("stack")
    with VirtualUno(elf, extra_args=("--check-stack",)) as uno:
        uno.run_cycles(200_000)
        p = uno.profile()
    s, c = p["stack"], p["stack_check"]
    assert c == {k: s[k] for k in ("used", "main_used", "isr_max")}
    assert s["isr_max"] > 2 and s["used"] > 200
