"""Firmware in the loop: a scenario run with the real firmware as the controller (docs/hil.md).

Per control tick (the firmware's 500 Hz): plant state -> MPU6050 and encoder models (hil_sim.sensors) ->
the firmware -> PWM duty and direction -> H-bridge and DC motor (hil_sim.motor) -> plant step. Commands
(ARM, SET_MODE, PARAM_SET) travel over the same serial link as on the bike.

By what it does:
- `interface`: what every firmware in the loop offers the runner (TickReply, HilError, F_CPU, MOTOR_TOP);
- `link`: the ways to the firmware: `VunoHil` (uno_hil on the virtual UNO, HIL frames in simulated time,
  bit-for-bit deterministic), `VunoPeripherals` (the bike build at register level), `PortHil` (a real UNO on
  a serial port); `open_firmware`, `firmware_elf`;
- `runner`: `run_hil` (boot, parameters, held start, commands, the ticks, the safety outcome),
  `reference_run` (the double loop in motor mode), `firmware_params`, `motor_scenario`;
- `twin`: `TwinHil`, the double-precision FirmwareTwin with the firmware's start-up and safety, behind the
  same interface: the yardstick;
- `statistics`: reply latencies and late ticks (`TickTiming`), `trajectory_distance`, `open_loop_compare`
  (the firmware fed the twin's own sensor words).
"""
from .interface import F_CPU, MOTOR_TOP, HilError, TickReply
from .link import PortHil, VunoHil, VunoPeripherals, firmware_elf, open_firmware
from .runner import CAL_MAX_TICKS, HilResult, firmware_params, motor_scenario, reference_run, run_hil
from .statistics import TickTiming, open_loop_compare, trajectory_distance
from .twin import TwinHil

__all__ = ["F_CPU", "MOTOR_TOP", "CAL_MAX_TICKS", "HilError", "TickReply", "PortHil", "VunoHil", "VunoPeripherals",
           "TwinHil", "HilResult", "TickTiming", "firmware_elf", "open_firmware", "firmware_params", "motor_scenario",
           "reference_run", "run_hil", "open_loop_compare", "trajectory_distance"]
