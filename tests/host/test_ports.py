"""bikectl.ports and `bikectl ports`: VID:PID classification, the --port choice and its two errors."""
import json
import subprocess
import sys
from types import SimpleNamespace

import pytest

from bikectl.errors import BikectlError
from bikectl.ports import UNO_USB_IDS, PortInfo, classify, list_ports, pick_port


def os_port(device, vid=None, pid=None, description="n/a"):
    """What serial.tools.list_ports reports about one port (its ListPortInfo attributes)."""
    return SimpleNamespace(device=device, vid=vid, pid=pid, description=description)


@pytest.mark.parametrize("vid,pid", sorted(UNO_USB_IDS))
def test_every_listed_usb_id_is_a_likely_uno(vid, pid):
    p = classify("/dev/ttyACM0", "Arduino Uno", vid, pid)
    assert p.likely_uno and f"{vid:04x}:{pid:04x}" in p.why and p.usb_id == f"{vid:04x}:{pid:04x}"


def test_the_six_ids_of_the_issue():
    assert set(UNO_USB_IDS) == {(0x2341, 0x0043), (0x2341, 0x0001), (0x2A03, 0x0043), (0x2341, 0x0243),
                                (0x1A86, 0x7523), (0x0403, 0x6001)}


def test_other_usb_and_non_usb_ports_are_not_unos():
    other = classify("/dev/ttyUSB1", "CP2102", 0x10C4, 0xEA60)
    assert not other.likely_uno and "10c4:ea60 is not a known UNO" in other.why
    pts = classify("/dev/pts/3", "n/a", None, None)
    assert not pts.likely_uno and pts.why == "not a USB device" and pts.description == "" and pts.usb_id == "-"


def test_list_ports_sorts_and_marks():
    ports = list_ports(lambda: [os_port("/dev/ttyUSB0", 0x1A86, 0x7523, "USB Serial"), os_port("/dev/ttyS0")])
    assert [p.device for p in ports] == ["/dev/ttyS0", "/dev/ttyUSB0"]
    assert [p.likely_uno for p in ports] == [False, True]


def test_list_ports_of_this_machine_gives_port_infos():
    assert all(isinstance(p, PortInfo) for p in list_ports())


def test_pick_port_given_port_is_returned_unchanged():
    assert pick_port("/dev/pts/7", ports=[]) == "/dev/pts/7"
    assert pick_port("loop://") == "loop://"


def test_pick_port_takes_the_single_likely_uno():
    ports = [classify("/dev/ttyS0", "", None, None), classify("/dev/ttyACM0", "", 0x2341, 0x0043)]
    assert pick_port(None, ports) == "/dev/ttyACM0"


def test_pick_port_without_uno_says_what_it_saw():
    ports = [classify("/dev/ttyS0", "", None, None), classify("/dev/ttyUSB0", "", 0x10C4, 0xEA60)]
    with pytest.raises(BikectlError) as e:
        pick_port(None, ports)
    msg = str(e.value)
    assert msg.startswith("no UNO found; ports seen: /dev/ttyS0 (not a USB device), /dev/ttyUSB0 (USB 10c4:ea60")
    assert "pass --port" in msg and "bikectl vuno" in msg
    with pytest.raises(BikectlError, match="no UNO found; ports seen: none; pass --port"):
        pick_port(None, [])


def test_pick_port_with_several_unos_lists_them():
    ports = [classify("/dev/ttyACM0", "", 0x2341, 0x0043), classify("/dev/ttyUSB0", "", 0x1A86, 0x7523)]
    with pytest.raises(BikectlError, match=r"several likely UNOs: /dev/ttyACM0 \(USB 2341:0043.*/dev/ttyUSB0 "
                                           r"\(USB 1a86:7523.*pass --port to choose one"):
        pick_port(None, ports)


def test_ports_command_table_and_json():
    run = lambda *a: subprocess.run([sys.executable, "-m", "bikectl.cli", "ports", *a], capture_output=True,
                                    text=True, timeout=60)
    j = run("--json")
    assert j.returncode == 0, j.stderr
    listed = json.loads(j.stdout)
    assert [p["device"] for p in listed] == [p.device for p in list_ports()]
    for p in listed:
        assert set(p) == {"device", "description", "vid", "pid", "usb_id", "likely_uno", "why"}
    t = run()
    assert t.returncode == 0
    assert ("UNO?" in t.stdout) if listed else ("no serial ports found" in t.stdout)
