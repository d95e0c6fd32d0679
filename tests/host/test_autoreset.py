"""bikectl.autoreset: bikectl's ports keep DTR asserted across their closes (HUPCL cleared), and a reset drops
it for a pulse (a close with HUPCL) before the reopen. Checked from a pty's master side, which sees the
slave's termios and whether a process holds it open, as the virtual UNO does."""
import os
import select
import termios

import pytest
import serial

from bikectl import autoreset
from bikectl.connection import open_port
from bikectl.link import Link


@pytest.fixture
def pty_master():
    """(master fd, slave path) of a pty that nobody holds open."""
    master, slave = os.openpty()
    name = os.ttyname(slave)
    os.close(slave)
    yield master, name
    os.close(master)


def line_state(master):
    """('open' | 'closed', HUPCL) as the master side sees the slave now."""
    p = select.poll()
    p.register(master, select.POLLHUP)
    closed = any(ev & select.POLLHUP for _, ev in p.poll(0))
    return ("closed" if closed else "open", bool(termios.tcgetattr(master)[2] & termios.HUPCL))


def test_open_keeps_dtr_asserted_at_close(pty_master):
    master, name = pty_master
    ser = open_port(name)
    assert line_state(master) == ("open", False)
    ser.close()
    assert line_state(master) == ("closed", False)        # closed without HUPCL: DTR stays up
    with Link(name):                                       # a Link opened by path does the same
        assert line_state(master) == ("open", False)
    assert line_state(master) == ("closed", False)


def test_reset_drops_dtr_for_a_pulse(pty_master, monkeypatch):
    master, name = pty_master
    seen = []

    def sleep(s):                                         # the line while reset_board waits
        seen.append((line_state(master), s))
    monkeypatch.setattr(autoreset.time, "sleep", sleep)
    ser = open_port(name, reset=True)
    assert seen == [(("open", True), autoreset.RESET_PULSE_S),     # HUPCL set, the open held a pulse long
                    (("closed", True), autoreset.RESET_PULSE_S)]   # closed with HUPCL: DTR low for a pulse
    assert line_state(master) == ("open", False)                   # reopened (DTR up), kept at its close
    ser.close()
    assert line_state(master) == ("closed", False)


def test_urls_have_no_termios():
    ser = serial.serial_for_url("loop://")
    try:
        assert autoreset.keep_dtr_on_close(ser) is False
    finally:
        ser.close()
