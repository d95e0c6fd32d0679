"""Connecting to the bike firmware: pick the port, open it, shake hands — with errors a person can act on.

    from bikectl.connection import connect
    with connect(args.port) as link:        # port None: the single likely UNO (bikectl.ports.pick_port)
        link.version.fw_major, link.version.variant
        link.request("PARAM_GET", "PARAM_VALUE", param_id=0)

Every command that talks to the board goes through connect(), so each failure has one wording:
no such port, permission denied (the dialout group), port busy (who holds it, when we can tell), no reply
(wrong firmware, wrong baud, board resetting, not the UNO's port) and schema mismatch (reflash)."""
from __future__ import annotations

import errno
import os
from pathlib import Path
from typing import Optional

import serial

from .autoreset import keep_dtr_on_close, reset_board
from .link import DEFAULT_BAUD, Link, LinkError
from .ports import pick_port
from .protocol.codec import SCHEMA, ProtocolError

# A UNO that resets (the first open after plugging in, --reset, a port without termios) runs optiboot (up
# to about 1 s) and the firmware initialises the IMU before it answers. The handshake resends HELLO every
# HANDSHAKE_TIMEOUT_S / HANDSHAKE_RETRIES seconds.
HANDSHAKE_TIMEOUT_S = 4.0
HANDSHAKE_RETRIES = 8


class PortBusyError(LinkError):
    """Another program holds the port."""


class PortPermissionError(LinkError):
    """The user may not open the port."""


class NoReplyError(ProtocolError):
    """The port opened but no bike firmware answered."""


def _holders(device: str) -> list[str]:
    """'name (pid N)' of the processes that have `device` open (Linux /proc; ours excluded; best effort)."""
    try:
        target = os.path.realpath(device)
    except OSError:
        return []
    found = []
    me = os.getpid()
    for proc in Path("/proc").glob("[0-9]*"):
        if int(proc.name) == me:
            continue
        try:
            fds = list((proc / "fd").iterdir())
        except OSError:
            continue
        for fd in fds:
            try:
                if os.readlink(fd) == target:
                    name = (proc / "comm").read_text().strip()
                    found.append(f"{name} (pid {proc.name})")
                    break
            except OSError:
                continue
    return found


def open_port(port: str, baud: int = DEFAULT_BAUD, exclusive: bool = True,
              reset: bool = False) -> "serial.SerialBase":
    """Open a serial port (path or pyserial URL) with the error named. exclusive: take pyserial's lock,
    so that two bikectl commands (or a bikectl and another pyserial program) never share a port.
    The port keeps DTR asserted when it is closed, so opening it does not reset the UNO unless something
    dropped DTR before (bikectl.autoreset); reset=True resets the board through DTR."""
    ser = _open(port, baud, exclusive)
    if reset:
        return reset_board(ser, lambda: _open(port, baud, exclusive))
    keep_dtr_on_close(ser)
    return ser


def _open(port: str, baud: int, exclusive: bool) -> "serial.SerialBase":
    is_url = "://" in port
    kwargs = {} if is_url else {"exclusive": exclusive}
    try:
        return serial.serial_for_url(port, baudrate=baud, timeout=0, **kwargs)
    except (serial.SerialException, OSError, ValueError) as e:
        code = getattr(e, "errno", None)
        text = str(e)
        if code == errno.ENOENT or "No such file" in text:
            raise LinkError(f"no such port {port}: is the board plugged in? `bikectl ports` lists the serial "
                            "ports (a virtual UNO's or virtual bike's is the path `bikectl vuno` or `bikectl vbike` prints)") from None
        if code in (errno.EACCES, errno.EPERM):
            raise PortPermissionError(
                f"permission denied opening {port}: add your user to the serial port's group "
                "(`sudo usermod -aG dialout $USER`, then log out and in again), or check its owner "
                f"with `ls -l {port}`") from None
        if code in (errno.EBUSY, errno.EAGAIN, errno.EWOULDBLOCK) or "exclusively lock" in text:
            who = _holders(port)
            held = f" (held by {', '.join(who)})" if who else ""
            raise PortBusyError(
                f"port {port} is busy{held}: another program has it open (a serial monitor, the Arduino IDE, "
                "another bikectl); close it and try again") from None
        raise LinkError(f"cannot open serial port {port}: {text}") from None


def connect(port: Optional[str], *, baud: int = DEFAULT_BAUD, handshake: bool = True,
            timeout: float = HANDSHAKE_TIMEOUT_S, retries: int = HANDSHAKE_RETRIES, reset: bool = False) -> Link:
    """pick_port + open + HELLO/VERSION handshake. The Link owns the port (close it, or use `with`).
    reset: reset the board first (`--reset`); otherwise the open leaves it running (bikectl.autoreset).

    link.version is the firmware's VERSION message (None with handshake=False). Raises BikectlError
    subclasses with what to do: LinkError (no such port), PortPermissionError, PortBusyError,
    NoReplyError, ProtocolError (schema mismatch: reflash)."""
    device = pick_port(port)
    ser = open_port(device, baud, reset=reset)
    link = Link(ser, baudrate=baud, owns=True)
    link.version = None
    if not handshake:
        return link
    try:
        link.version = link.handshake(timeout=timeout, retries=retries)
    except ProtocolError as e:
        counters = link.decoder.counters
        link.close()
        if str(e).startswith("no VERSION reply"):
            raise NoReplyError(no_reply_text(device, baud, timeout, counters.bytes_in, counters.frames_ok,
                                             counters.rejected)) from None
        raise ProtocolError(f"{device}: {e}") from None
    except BaseException:
        link.close()
        raise
    return link


def no_reply_text(device: str, baud: int, timeout: float, bytes_in: int, frames_ok: int, rejected: int) -> str:
    """Why a HELLO got no VERSION, guessed from what did arrive."""
    head = f"no reply from the bike firmware on {device} within {timeout:g} s (HELLO sent, no VERSION)"
    if frames_ok:
        return (f"{head}: {frames_ok} valid frames arrived but no VERSION: the firmware is busy or another "
                "program is answering; try again, or reflash (`bikectl flash`)")
    if bytes_in:
        slow = "" if baud == SCHEMA.baud else f"; you asked for {baud}"
        return (f"{head}: {bytes_in} bytes arrived but no valid frame ({rejected} rejected): wrong baud rate "
                f"(the firmware speaks {SCHEMA.baud}{slow}) or the board runs another program "
                "(flash the bike firmware: `bikectl flash`)")
    return (f"{head}: nothing arrived. The board may not run the bike firmware (`bikectl flash`), may have been "
            "resetting (try again), or this is not the UNO's port (`bikectl ports`)")
