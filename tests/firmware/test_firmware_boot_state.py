"""The controller's state after boot, byte for byte (issue 13 item 8): the firmware keeps its ControlStep
zero-initialized (.bss) and gets its non-zero defaults from the boot (every parameter through its setter, and
app.cpp's core_defaults), instead of a constant-initialized object whose 569-B image sits in flash. Compared
on the virtual UNO with a build of the same tree that keeps the image (-DBIKE_CTL_IMAGE=1): app::ctl's bytes
after setup() and after every control tick of the first 0.3 s (calibration, the filter's and the outer loop's
first ticks) are the same, with a blank EEPROM and booted from a saved image of non-default values, in the bike
build and the HIL build. A core member with a non-zero default that no parameter and no core_defaults sets
fails here."""
import shutil
import subprocess

import pytest

from firmware_stack import eeprom_image
from bikectl.build import build
from hil_sim.vuno import VirtualUno

pytestmark = pytest.mark.vuno

REPO = __import__("pathlib").Path(__file__).resolve().parents[2]
GPIOR0 = 0x3E        # data address of the profiling marker register (pins.h MARK_OPEN / MARK_CLOSE)
REGION_STEP = 1      # the whole control tick: GPIOR0 = 0x81 opens it, 0x01 closes it
LEVEL = (0, 2210, 16340, -1500, 25, -4, 3)   # one still MPU6050 sample (words), the same for both builds
# A saved image that moves every core setter off its default (values inside the schema's ranges).
SAVED = {"pid_kp": 0.7, "pid_ki": 0.25, "pid_kd": 0.02, "eta": 0.3, "critic_k1": 0.07, "critic_k2": 0.02,
         "mf_e_centre": 0.15, "mf_e_slope": 30.0, "mf_e_sigma": 0.06, "mf_de_centre": 0.3, "mf_de_slope": 40.0,
         "mf_de_sigma": 0.2, "delta_max": 0.5, "loop_rate_hz": 500, "outer_decimation": 5, "kalman_q_angle": 0.002,
         "kalman_q_bias": 0.004, "kalman_r": 0.05, "steer_counts_per_rev": 1600, "speed_mps": 1.5,
         "imu_height_m": 0.6, "controller_form": 0}


def build_variant(env: str, dest, image: bool):
    """`env` from a copy of the tree; image=True: with the constant-initialized ControlStep."""
    proj = dest / (env + ("_image" if image else ""))
    proj.mkdir(parents=True)
    shutil.copytree(REPO / "firmware", proj / "firmware", ignore=shutil.ignore_patterns(".pio", "bench"))
    ini = (REPO / "platformio.ini").read_text()
    if image:
        hil = " -DBIKE_HIL=1" if env == "uno_hil" else ""
        ini += f"\n[env:{env}_image]\nextends = env:{env}\nbuild_flags = ${{env.build_flags}}{hil} -DBIKE_CTL_IMAGE=1\n"
    (proj / "platformio.ini").write_text(ini)
    return build(env + ("_image" if image else ""), proj).elf


def symbol(elf, *names):
    """Address and size of the first data symbol whose name contains one of names."""
    out = subprocess.run(["avr-nm", "-S", str(elf)], capture_output=True, text=True, check=True).stdout
    for line in out.splitlines():
        parts = line.split()
        if len(parts) == 4 and any(n in parts[3] for n in names):
            return int(parts[0], 16) & 0xFFFF, int(parts[1], 16)
    raise AssertionError(f"none of {names} in {elf}")


def ctl_symbol(elf):
    """The ControlStep object: app::ctl, or the zeroed union that holds it."""
    return symbol(elf, "_ZN3app3ctlE", "zeroed_ctl")


def states(elf, eeprom, seconds=0.3, hil=False):
    """app::ctl's bytes at the end of setup() (the VERSION frame's delimiter, before the first tick), then
    after control ticks of the next `seconds`, by the tick's time stamp (tick.cpp tick_ms): sampled every
    1,500 cycles when GPIOR0 says the last tick has closed and nothing else has been marked since (0x01). The HIL
    build (hil=True) ticks on HIL_SENSOR only: its state after setup() alone."""
    addr, size = ctl_symbol(elf)
    read = lambda uno: b"".join(uno.peek(addr + o, min(256, size - o)) for o in range(0, size, 256))
    ms_addr = None if hil else symbol(elf, "4tick12_GLOBAL__N_17tick_msE")[0]
    ticks = {}
    with VirtualUno(elf, eeprom_file=eeprom) as uno:
        uno.serial_on()
        uno.set_imu(*LEVEL)
        uno.set_encoder(12, window_cycles=2000)   # all edges during the boot: every tick reads 12
        uno.run_until_delimiter(16_000_000)
        assert uno.peek(GPIOR0, 1)[0] == 0   # no tick has begun yet
        boot = read(uno)
        end = uno.cycles() + int(seconds * 16_000_000)
        while ms_addr is not None and uno.cycles() < end:
            uno.run_cycles(1500)
            if uno.peek(GPIOR0, 1)[0] == REGION_STEP:
                ticks[int.from_bytes(uno.peek(ms_addr, 4), "little")] = read(uno)
    return boot, ticks


@pytest.mark.parametrize("env", ["uno", "uno_hil"])
def test_the_zeroed_controller_boots_to_the_constant_initialized_ones_state(env, tmp_path):
    new, old = build_variant(env, tmp_path, False), build_variant(env, tmp_path, True)
    assert ctl_symbol(new)[1] == ctl_symbol(old)[1]
    # the image build stores the object in .data, this one does not (the flash the change saves)
    sections = subprocess.run(["avr-size", "-A", str(new)], capture_output=True, text=True).stdout
    data = int([ln.split()[1] for ln in sections.splitlines() if ln.startswith(".data")][0])
    assert data < 100, sections
    boots = {}
    for name, image in (("blank", b"\xff" * 1024), ("saved", eeprom_image(SAVED))):
        runs = []
        for elf in (new, old):
            ee = tmp_path / f"{name}_{elf.parent.name}.bin"
            ee.write_bytes(image)
            runs.append(states(elf, ee, hil=env == "uno_hil"))
        (boot_new, ticks_new), (boot_old, ticks_old) = runs
        diff = [k for k in range(len(boot_new)) if boot_new[k] != boot_old[k]]
        assert not diff, f"{env}, {name} EEPROM: the state after setup() differs at offsets {diff[:20]}"
        boots[name] = boot_new
        common = sorted(set(ticks_new) & set(ticks_old))
        if env == "uno":   # (HIL: no tick without HIL_SENSOR)
            assert len(common) >= 50, (name, len(ticks_new), len(ticks_old))
        for ms in common:
            diff = [k for k in range(len(boot_new)) if ticks_new[ms][k] != ticks_old[ms][k]]
            assert not diff, f"{env}, {name} EEPROM: the state after the tick at {ms} ms differs at offsets {diff[:20]}"
    assert boots["saved"] != boots["blank"]   # the saved image was taken
