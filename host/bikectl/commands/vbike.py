"""`bikectl vbike`: a virtual bike behind a pty for every bikectl command (hil_sim.vbike), or, with --push /
--pick-up / --set-speed / --status, a request to the vbike that serves --pty (bikectl.vbike_control)."""
from __future__ import annotations

import sys

from ..errors import BikectlError

HELP = ("a virtual bike: the bike build on the virtual UNO with the bicycle, motor and sensors at register level, "
        "paced to the wall clock, behind a pty (prints its path); or push / pick up / re-speed a running one")


def register(sub):
    p = sub.add_parser("vbike", help=HELP, description=HELP + ". See docs/vbike.md.")
    p.add_argument("scenario", nargs="?", help="built-in scenario name or scenario .toml (bike, speed, phi0, pushes, "
                   "speed changes; default: the paper's bike upright at 10 km/h)")
    p.add_argument("--pty", metavar="PATH", help="also make PATH a symlink to the port (its control socket: PATH.ctl)")
    p.add_argument("--bootloader", action="store_true", help="optiboot at 0x7E00: `bikectl flash --port` programs it")
    p.add_argument("--flash-file", metavar="F", help="persist the flash in F (a flashed firmware survives a restart)")
    p.add_argument("--eeprom-file", metavar="F", help="persist the EEPROM in F (`params save` survives a restart)")
    p.add_argument("--speed-kmh", type=float, metavar="V", help="forward speed (default: the scenario's)")
    p.add_argument("--firmware", metavar="ELF", help="program this firmware (default: the uno build, built on demand; "
                   "with an existing --flash-file and no --firmware, the flash file's)")
    p.add_argument("--duration", type=float, metavar="S", help="end after S seconds of bike time (default: Ctrl-C)")
    p.add_argument("--steer-stop-deg", type=float, default=60.0, metavar="DEG",
                   help="the fork's mechanical stops either way (default 60)")
    p.add_argument("--csv", metavar="FILE", help="write the bike's true state (plant, not the firmware's estimate) "
                   "at 100 Hz to FILE (a new file)")
    m = p.add_argument_group("wiring and mounting mistakes (for bikectl bringup, docs/bringup.md)")
    m.add_argument("--swap-encoder", action="store_true", help="encoder A and B wires swapped")
    m.add_argument("--reverse-motor", action="store_true", help="motor leads swapped")
    m.add_argument("--imu-yaw-deg", type=float, default=0.0, metavar="DEG", help="IMU board rotated about Z (e.g. 180)")
    m.add_argument("--imu-address", type=lambda s: int(s, 0), default=0x68, metavar="A", help="IMU I2C address (0x69)")
    m.add_argument("--who-am-i", type=lambda s: int(s, 0), default=0x68, metavar="V", help="IMU WHO_AM_I (clone: 0x98)")
    c = p.add_argument_group("a running vbike (the one serving --pty PATH)")
    c.add_argument("--push", type=float, metavar="NM", help="push it: a roll torque, N m, positive to the right")
    c.add_argument("--push-duration", type=float, default=0.2, metavar="S", help="of the push (default 0.2 s)")
    c.add_argument("--pick-up", action="store_true", help="stand it up at its start roll, held until the next ARM")
    c.add_argument("--set-speed", type=float, metavar="KMH", help="change its forward speed")
    c.add_argument("--status", action="store_true", help="print its state as JSON")
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    if args.push is not None or args.pick_up or args.set_speed is not None or args.status:
        return _client(args)
    return _serve(args)


def _client(args) -> int:
    from ..vbike_control import VbikeError, find_vbike, socket_paths
    if not args.pty:
        raise BikectlError("--push / --pick-up / --set-speed / --status talk to a running vbike: give its --pty PATH "
                           "(or its /dev/pts/N)")
    if args.scenario:
        raise BikectlError("a scenario starts a new vbike; --push / --pick-up / --set-speed / --status need none")
    bike = find_vbike(args.pty)
    if bike is None:
        raise BikectlError(f"no virtual bike serves {args.pty} (looked for {', '.join(map(str, socket_paths(args.pty)))}): "
                           f"start one with `bikectl vbike --pty {args.pty}`")
    try:
        if args.pick_up:
            print(bike.pick_up())
        if args.set_speed is not None:
            print(bike.set_speed(args.set_speed))
        if args.push is not None:
            print(bike.push(args.push, args.push_duration))
        if args.status:
            import json
            print(json.dumps(bike.status(), indent=1))
    except VbikeError as e:
        raise BikectlError(str(e)) from None
    return 0


def _serve(args) -> int:
    from hil_sim.scenario import Scenario, ScenarioError, get_scenario
    from hil_sim.vbike import ControlServer, Mistakes, VbikeError, VbikeStopped, VirtualBike
    from hil_sim.vuno import VunoError
    if args.duration is not None and not args.duration > 0:
        raise BikectlError(f"--duration must be > 0 s, got {args.duration}")
    try:
        sc = get_scenario(args.scenario) if args.scenario else Scenario(
            name="upright", description="the paper's bike upright at 10 km/h", speed_kmh=10.0)
    except (ScenarioError, OSError) as e:
        raise BikectlError(str(e)) from None
    if args.pty:
        from ..vbike_control import find_vbike
        if find_vbike(args.pty) is not None:
            raise BikectlError(f"another virtual bike serves {args.pty}: stop it first, or give another --pty "
                               "(--push / --pick-up / --set-speed / --status talk to it)")
    mistakes = Mistakes(swap_encoder=args.swap_encoder, reverse_motor=args.reverse_motor,
                        imu_yaw_deg=args.imu_yaw_deg, imu_address=args.imu_address, who_am_i=args.who_am_i)
    bike = server = None

    def say(text):
        print(f"vbike: {text}", file=sys.stderr, flush=True)
    try:
        bike = VirtualBike(sc, args.firmware, bootloader=args.bootloader, pty=args.pty, flash_file=args.flash_file,
                           eeprom_file=args.eeprom_file, speed_kmh=args.speed_kmh, mistakes=mistakes, on_event=say,
                           csv=args.csv, steer_stop_deg=args.steer_stop_deg)
        server = ControlServer(bike)
        print(args.pty or bike.port, flush=True)
        say(f"{bike.port}" + (f" (-> {args.pty})" if args.pty else "") + f": scenario {sc.name}, "
            f"{bike.speed_kmh:g} km/h, held at {sc.phi0_deg:g} deg until the firmware arms"
            + (f"; mistakes: {', '.join(mistakes.names())}" if mistakes.names() else "")
            + f"; control socket {server.paths[0]}; Ctrl-C ends it")
        if sc.controller_params:
            say("the scenario's [controller_params] do not apply: the firmware's parameters are the bike's "
                "(`bikectl params`)")
        bike.serve(args.duration, server)
    except (KeyboardInterrupt, VbikeStopped):
        # Ctrl-C, or SIGTERM / SIGHUP (bikectl.children raises them as KeyboardInterrupt, once): the normal end
        pass
    except (VbikeError, VunoError) as e:
        raise BikectlError(str(e)) from None
    finally:
        if server is not None:
            server.close()
        if bike is not None:
            bike.close()
            say(bike.summary())
    return 0
