"""MPU6050 on TWI, quadrature encoder edges on INT0/INT1, motor PWM/DIR readout (lockstep channel)."""
import time

import pytest
import serial

from hil_sim.vuno import VirtualUno, VunoError, symbol_address

pytestmark = pytest.mark.vuno


def lines_from(uno, s, n, step=50_000, limit=200, wall_s=10.0):
    # The pty carries the UART's bytes on simavr's own thread, in wall time: on a loaded machine they may
    # arrive after `limit` steps of simulated time, so keep stepping until `wall_s` has passed as well.
    buf = b""
    end = time.monotonic() + wall_s
    for i in range(10**6):
        uno.run_cycles(step)
        buf += s.read(s.in_waiting)
        if buf.count(b"\n") >= n or (i >= limit and time.monotonic() > end):
            break
    return buf.decode().splitlines()


def open_and_boot(uno):
    s = serial.Serial(uno.port, 115200, timeout=0)
    uno.run_cycles(1000)  # the open is seen: the AVR resets and starts over with a listener
    return s


def test_mpu6050_who_am_i_config_and_burst(firmware):
    with VirtualUno(firmware("twi")) as uno:
        sample = (1000, -2000, 16384, -1234, 131, -262, 32767)
        uno.set_imu(*sample)
        with open_and_boot(uno) as s:
            who, pwr, cfg = lines_from(uno, s, 3)
            assert who == "who 40 68"          # TW_MR_SLA_ACK, WHO_AM_I = 0x68
            assert pwr == "pwr 40"             # asleep after power-on
            assert cfg == "cfg 030810"         # CONFIG, GYRO_CONFIG, ACCEL_CONFIG written and read back
            s.write(b"?")
            (burst,) = lines_from(uno, s, 1)
            raw = bytes.fromhex(burst.split()[2])
            got = tuple(int.from_bytes(raw[i:i + 2], "big", signed=True) for i in range(0, 14, 2))
            assert got == sample
            regs = uno.mpu_registers()
            assert regs["pwr_mgmt_1"] == 0x01 and regs["bursts"] == 1
            uno.mpu_fault("frozen")
            uno.set_imu(0, 0, 0, 0, 0, 0, 0)
            s.write(b"?")
            (burst,) = lines_from(uno, s, 1)
            assert bytes.fromhex(burst.split()[2]) == raw  # values held
            uno.mpu_fault("absent")
            s.write(b"?")
            (burst,) = lines_from(uno, s, 1)
            assert burst.split()[1] == "20"  # SLA+W not acknowledged


@pytest.mark.parametrize("who,expect", [(0x98, "who 40 98"), (None, "who 20 00")])
def test_mpu6050_clone_and_absent(firmware, who, expect):
    # The test firmware prints the SLA+W status (0x20: not acknowledged) when the address phase fails.
    with VirtualUno(firmware("twi"), who_am_i=who or 0x68) as uno:
        if who is None:
            uno.mpu_fault("absent")
        with open_and_boot(uno) as s:
            first = lines_from(uno, s, 1)[0]
    assert first == expect


def test_encoder_edges_counted(firmware):
    fw = firmware("encoder")
    count_addr = symbol_address(fw, "enc_count")
    edges_addr = symbol_address(fw, "enc_edges")
    with VirtualUno(fw) as uno:
        uno.run_cycles(2000)
        made = 0
        pos = 0
        for target in (5, 60, 59, 0, -1, -50, 10):  # at most 60 edges (266 cycles apart) per step: the ISR takes ~100
            uno.set_encoder(target)
            step = uno.run_cycles(16_000)
            assert step.encoder == target
            made += abs(target - pos)
            pos = target
            counted = int.from_bytes(uno.peek(count_addr, 4), "little", signed=True)
            assert counted == target
        assert int.from_bytes(uno.peek(edges_addr, 4), "little") == made


def test_encoder_edges_spread_over_the_step(firmware):
    fw = firmware("encoder")
    addr = symbol_address(fw, "enc_count")
    with VirtualUno(fw) as uno:
        uno.run_cycles(2000)
        uno.set_encoder(40)
        uno.run_cycles(8_000)  # half the window of the next enc spread? no: lockstep spreads over this run
        assert int.from_bytes(uno.peek(addr, 4), "little", signed=True) == 40
        uno.set_encoder(80, window_cycles=16_000)
        uno.run_cycles(8_000)  # half of the window: about half of the edges
        mid = int.from_bytes(uno.peek(addr, 4), "little", signed=True)
        assert 58 <= mid <= 62
        uno.run_cycles(8_000)
        assert int.from_bytes(uno.peek(addr, 4), "little", signed=True) == 80


def test_motor_duty_and_direction(firmware):
    with VirtualUno(firmware("motor")) as uno:
        assert uno.motor() == (0.0, 0)           # before the firmware configured Timer1
        step = uno.run_cycles(20_000)
        assert step.duty == pytest.approx(200 / 799, abs=1e-6) and step.direction == 1
        with open_and_boot(uno) as s:
            lines_from(uno, s, 1)                 # "pwm"
            s.write(bytes([150, 0]))
            for _ in range(20):
                uno.run_cycles(20_000)
                if s.read(1) == b"k":
                    break
            duty, direction = uno.motor()
            assert duty == pytest.approx(600 / 799, abs=1e-6) and direction == 0


def test_motor_mean_is_the_duty_the_pins_held_during_the_run(firmware):
    """`motor mean on`: each run's reply adds the pins' signed duty averaged over the run (what a motor saw
    while the firmware changed it), next to the duty it left at the end. The change's cycle, by a second
    method: the same deterministic run (the serial channel) in 100-cycle steps on another virtual UNO."""
    old, new = 200 / 799, -600 / 799                   # DIR 1 then 0: the sign
    changes = []
    for fine in (True, False):
        with VirtualUno(firmware("motor")) as uno:
            uno.serial_on()
            assert uno.run_cycles(20_000).mean_duty is None   # off: the reply as before
            uno.motor_mean(True)
            st = uno.run_cycles(16_000)                 # nothing changes: the mean is the duty
            assert st.mean_duty == pytest.approx(old, abs=1e-6) and st.duty == pytest.approx(old, abs=1e-6)
            uno.serial_send(bytes([150, 0]))            # duty 600, DIR 0 once both bytes are in
            if fine:
                for k in range(1, 161):
                    st = uno.run_cycles(100)
                    if st.direction == 0:
                        changes.append(100 * k - 50)    # within 50 cycles
                        break
            else:
                st = uno.run_cycles(16_000)
                assert st.duty == pytest.approx(-new, abs=1e-6) and st.direction == 0
                mean = st.mean_duty
                step, _ = uno.exchange(16_000)             # the batched step's reply carries it too
                assert step.mean_duty == pytest.approx(new, abs=1e-6)
    t_c, = changes
    assert 2_000 < t_c < 14_000                         # two bytes at 115,200 baud: ~2,800 cycles, then the loop
    expected = (old * t_c + new * (16_000 - t_c)) / 16_000
    # the samples every 200 cycles place the change within 200, the fine steps within 50
    assert mean == pytest.approx(expected, abs=(250 / 16_000) * (old - new))
    with VirtualUno(firmware("motor")) as uno:
        with pytest.raises(VunoError, match="mean on"):
            uno.command("motor mean sometimes")


def test_bad_commands_are_refused(firmware):
    with VirtualUno(firmware("echo")) as uno:
        with pytest.raises(VunoError, match="int16"):
            uno.set_imu(40000, 0, 0, 0, 0, 0, 0)
        with pytest.raises(VunoError, match="positive"):
            uno.run_cycles(0)
        with pytest.raises(VunoError, match="unknown command"):
            uno.command("frobnicate")
        with pytest.raises(VunoError, match="none, absent, frozen or stuck"):
            uno.mpu_fault("broken")
        assert uno.cycles() == 0
