"""`bikectl vuno`: run a firmware on the virtual UNO (simavr) behind a pseudo-terminal."""


def register(subparsers):
    p = subparsers.add_parser(
        "vuno", help="run firmware on the virtual UNO (simulated ATmega328P) behind a pty; prints the port path",
        description="Runs FIRMWARE (ELF or HEX) on a simulated ATmega328P at 16 MHz. UART0 is a pseudo-terminal "
                    "(its path is printed); opening it resets the AVR as DTR resets a UNO (unless the last client "
                    "closed it with HUPCL cleared, as bikectl does). Ctrl-C ends the run "
                    "(flash/EEPROM files and the profile are written). See docs/vuno.md.")
    p.add_argument("--firmware", help="ELF or Intel HEX to run (optional with --bootloader or --flash-file)")
    p.add_argument("--bootloader", action="store_true",
                   help="boot into optiboot at 0x7E00 as a real UNO does, so avrdude / bikectl flash can program it")
    p.add_argument("--pty", help="also make this path a symlink to the pseudo-terminal")
    p.add_argument("--flash-file", help="persist the flash in this file across runs")
    p.add_argument("--eeprom-file", help="persist the EEPROM in this file across runs")
    p.add_argument("--max-seconds", type=float, help="stop after this much simulated time (exit code 3)")
    p.add_argument("--wall-timeout", type=float, help="stop after this much wall time (exit code 4)")
    p.add_argument("--profile-json", help="write region timings, CPU load and stack high-water mark here at exit")
    p.add_argument("--realtime", action="store_true", help="pace simulated time to the wall clock")
    p.add_argument("--bench", action="store_true",
                   help="instead of serving the port: measure simulated seconds per wall second for --firmware")
    p.add_argument("--bench-seconds", type=float, default=5.0, help="simulated seconds per benchmark run (default 5)")
    p.set_defaults(func=run)


def run(args) -> int:
    import sys

    from bikectl.errors import BikectlError
    from hil_sim import vuno

    try:
        if args.bench:
            if not args.firmware:
                raise BikectlError("--bench needs --firmware")
            free = vuno.bench(args.firmware, args.bench_seconds)
            lock = vuno.bench_lockstep(args.firmware, min(args.bench_seconds, 2.0))
            print(f"free-running: {free['simulated_s']:.2f} s simulated in {free['wall_s']:.2f} s wall "
                  f"= {free['ratio']:.2f} simulated s per wall s ({free['cpu_ratio']:.2f} per CPU s)")
            print(f"lockstep (1 ms steps, IMU + encoder each step): {lock['simulated_s']:.2f} s in "
                  f"{lock['wall_s']:.2f} s = {lock['ratio']:.2f} simulated s per wall s "
                  f"({lock['cpu_ratio']:.2f} per CPU s, both processes)")
            return 0
        uno = vuno.VirtualUno(args.firmware, bootloader=args.bootloader, pty=args.pty, flash_file=args.flash_file,
                              eeprom_file=args.eeprom_file, lockstep=False, realtime=args.realtime,
                              max_seconds=args.max_seconds, wall_timeout=args.wall_timeout,
                              profile_json=args.profile_json)
    except vuno.VunoError as exc:
        raise BikectlError(str(exc)) from exc
    print(args.pty or uno.port, flush=True)
    try:
        rc = uno.wait()
    except KeyboardInterrupt:
        rc = uno.close()
    else:
        uno.close()
    err = uno.stderr.strip()
    if err:
        print(err, file=sys.stderr)
    if rc not in (vuno.EXIT_OK,):
        print(f"bikectl vuno: exit {rc}: {vuno.EXIT_MEANING.get(rc, 'unknown')}", file=sys.stderr)
    return rc
