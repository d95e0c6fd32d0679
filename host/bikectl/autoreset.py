"""The UNO's auto-reset: its USB bridge resets the AVR when DTR is asserted (a capacitor on RESET), and DTR
is asserted by every open of the port. On Linux (POSIX termios) the kernel drops DTR at close only when
HUPCL is set (the default), and raises it at open: so with HUPCL cleared DTR stays asserted across our
closes and the next open finds it so: no edge, no reset. Parameters set without `--save` then last until
the board is reset or unplugged, and `monitor` after `params set` sees them.

    keep_dtr_on_close(ser)      # after every open: closing leaves DTR asserted
    ser = reset_board(ser, reopen)   # --reset: close with HUPCL (DTR drops), wait, reopen (DTR rises)

The first open after the board is plugged in still resets it (DTR was low). Where termios is not there
(Windows, pyserial URLs such as loop:// or socket://) these do nothing: opening then behaves as the
platform does (Windows' serial driver drops DTR at close, so each open resets a UNO).
The virtual UNO models the same line (docs/vuno.md "Serial port")."""
from __future__ import annotations

import time
from typing import Callable

try:
    import termios
except ImportError:          # Windows
    termios = None

# DTR held low this long before the open raises it again: the UNO's reset pulse is a capacitor's
# (about 1 ms), the virtual UNO polls its pty every simulated millisecond; 0.1 s covers both on a
# loaded host.
RESET_PULSE_S = 0.1


def _fd(ser):
    try:
        return ser.fileno()
    except (AttributeError, NotImplementedError, OSError, ValueError):  # pyserial URL handlers have none
        return None


def _set_hupcl(ser, on: bool) -> bool:
    """Set or clear HUPCL on an open POSIX serial port; False when the port has no termios."""
    fd = _fd(ser)
    if termios is None or fd is None:
        return False
    try:
        attr = termios.tcgetattr(fd)
        cflag = attr[2] | termios.HUPCL if on else attr[2] & ~termios.HUPCL
        if cflag != attr[2]:
            attr[2] = cflag
            termios.tcsetattr(fd, termios.TCSANOW, attr)
        return True
    except (termios.error, OSError):
        return False


def keep_dtr_on_close(ser) -> bool:
    """Clear HUPCL: closing `ser` leaves DTR asserted, so the next open does not reset the board."""
    return _set_hupcl(ser, False)


def reset_board(ser, reopen: Callable[[], object]):
    """Reset the board behind `ser` through DTR: set HUPCL, close (DTR drops), wait RESET_PULSE_S, and
    `reopen()` (the open raises DTR: the UNO resets). Returns the new port, DTR kept across its close.
    A port without termios is closed and reopened as it is (on Windows that resets a UNO too).
    The port stays open RESET_PULSE_S before the close as well: the virtual UNO sees opens and closes by
    polling its pty, and an open closed again at once would pass unseen."""
    _set_hupcl(ser, True)
    time.sleep(RESET_PULSE_S)
    ser.close()
    time.sleep(RESET_PULSE_S)
    new = reopen()
    keep_dtr_on_close(new)
    return new
