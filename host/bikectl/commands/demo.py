"""`bikectl demo`: the main job, the whole story in a few tens of seconds:
1. the reference simulator: the paper's case 1, critic against the fixed FIS, beside the paper's figures;
2. build the HIL firmware (uno_hil), flash it onto the virtual UNO through its bootloader (optiboot + avrdude,
   bikectl.flash), and run case 1 with that firmware in the loop, live plot and metrics.
The figures are shown in a window where there is a display, written as PNG always."""
from __future__ import annotations

import time
from pathlib import Path

from ..errors import BikectlError

HELP = "the paper's case 1 in the reference simulator, then on the firmware flashed onto the virtual UNO (HIL)"


def register(sub):
    p = sub.add_parser("demo", help=HELP, description=HELP)
    p.add_argument("--out", default="out/demo", help="folder for the figures and CSV files (default: out/demo)")
    p.add_argument("--no-show", action="store_true", help="never open a window, only write the PNGs")
    p.add_argument("--no-hil", action="store_true", help="only the reference simulator part")
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    from hil_sim.figures import can_show, comparison_figure, pyplot
    from hil_sim.scenario import BUILTIN

    from .sim import comparison, print_metrics, run_checked

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    sc = BUILTIN["case1"]
    show = can_show() and not args.no_show
    print("== 1. reference simulator: paper case 1 (10 km/h, phi0 = -15 deg) ==")
    runs = comparison(sc, run_checked(sc, "critic"))
    for name, res in runs.items():
        print_metrics(res)
        res.trajectory.write_csv(out / f"case1_{name}.csv")
    fig = comparison_figure(runs, sc.description, interactive=show)
    png = out / "case1.png"
    fig.savefig(png, dpi=120)
    print(f"figure: {png}   trajectories: {out}/case1_<controller>.csv")
    if not args.no_hil:
        hil_part(sc, out, show)
    if show:
        pyplot(True).show()
    return 0


def hil_part(sc, out: Path, show: bool) -> None:
    from bikectl.build import build
    from bikectl.flash import upload_hex
    from hil_sim.figures import comparison_figure
    from hil_sim.hil import HilError, VunoHil, run_hil
    from hil_sim.vuno import VirtualUno, VunoError

    from .hil import _live_plot, print_hil
    from .sim import print_metrics

    print("\n== 2. firmware in the loop: case 1 on the uno_hil firmware, flashed onto the virtual UNO ==")
    t0 = time.monotonic()
    b = build("uno_hil")
    print(f"built   {b.summary()}")
    flash = out / "vuno_flash.bin"
    if flash.exists():
        flash.unlink()
    try:
        with VirtualUno(bootloader=True, flash_file=flash, lockstep=False, wall_timeout=120) as uno:
            up = upload_hex(b.hex, uno.port)
        print(f"flashed {up.bytes_written} bytes through optiboot (avrdude, {up.seconds:.1f} s), "
              f"{up.bytes_verified} verified")
        runs = {}
        for controller in ("critic", "fis"):
            live, _ = _live_plot() if show and controller == "critic" else (None, None)
            fw = VunoHil(flash_file=flash)
            try:
                runs[controller] = run_hil(sc, fw, controller, on_tick=live)
            finally:
                fw.close()
    except (HilError, VunoError) as exc:
        raise BikectlError(f"demo, firmware in the loop: {exc}") from None
    for name, res in runs.items():
        print_metrics(res)
        print_hil(res)
        res.trajectory.write_csv(out / f"case1_hil_{name}.csv")
    fig = comparison_figure(runs, "case 1, uno_hil firmware on the virtual UNO", interactive=show)
    png = out / "case1_hil.png"
    fig.savefig(png, dpi=120)
    print(f"figure: {png}   trajectories: {out}/case1_hil_<controller>.csv   ({time.monotonic() - t0:.1f} s)")
    print("note: in the loop the firmware drives the DC motor and reads the MPU6050 model (the reference's\n"
          "      case 1 uses an ideal torque actuator and the true roll): see docs/hil.md for the comparison.")
