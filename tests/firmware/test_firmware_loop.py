"""The bike build's control loop at its default 1 kHz, measured on the virtual UNO (cycle-exact): armed in
BALANCE with TELEMETRY at 500 Hz, the compensated accelerometer roll and the critic adapting (the bike's
roll swinging +-3 deg), the issue's targets: CPU load <= 60 %, longest tick <= 80 % of the period, no
overrun. Two views of the same stretch must agree: the vuno's region profile (GPIOR0 markers, windowed
with `profile reset`) and the firmware's own overrun counter and loop_load_pct (its Timer2 stamps).

The benchmark behind it (60 s, the figures in docs/firmware.md):
    python tests/firmware/firmware_vuno.py --rate 1000 --telemetry-hz 500 --compensated --wobble 3 --seconds 60
"""
import pytest

from firmware_vuno import (TARGET_CPU_LOAD, TARGET_LONGEST_TICK, TARGET_OVERRUNS, armed_profile,
                           build_firmware, meets_targets)

pytestmark = pytest.mark.vuno

SECONDS = 5.0


@pytest.fixture(scope="module")
def profile_1khz(tmp_path_factory):
    fw = build_firmware("uno", tmp_path_factory.mktemp("loop"))
    return armed_profile(fw.elf, SECONDS, loop_rate_hz=1000, telemetry_hz=500, compensated=True, wobble_deg=3.0)


def test_1khz_meets_its_targets(profile_1khz):
    p = profile_1khz
    assert p["armed"] and p["adapting"], "armed and adapting over the whole stretch"
    r = p["regions"]
    period_ticks = int(SECONDS * 1000)
    assert abs(r[1]["count"] - period_ticks) <= 2           # one tick per period: none missed
    assert p["cpu_load"] <= TARGET_CPU_LOAD, meets_targets(p)
    assert r[1]["max"] <= TARGET_LONGEST_TICK * p["period"], meets_targets(p)
    assert p["overruns"] == TARGET_OVERRUNS and not p["profile_overruns_possible"]


def test_the_firmware_and_the_profile_agree(profile_1khz):
    """The firmware's longest tick (loop_load_pct: Timer2 stamps inside region 1, 64 cycles a count at 1 kHz)
    is the profile's within 2.5 % of the period, never above it; both see no overrun."""
    p = profile_1khz
    assert p["longest_tick"] - 0.025 <= p["firmware_longest_tick"] <= p["longest_tick"] + 0.005, \
        (p["firmware_longest_tick"], p["longest_tick"])
    assert p["overruns"] == 0 and p["regions"][1]["max"] < p["period"]


def test_telemetry_build_and_send_on_different_ticks(profile_1khz):
    """At 500 Hz on a 1 kHz loop every tick carries one of them, never both: builds + sends = ticks."""
    r = profile_1khz["regions"]
    assert abs(r[4]["count"] - SECONDS * 500) <= 2 and abs(r[5]["count"] - SECONDS * 500) <= 2
    assert abs(r[4]["count"] + r[5]["count"] - r[1]["count"]) <= 2
    # their cycles (deterministic: integer scaling; in-place COBS, one room check): the budget of this round.
    # Interrupts land in them: at 1 kHz the MPU6050 burst runs on TWI_vect during the step and the telemetry
    # (~20 events of 50-90 cycles) and USART_UDRE sends the previous frame's bytes (~48 cycles each), so even
    # the min carries some (1,365 / 1,728-2,008 measured with -fno-gcse, whose code is a little slower)
    assert r[4]["min"] <= 1_500 and r[5]["min"] <= 2_150, (r[4], r[5])
    assert r[4]["max"] <= 2_000 and r[5]["max"] <= 2_500, (r[4], r[5])
