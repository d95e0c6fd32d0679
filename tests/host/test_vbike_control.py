"""bikectl.vbike_control: where a virtual bike's control socket is, and finding one (the server and its
answers: tests/hil_sim/test_vbike.py; the monitor's keys against a running vbike: tests/hil/test_vbike_acceptance.py)."""
import os
import socket

import pytest

from bikectl import vbike_control as vc


def test_socket_paths_beside_the_port_and_by_the_pty_name(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path))
    assert vc.run_dir() == tmp_path / "bikectl-vbike"
    assert vc.registry_path("/dev/pts/7") == tmp_path / "bikectl-vbike" / "pts-7.ctl"
    link = tmp_path / "bike"
    link.symlink_to("/dev/pts/7")           # the --pty symlink: the registry entry is the pty's own
    assert vc.socket_paths(str(link)) == [tmp_path / "bike.ctl", tmp_path / "bikectl-vbike" / "pts-7.ctl"]
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path / "missing"))
    assert vc.run_dir().name == f"bikectl-vbike-{os.getuid()}"


def test_no_vbike_is_none_and_a_dead_socket_is_not_a_vbike(tmp_path):
    assert vc.find_vbike(None) is None and vc.find_vbike(str(tmp_path / "nothing")) is None
    dead = tmp_path / "port.ctl"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.bind(str(dead))
    s.close()
    assert vc.find_vbike(str(tmp_path / "port")) is None
    with pytest.raises(vc.VbikeError, match="no virtual bike answers at"):
        vc.VbikeClient(dead).request("ping")
    with pytest.raises(vc.VbikeError, match="one request per line"):
        vc.VbikeClient(dead).request("push 1\npick-up")


def test_keys_are_the_monitor_keys_a_vbike_adds():
    from bikectl.monitor import KEYS
    assert set(vc.KEYS) == {"]", "[", "u", "+", "-"} and not set(vc.KEYS) & set(KEYS)
