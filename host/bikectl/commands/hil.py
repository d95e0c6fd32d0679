"""`bikectl hil SCENARIO`: run a scenario with the firmware in the loop (docs/hil.md). Thin: hil_sim.hil does it."""
from __future__ import annotations

import json
from pathlib import Path

from ..errors import BikectlError

HELP = ("run a scenario with the firmware in the loop: the virtual UNO (uno_hil build, HIL frames), a real "
        "UNO on --port, or the bike build at register level (--peripherals)")


def register(sub):
    p = sub.add_parser("hil", help=HELP, description=HELP)
    p.add_argument("scenario", help="built-in scenario name (as `bikectl sim`) or a scenario .toml file")
    p.add_argument("--port", help="serial port of a real UNO flashed with uno_hil (default: the virtual UNO)")
    p.add_argument("--controller", choices=("critic", "fis"), default=None,
                   help="critic (adaptation on) or fis (the same firmware with adaptation = 0); default: the scenario's")
    p.add_argument("--peripherals", action="store_true",
                   help="run the bike build (uno) unmodified on the virtual UNO, sensors and motor at register level")
    p.add_argument("--firmware", metavar="ELF", help="firmware ELF to run instead of building uno_hil / uno")
    p.add_argument("--csv", metavar="FILE", help="write the trajectory as CSV (the columns of `bikectl sim`)")
    p.add_argument("--json", action="store_true", help="print the metrics (and the HIL figures) as one JSON object")
    p.add_argument("--plot", metavar="FILE", help="write the figure: critic against the fixed FIS, both on the firmware")
    p.add_argument("--realtime", action="store_true",
                   help="virtual UNO: sensor frames on a fixed 500 Hz grid, replies act when they come (the plant "
                        "sees the firmware's latency); default: lockstep, the reply to a tick acts over that tick")
    p.add_argument("--live", action="store_true", help="show the roll angle live while it runs (needs a display)")
    p.set_defaults(func=run)
    return p


def _run_one(sc, args, controller, live=None):
    from hil_sim.hil import HilError, open_firmware, run_hil
    from hil_sim.vuno import VunoError
    fw = None
    try:
        fw = open_firmware(args.port, args.peripherals, args.firmware)
        return run_hil(sc, fw, controller, on_tick=live, realtime=args.realtime)
    except (HilError, VunoError, ValueError) as exc:
        raise BikectlError(f"scenario {sc.name}: {exc}") from None
    finally:
        if fw is not None:
            fw.close()


def _live_plot():
    """A window with the roll angle, redrawn every 50 ticks; None without a display."""
    from hil_sim.figures import can_show, pyplot
    if not can_show():
        return None, None
    plt = pyplot(True)
    plt.ion()
    fig, ax = plt.subplots(figsize=(8, 3))
    line, = ax.plot([], [], color="tab:blue")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("roll angle (deg)")
    ax.grid(True, alpha=0.3)
    ts, phis = [], []

    def on_tick(t, row):
        ts.append(t)
        phis.append(row["phi_deg"])
        if len(ts) % 50 == 0:
            line.set_data(ts, phis)
            ax.relim()
            ax.autoscale_view()
            plt.pause(0.001)
    return on_tick, fig


def result_json(res) -> dict:
    from .sim import metrics_json
    out = metrics_json(res)
    out["hil"] = {"stats": res.stats, "safety": res.safety}
    return out


def run(args) -> int:
    from .sim import load, print_metrics, print_outputs, save_figure, write_csv
    if args.firmware and not Path(args.firmware).is_file():
        raise BikectlError(f"no firmware at {args.firmware}: build it with `python -m bikectl.build uno_hil`")
    sc = load(args.scenario)
    live, _fig = _live_plot() if args.live else (None, None)
    res = _run_one(sc, args, args.controller, live)
    if args.csv:
        write_csv(res, args.csv)
    if args.plot:
        from hil_sim.figures import comparison_figure
        runs = {res.scenario.controller: res}
        for name in ("critic", "fis"):
            if name not in runs:
                runs[name] = _run_one(sc, args, name)
        save_figure(comparison_figure({k: runs[k] for k in ("critic", "fis")}, f"{sc.name}, firmware in the loop"),
                    args.plot)
    if args.json:
        print(json.dumps(result_json(res)))
    else:
        print_metrics(res)
        print_hil(res)
        print_outputs(args)
    return 0


def print_hil(res) -> None:
    st, sf = res.stats, res.safety
    print(f"  firmware       {st['link']}")
    if "latency_ms_mean" in st:
        print(f"  latency        mean {st['latency_ms_mean']:.2f} ms, max {st['latency_ms_max']:.2f} ms "
              f"(sensor frame in -> actuator frame out); {st['late_ticks']} of {st['ticks']} replies after the 2 ms period"
              + (f", {st['unanswered']} frames never answered" if st.get("unanswered") else ""))
    if "bytes_to_fw_per_tick" in st:
        print(f"  link           {st['bytes_to_fw_per_tick']:.1f} B/tick to the firmware, "
              f"{st['bytes_from_fw_per_tick']:.1f} B/tick back (500000 baud carries 100 B per 2 ms each way)")
    state = "armed" if sf["armed_at_end"] else "disarmed"
    faults = ", ".join(sf["faults"]) or "none"
    off = sf["motor_off_tick"]
    if off is None:
        motor = "balancing, motor on" if sf["armed_at_end"] else "motor on"
    else:
        motor = f"motor off from tick {off} ({off * 2} ms after release)"
    print(f"  safety         {state} at the end, faults: {faults}; {motor}")
    for kind, e in sf.get("expected", {}).items():
        onset = sf["fault_onset_tick"]
        if e["fault"]:
            print(f"  fault {kind:<14} expected {e['fault']} and the motor off within {e['deadline_ticks']} ticks of "
                  f"tick {onset}: {e['why']}")
        else:
            print(f"  fault {kind:<14} {e['why']}")
