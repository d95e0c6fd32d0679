"""The reference bench loop (FirmwareTwin, DC motor, MPU6050 and encoder models) at the bike build's 1 kHz
default against the HIL's 500 Hz: the same ride must settle as fast and the motor must not chatter more than
a little. The steering PID's derivative spans 2 ms at both rates (hil_sim/control/pid.py). Measured on this
ride after the first second (critic / FIS): with the 2 ms window, 1 kHz 0.46 / 0.42 RMS duty (8 % of it at full
duty) against 0.36 / 0.35 (4 %) at 500 Hz; with a one-period derivative the 1 kHz loop ran 0.78 / 0.69 RMS duty
(39 % / 23 % at full duty), and with the virtual bike's 1 ms actuation delay it settled in 1.6 s instead of
0.5 s (docs/controllers.md, "The steering PID's derivative window")."""
from dataclasses import replace

import numpy as np
import pytest

from hil_sim.loop import ControllerConfig, run_scenario
from hil_sim.scenario import BUILTIN

# 10 km/h from -10 deg: the vbike acceptance test's ride (tests/hil/test_vbike_acceptance.py TILT10)
TILT10 = replace(BUILTIN["bench1"], name="tilt10", phi0_deg=-10.0, duration_s=6.0, settling_band_deg=0.5)


def ride(controller, loop_period_s):
    r = run_scenario(TILT10, controller, ControllerConfig(loop_period_s=loop_period_s))
    t, duty = r.trajectory["t_s"], r.trajectory["duty"]
    late = t > 1.0  # after the recovery, which saturates the motor at either rate
    return (r.metrics, float(np.sqrt(np.mean(duty[late] ** 2))), float(np.mean(np.abs(duty[late]) > 0.99)))


@pytest.mark.parametrize("controller", ["critic", "fis"])
def test_the_1_khz_loop_rides_as_the_500_hz_loop(controller):
    (m_fast, rms_fast, full_fast), (m_slow, rms_slow, full_slow) = ride(controller, 0.001), ride(controller, 0.002)
    print(f"\n{controller} 1 kHz: settles {m_fast.settling_time_s} s, RMS {m_fast.rms_error_deg:.3f} deg, motor RMS "
          f"{rms_fast:.3f}, full duty {full_fast:.2f}\n{controller} 500 Hz: settles {m_slow.settling_time_s} s, RMS "
          f"{m_slow.rms_error_deg:.3f} deg, motor RMS {rms_slow:.3f}, full duty {full_slow:.2f}")
    assert m_fast.balanced and m_slow.balanced
    assert m_fast.settling_time_s <= m_slow.settling_time_s + 0.1
    assert m_fast.rms_error_deg <= m_slow.rms_error_deg + 0.1
    assert rms_fast <= rms_slow + 0.15
    assert full_fast <= 0.15
