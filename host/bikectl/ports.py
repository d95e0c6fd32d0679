"""Serial ports: which ones there are, which look like an Arduino UNO, and which one a command should use.

    for p in list_ports(): p.device, p.description, p.vid, p.pid, p.likely_uno, p.why
    port = pick_port(args.port)     # the given port unchanged, else the single likely UNO, else BikectlError

A likely UNO is recognised by its USB VID:PID (the genuine boards' 16U2, and the USB-serial chips of the
common clones). The virtual UNO's pseudo-terminal is not USB and is never picked on its own: pass the path
that `bikectl vuno` prints (`--port /dev/pts/N`)."""
from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Callable, Iterable, List, Optional

from .errors import BikectlError

# (vid, pid) -> what the chip is. Only these count as a likely UNO.
UNO_USB_IDS = {
    (0x2341, 0x0043): "Arduino UNO R3 (ATmega16U2)",
    (0x2341, 0x0001): "Arduino UNO (ATmega8U2)",
    (0x2A03, 0x0043): "Arduino UNO R3 (arduino.org, ATmega16U2)",
    (0x2341, 0x0243): "Arduino UNO R3 (ATmega16U2, later batch)",
    (0x1A86, 0x7523): "CH340 USB-serial (UNO clones)",
    (0x0403, 0x6001): "FTDI FT232R USB-serial (clones, FTDI adapters)",
}


@dataclass(frozen=True)
class PortInfo:
    device: str
    description: str
    vid: Optional[int]
    pid: Optional[int]
    likely_uno: bool
    why: str          # why it is (or is not) taken for an UNO

    @property
    def usb_id(self) -> str:
        return f"{self.vid:04x}:{self.pid:04x}" if self.vid is not None and self.pid is not None else "-"

    def as_dict(self) -> dict:
        d = asdict(self)
        d["usb_id"] = self.usb_id
        return d


def classify(device: str, description: str, vid: Optional[int], pid: Optional[int]) -> PortInfo:
    """One port's PortInfo from what the OS reports about it."""
    desc = description if description and description != "n/a" else ""
    if vid is None or pid is None:
        return PortInfo(device, desc, None, None, False, "not a USB device")
    chip = UNO_USB_IDS.get((vid, pid))
    if chip:
        return PortInfo(device, desc, vid, pid, True, f"USB {vid:04x}:{pid:04x} = {chip}")
    return PortInfo(device, desc, vid, pid, False, f"USB {vid:04x}:{pid:04x} is not a known UNO or clone chip")


def _system_ports():
    from serial.tools import list_ports as _lp
    return _lp.comports()


def list_ports(source: Optional[Callable[[], Iterable]] = None) -> List[PortInfo]:
    """Every serial port the OS lists, sorted by device; likely UNOs marked.

    source: a callable returning pyserial ListPortInfo-like objects (device, description, vid, pid);
    default the operating system's (serial.tools.list_ports.comports)."""
    raw = (source or _system_ports)()
    ports = [classify(p.device, getattr(p, "description", "") or "", getattr(p, "vid", None),
                      getattr(p, "pid", None)) for p in raw]
    return sorted(ports, key=lambda p: p.device)


def pick_port(port: Optional[str], ports: Optional[List[PortInfo]] = None) -> str:
    """The port a command should use: `port` unchanged when given; else the single likely UNO.

    Raises BikectlError naming what was found when there is no likely UNO or more than one."""
    if port:
        return port
    if ports is None:
        ports = list_ports()
    unos = [p for p in ports if p.likely_uno]
    if len(unos) == 1:
        return unos[0].device
    if not unos:
        seen = ", ".join(f"{p.device} ({p.why})" for p in ports) or "none"
        raise BikectlError(
            f"no UNO found; ports seen: {seen}; pass --port (for the virtual UNO: --port /dev/pts/N as "
            "`bikectl vuno` prints it)")
    listed = ", ".join(f"{p.device} ({p.why})" for p in unos)
    raise BikectlError(f"several likely UNOs: {listed}; pass --port to choose one")
