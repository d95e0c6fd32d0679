"""hil_sim.vbike's parts: the IMU mounting, the firmware watch (from the tapped serial traffic), and the
bike itself stepped in lockstep without pacing (deterministic, fast): held until ARM, pushes, falls,
pick-up, the control socket's answers. End to end with a paced vbike and the host tools: tests/hil/test_vbike_acceptance.py."""
from __future__ import annotations

import json
import math
import socket

import pytest

from bikectl.protocol import SCHEMA, encode
from bikectl.vbike_control import VbikeClient, VbikeError as ClientError
from hil_sim.scenario import Scenario
from hil_sim.vbike import (FALLEN, HELD, RIDING, ControlServer, FirmwareWatch, Mistakes, VbikeError, VirtualBike,
                           mounted)

S = SCHEMA.enums["status"]


def test_mounting_rotation_about_z():
    c = (100, -200, 16384, -1500, 30, -40, 7)
    assert mounted(c, 0.0) == c and mounted(c, 360.0) == c
    assert mounted(c, 180.0) == (-100, 200, 16384, -1500, -30, 40, 7)    # X back, Y right: roll reads backwards
    assert mounted(c, 90.0) == (-200, -100, 16384, -1500, -40, -30, 7)    # chip X = bike's Y (left)
    assert mounted((32767, 32767, 0, 0, 0, 0, 0), 45.0)[0] == 32767      # the registers saturate, never wrap


def tel(seq, status):
    return encode("TELEMETRY", seq=seq, time_ms=0, phi_deg=0, phi_ref_deg=0, gyro_rate_dps=0, gyro_bias_dps=0,
                  delta_deg=0, delta_ref_deg=0, motor_cmd=0, critic_r=0, loop_load_pct=0, status=status, mode=1,
                  faults=0, rx_rejected=0, overruns=0)


def test_firmware_watch_sees_arming_from_either_side_of_the_line():
    w = FirmwareWatch()
    w.feed(tel(0, S["IMU_OK"]), b"")
    assert not w.armed and w.arm_edges == 0
    # the client's ARM, then the firmware's ACK of that seq: armed before any TELEMETRY says so
    w.feed(b"", encode("COMMAND", seq=7, command="ARM"))
    w.feed(encode("ACK", seq=1, request_id=SCHEMA.message("COMMAND").id, request_seq=7), b"")
    assert w.armed and w.arm_edges == 1
    w.feed(tel(2, S["ARMED"] | S["IMU_OK"]), b"")
    assert w.arm_edges == 1                       # still the same arming
    w.feed(tel(3, S["IMU_OK"]), b"")
    assert not w.armed
    # a refused ARM is not an arming; nor is the ACK of another command that reuses the seq
    w.feed(b"", encode("COMMAND", seq=8, command="ARM"))
    w.feed(encode("ERROR", seq=4, request_id=SCHEMA.message("COMMAND").id, request_seq=8, code=4, detail=1), b"")
    w.feed(b"", encode("COMMAND", seq=8, command="DISARM"))
    w.feed(encode("ACK", seq=5, request_id=SCHEMA.message("COMMAND").id, request_seq=8), b"")
    assert not w.armed and w.arm_edges == 1
    # a reset (VERSION with nonce 0) disarms; a half frame split over two feeds still decodes
    w.feed(tel(6, S["ARMED"]), b"")
    frame = encode("VERSION", seq=0, nonce=0, protocol_version=1, schema_hash=0, fw_major=0, fw_minor=1, fw_patch=0,
                   variant=0, loop_rate_hz=1000, reset_cause=2, param_source=0, uptime_ms=0, param_count=0)
    w.feed(frame[:5], b"")
    w.feed(frame[5:], b"")
    assert not w.armed and w.resets == 1 and w.version.loop_rate_hz == 1000


@pytest.fixture
def bike(request):
    """A vbike on the virtual UNO in lockstep, not paced (fast, deterministic); the bike build from tests/hil."""
    made = []

    def make(sc=None, **kw):
        elf = request.getfixturevalue("bike_elf_here")
        b = VirtualBike(sc or Scenario(name="t", speed_kmh=10.0, phi0_deg=-5.0), elf, realtime=False, **kw)
        made.append(b)
        return b
    yield make
    for b in made:
        b.close()


@pytest.fixture(scope="session")
def bike_elf_here(tmp_path_factory):
    import shutil
    from pathlib import Path
    from bikectl.build import build
    repo = Path(__file__).resolve().parents[2]
    proj = tmp_path_factory.mktemp("vbike_fw") / "uno"
    proj.mkdir()
    shutil.copy(repo / "platformio.ini", proj / "platformio.ini")
    shutil.copytree(repo / "firmware", proj / "firmware", ignore=shutil.ignore_patterns(".pio", "bench"))
    res = build("uno", proj)
    assert res.elf is not None, res.output[-2000:]
    return res.elf


def steps(bike, n):
    for _ in range(n):
        bike.step()


def test_held_until_armed_then_pushed_falls_and_is_picked_up(bike):
    """The firmware armed over the bike's own pty (bikectl.link, stepped in this thread: no pacing needed):
    the bike lets go at the ARM, balances, a hard push throws it down, it lies at the fall limit where the
    firmware's fall detection trips, and a pick-up holds it again until the next ARM."""
    from bikectl.link import Link
    b = bike()
    with Link(b.port) as link:
        steps(b, 700)                              # reset at the open, boot, 256 still samples for the gyro
        assert b.state == HELD and b.plant.phi_rad == pytest.approx(math.radians(-5)) and b.watch.version
        with pytest.raises(VbikeError, match="held"):
            b.push(10.0)
        link.send("COMMAND", command="ARM")
        for _ in range(50):
            b.step()
            if b.state == RIDING:
                break
        assert b.state == RIDING and b.watch.armed
        steps(b, 1500)
        assert abs(b.plant.phi_rad) < math.radians(1.0)       # balanced from -5 deg
        b.push(40.0, 0.5)
        for _ in range(3000):
            b.step()
            if b.state == FALLEN:
                break
        assert b.state == FALLEN and b.plant.phi_rad == pytest.approx(math.radians(45))
        steps(b, 300)                              # lying still; the firmware sees it and disarms
        assert b.plant.phi_rad == pytest.approx(math.radians(45)) and not b.watch.armed
        assert "FALL" in b.status()["firmware_faults"]
        with pytest.raises(VbikeError, match="pick it up"):
            b.push(10.0)
        b.pick_up()
        steps(b, 10)
        assert b.state == HELD and b.plant.phi_rad == pytest.approx(math.radians(-5)) and b.plant.delta_rad == 0.0
        assert b.stats.falls == 1 and b.stats.releases == 1 and b.stats.pushes == 1


def test_control_socket_answers(bike, tmp_path):
    b = bike(pty=tmp_path / "p")
    server = ControlServer(b)
    try:
        client = VbikeClient(tmp_path / "p.ctl", timeout=5)

        def ask(line):
            # the server answers between steps: step the bike while the client waits, as serve() does
            import threading
            out = {}
            t = threading.Thread(target=lambda: out.update(r=_try(client.request, line)))
            t.start()
            while t.is_alive():
                b.step()
                server.poll()
            return out["r"]
        assert ask("ping") == "vbike"
        st = json.loads(ask("status"))
        assert st["state"] == "held" and st["port"] == str(tmp_path / "p") and st["speed_kmh"] == 10.0
        assert ask("speed 12.5") == "speed 12.5 km/h" and b.speed_kmh == 12.5
        assert ask("speed-by -20") == "speed 0 km/h"
        assert isinstance(ask("speed 41"), ClientError) and "0 to 40 km/h" in str(ask("speed 41"))
        assert "held" in str(ask("push 10"))
        assert "numbers expected" in str(ask("push ten"))
        assert "unknown request" in str(ask("fly"))
        assert ask("pick-up").startswith("picked up")
        # the registry socket by the pty's own name answers too
        assert VbikeClient(server.paths[1]).path.exists()
    finally:
        server.close()
    assert not (tmp_path / "p.ctl").exists()


def _try(f, *a):
    try:
        return f(*a)
    except ClientError as e:
        return e


def test_a_stale_socket_is_replaced_and_a_file_is_not(bike, tmp_path):
    stale = tmp_path / "q.ctl"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.bind(str(stale))
    s.close()                      # a socket file nobody listens on: a vbike that died
    b = bike(pty=tmp_path / "q")
    server = ControlServer(b)
    server.close()
    (tmp_path / "r.ctl").write_text("mine")
    b2 = bike(pty=tmp_path / "r")
    with pytest.raises(VbikeError, match="not a control socket"):
        ControlServer(b2)
    assert (tmp_path / "r.ctl").read_text() == "mine"


def test_bad_options_are_refused(bike):
    with pytest.raises(VbikeError, match="speed must be"):
        bike(speed_kmh=-1)
    from hil_sim.scenario import get_scenario
    from pathlib import Path
    link = get_scenario(str(Path(__file__).resolve().parents[2] / "hil_sim/fault_scenarios/link_loss.toml"))
    with pytest.raises(VbikeError, match="HIL frames"):
        bike(link)
    assert Mistakes(reverse_motor=True, imu_yaw_deg=180, imu_address=0x69).names() == [
        "motor leads reversed", "IMU rotated 180 deg about Z", "IMU at address 0x69"]
