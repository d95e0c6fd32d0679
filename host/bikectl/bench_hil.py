"""HIL speed benchmark (`bikectl bench hil`): simulated seconds per wall second and per CPU second of one
firmware-in-the-loop run, lockstep, for the HIL frames mode (uno_hil) and the bike build at register level
(--peripherals, uno). Figures, not timed tests (docs/hil.md, "Speed").

Simulated time is the AVR's: the virtual UNO's cycle count at the end of the run / 16 MHz (boot, parameters,
the held start, the run and the after-run frames: everything the firmware lived through). Wall and CPU time
cover the same span, from starting the virtual UNO to its exit (the firmware is built before, untimed). CPU
time is this process's (process_time) plus the vuno child's (getrusage of the waited-for children): the two
run in alternation, one waiting while the other computes, so the pair needs one core, and sim s per CPU s is
the speed on one free core whatever else the machine runs, while sim s per wall s is what this machine gave
at that moment.
"""
from __future__ import annotations

import os
import resource
import time

MODES = ("frames", "peripherals")


def _children_cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def measure_run(mode: str, scenario: str = "case1", controller: str = "critic", elf=None) -> dict:
    """One lockstep run of `scenario` in `mode` ("frames" or "peripherals") with its figures."""
    from hil_sim.hil import F_CPU, VunoHil, VunoPeripherals, firmware_elf, run_hil
    from hil_sim.scenario import get_scenario
    if mode not in MODES:
        raise ValueError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    sc = get_scenario(scenario)
    elf = elf or firmware_elf("uno_hil" if mode == "frames" else "uno")
    c0, p0, w0 = _children_cpu_s(), time.process_time(), time.perf_counter()
    fw = VunoHil(elf) if mode == "frames" else VunoPeripherals(elf)
    try:
        res = run_hil(sc, fw, controller)
        cycles = fw.uno.cycles()
        round_trips = fw.uno.round_trips
    finally:
        fw.close()
    wall, cpu_py, cpu_vuno = time.perf_counter() - w0, time.process_time() - p0, _children_cpu_s() - c0
    sim = cycles / F_CPU
    ticks = cycles / (F_CPU // 500)
    return {"mode": mode, "scenario": sc.name, "controller": controller, "simulated_s": sim, "wall_s": wall,
            "cpu_python_s": cpu_py, "cpu_vuno_s": cpu_vuno, "sim_s_per_wall_s": sim / wall,
            "sim_s_per_cpu_s": sim / (cpu_py + cpu_vuno), "vuno_share": cpu_vuno / (cpu_py + cpu_vuno),
            "python_us_per_tick": cpu_py / ticks * 1e6, "vuno_us_per_tick": cpu_vuno / ticks * 1e6,
            "round_trips_per_tick": round_trips / ticks, "ticks": int(round(ticks)),
            "balanced": bool(res.metrics.balanced)}


def bench_hil(scenario: str = "case1", controller: str = "critic", repeat: int = 1, one_core: bool = True) -> dict:
    """Both modes, `repeat` times each (the best wall figure and the best CPU figure are kept: the machine's
    load only ever slows a run down). one_core: pin this process, and so the vuno it starts, to one CPU."""
    from hil_sim.hil import firmware_elf
    if one_core and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    elfs = {"frames": firmware_elf("uno_hil"), "peripherals": firmware_elf("uno")}
    out = {"scenario": scenario, "controller": controller, "repeat": repeat,
           "cpus": sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
           "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None}
    for mode in MODES:
        runs = [measure_run(mode, scenario, controller, elfs[mode]) for _ in range(max(1, repeat))]
        out[mode] = runs
        out[f"{mode}_sim_s_per_wall_s"] = max(r["sim_s_per_wall_s"] for r in runs)
        out[f"{mode}_sim_s_per_cpu_s"] = max(r["sim_s_per_cpu_s"] for r in runs)
    return out


def format_table(res: dict) -> str:
    lines = [f"HIL lockstep, {res['scenario']} ({res['controller']}), on CPU {res['cpus']}, load average "
             f"{', '.join(f'{x:.1f}' for x in res['load_average'] or [])}",
             f"{'mode':12s} {'sim s':>6s} {'wall s':>7s} {'sim/wall':>9s} {'cpu py':>7s} {'cpu vuno':>9s} "
             f"{'sim/cpu':>8s} {'py us/tick':>10s} {'vuno us/tick':>12s} {'trips/tick':>10s}"]
    for mode in MODES:
        for r in res[mode]:
            lines.append(f"{mode:12s} {r['simulated_s']:6.2f} {r['wall_s']:7.2f} {r['sim_s_per_wall_s']:9.2f} "
                         f"{r['cpu_python_s']:7.2f} {r['cpu_vuno_s']:9.2f} {r['sim_s_per_cpu_s']:8.2f} "
                         f"{r['python_us_per_tick']:10.0f} {r['vuno_us_per_tick']:12.0f} {r['round_trips_per_tick']:10.2f}")
    lines.append(f"frames:      {res['frames_sim_s_per_wall_s']:.2f} simulated s per wall s, "
                 f"{res['frames_sim_s_per_cpu_s']:.2f} per CPU s")
    lines.append(f"peripherals: {res['peripherals_sim_s_per_wall_s']:.2f} simulated s per wall s, "
                 f"{res['peripherals_sim_s_per_cpu_s']:.2f} per CPU s")
    return "\n".join(lines)
