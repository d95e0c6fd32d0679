"""UART0 on the virtual UNO's pseudo-terminal: echo through pyserial, auto-reset on DTR (open after a
close with HUPCL), output dropped while nobody listens, the baud warning, the --pty symlink."""
import os
import termios
import time

import pytest
import serial

from hil_sim.vuno import VirtualUno

pytestmark = pytest.mark.vuno


def read_until(port, token, timeout=5.0):
    buf = b""
    end = time.monotonic() + timeout
    while token not in buf and time.monotonic() < end:
        buf += port.read(port.in_waiting or 1)
    return buf


def test_echo_over_pty(firmware):
    with VirtualUno(firmware("echo"), lockstep=False, wall_timeout=30) as uno:
        with serial.Serial(uno.port, 115200, timeout=0.2) as s:
            assert b"boot\n" in read_until(s, b"boot\n")
            msg = bytes(range(1, 200))
            s.write(msg)
            got = read_until(s, msg[-10:])
            assert got.endswith(msg)


def test_hex_firmware_runs(firmware):
    with VirtualUno(firmware("echo", hex=True), lockstep=False, wall_timeout=30) as uno:
        with serial.Serial(uno.port, 115200, timeout=0.2) as s:
            assert b"boot\n" in read_until(s, b"boot\n")


def test_open_resets_and_nothing_stale(firmware):
    """Every open after a close with HUPCL (pyserial's default) resets the AVR (the UNO's DTR): the
    banner comes again, and bytes echoed while the port was closed never reach the next client."""
    with VirtualUno(firmware("echo"), lockstep=False, wall_timeout=30) as uno:
        for _ in range(3):
            with serial.Serial(uno.port, 115200, timeout=0.2) as s:
                got = read_until(s, b"boot\n")
                assert got == b"boot\n", got
                s.write(b"xyz")
                assert read_until(s, b"xyz").endswith(b"xyz")
            # A pty has no DTR: the close is seen by polling, so a reopen within the same poll period
            # (well under 1 ms) would go unnoticed. Real clients do not reopen that fast.
            time.sleep(0.05)
        st = uno.uart_status()
        assert st["firmware_baud"] == 117647 and not st["connected"]


def set_hupcl(port, on):
    attr = termios.tcgetattr(port.fileno())
    attr[2] = attr[2] | termios.HUPCL if on else attr[2] & ~termios.HUPCL
    termios.tcsetattr(port.fileno(), termios.TCSANOW, attr)


def test_reset_on_dtr_rising_edge_only(firmware):
    """The vuno's DTR: an open raises it, a close drops it only with HUPCL set (as a serial port's driver
    does); the AVR resets when it rises. A client that clears HUPCL leaves the board running for the next."""
    with VirtualUno(firmware("echo"), lockstep=False, wall_timeout=30) as uno:
        with serial.Serial(uno.port, 115200, timeout=0.2) as s:           # DTR was low: reset
            assert read_until(s, b"boot\n") == b"boot\n"
            s.write(b"a")
            assert read_until(s, b"a") == b"a"
            set_hupcl(s, False)                                           # close keeps DTR asserted
        time.sleep(0.2)   # the vuno sees the close by polling
        with serial.Serial(uno.port, 115200, timeout=0.2) as s:           # no edge: no reset, no banner
            s.write(b"b")
            assert read_until(s, b"b") == b"b"
            set_hupcl(s, True)                                            # this close drops DTR
        time.sleep(0.2)   # the vuno sees the close by polling
        with serial.Serial(uno.port, 115200, timeout=0.2) as s:           # DTR rises again: reset
            assert read_until(s, b"boot\n") == b"boot\n"


def test_output_dropped_without_client_then_reset_in_lockstep(firmware):
    with VirtualUno(firmware("echo")) as uno:
        uno.run_cycles(200_000)  # "boot" sent with nobody listening
        assert uno.uart_status()["dropped"] == 5
        with serial.Serial(uno.port, 115200, timeout=0.2) as s:
            uno.run_cycles(200_000)  # the open is seen here: reset, banner again, now delivered
            assert s.read(5) == b"boot\n"
            assert 400_000 <= uno.cycles() <= 400_004  # runs on across resets; ends on an instruction boundary


def test_baud_mismatch_warning(firmware):
    uno = VirtualUno(firmware("echo"), lockstep=False, wall_timeout=30)
    with uno:
        with serial.Serial(uno.port, 9600, timeout=0.2) as s:
            time.sleep(0.5)
            s.read(10)
    assert "9600 baud but the firmware runs UART0 at 117647 baud" in uno.stderr


def test_pty_symlink(firmware, tmp_path):
    link = tmp_path / "ttyVUNO"
    with VirtualUno(firmware("echo"), pty=link, lockstep=False, wall_timeout=30) as uno:
        assert os.readlink(link) == uno.port
        with serial.Serial(str(link), 115200, timeout=0.2) as s:
            assert b"boot\n" in read_until(s, b"boot\n")
    assert not link.exists()
