"""bikectl.connection.connect: every way a connection fails names the problem and what to do; and it
connects to the real firmware on the virtual UNO."""
import os
import subprocess
import sys

import pytest

from bikectl.connection import NoReplyError, PortBusyError, connect, no_reply_text
from bikectl.errors import BikectlError
from bikectl.link import LinkError
from bikectl.ports import list_ports
from bikectl.protocol import SCHEMA, ProtocolError

from board_helpers import PtyPeer, free_running, pty_pair, run_denied, uno_build


@pytest.fixture
def pty():
    master, slave, name = pty_pair()
    yield master, name
    os.close(master)
    os.close(slave)


def test_no_such_port(tmp_path):
    with pytest.raises(LinkError, match=r"no such port .*no-such-tty: is the board plugged in\? `bikectl ports`"):
        connect(str(tmp_path / "no-such-tty"))


def test_no_port_given_and_no_uno_present():
    if any(p.likely_uno for p in list_ports()):
        pytest.skip("a likely UNO is plugged in")
    with pytest.raises(BikectlError, match="no UNO found; ports seen: .*pass --port"):
        connect(None)


def test_permission_denied_names_the_dialout_group(pty):
    _, name = pty
    code = ("import sys; sys.path[:0] = %r\n"
            "from bikectl.connection import connect, PortPermissionError\n"
            "try:\n    connect(%r)\nexcept PortPermissionError as e:\n    print(e)\n") % (sys.path, name)
    r = run_denied(code, name)
    assert "permission denied opening" in r.stdout and "dialout" in r.stdout, r.stdout + r.stderr


def test_busy_port_names_who_holds_it(pty):
    _, name = pty
    holder = subprocess.Popen([sys.executable, "-c",
                               "import sys, time; sys.path[:0] = %r\n"
                               "from bikectl.connection import open_port\n"
                               "p = open_port(%r); print('held', flush=True); time.sleep(60)" % (sys.path, name)],
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(PortBusyError, match=r"port .* is busy \(held by python\S* \(pid %d\)\): another "
                                                r"program has it open" % holder.pid):
            connect(name)
    finally:
        holder.kill()
        holder.wait()


def test_silent_port_is_no_reply(pty):
    _, name = pty
    with pytest.raises(NoReplyError, match=r"no reply from the bike firmware on .* within 0.4 s .*nothing arrived.*"
                                           r"bikectl flash.*resetting.*bikectl ports"):
        connect(name, timeout=0.4, retries=2)


def test_garbage_is_wrong_baud_or_wrong_program(pty):
    master, name = pty
    peer = PtyPeer(master, garbage=bytes(range(1, 200)) + b"\x00\x13\x37\x00")
    peer.start()
    try:
        with pytest.raises(NoReplyError, match=r"bytes arrived but no valid frame .*wrong baud rate \(the firmware "
                                               r"speaks 500000; you asked for 115200\)"):
            connect(name, baud=115200, timeout=0.6, retries=2)
    finally:
        peer.stop = True
    assert peer.hellos >= 1


def test_echo_is_frames_but_no_version():
    with pytest.raises(NoReplyError, match="valid frames arrived but no VERSION"):
        connect("loop://", timeout=0.3, retries=1)


@pytest.mark.parametrize("field", ["schema_hash", "protocol_version"])
def test_schema_mismatch_says_reflash(pty, field):
    master, name = pty
    kw = {"schema_hash": SCHEMA.schema_hash ^ 1} if field == "schema_hash" else {"protocol_version": SCHEMA.version + 1}
    peer = PtyPeer(master, **kw)
    peer.start()
    try:
        with pytest.raises(ProtocolError, match=r"firmware speaks protocol .*flash the firmware built from this "
                                                r"checkout \(bikectl flash\)"):
            connect(name, timeout=1.0)
    finally:
        peer.stop = True


def test_handshake_false_opens_without_talking(pty):
    _, name = pty
    with connect(name, handshake=False) as link:
        assert link.version is None and link.frames_sent == 0
    assert not link.port.is_open


def test_no_reply_text_variants():
    assert "nothing arrived" in no_reply_text("P", 500000, 1, 0, 0, 0)
    assert "you asked" not in no_reply_text("P", 500000, 1, 10, 0, 3)
    assert "3 valid frames" in no_reply_text("P", 500000, 1, 100, 3, 0)


@pytest.mark.vuno
def test_connects_to_the_firmware_on_the_virtual_uno(tmp_path_factory):
    fw = uno_build(tmp_path_factory.getbasetemp())
    with free_running(fw.elf) as uno:
        with connect(uno.port) as link:
            v = link.version
            assert (v.protocol_version, v.schema_hash, v.param_count) == (SCHEMA.version, SCHEMA.schema_hash,
                                                                          len(SCHEMA.params))
            assert SCHEMA.enum_name("variant", v.variant) == "BIKE"
            assert link.request("PARAM_GET", "PARAM_VALUE", param_id=0).param_id == 0
        # the port is free again: a second connection (which resets the board) works
        with connect(uno.port) as link:
            assert link.version.nonce != 0
