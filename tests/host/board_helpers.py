"""Helpers of the host-tool tests (ports, connection, flash, params): the repository's `uno` firmware built
once per test run from a private copy of the tree, the virtual UNO around it (free-running, or lockstep
ticked by a thread so that the firmware sees a live IMU and can calibrate and arm), and the far end of a
pty pair for the error paths a real firmware cannot produce on demand."""
from __future__ import annotations

import os
import random
import select
import shutil
import threading
from pathlib import Path

from bikectl.build import build
from bikectl.protocol import SCHEMA, FrameDecoder, encode
from hil_sim.vuno import VirtualUno

REPO = Path(__file__).resolve().parents[2]
_BUILT = {}


def uno_build(tmp_root: Path, env: str = "uno"):
    """BuildResult of `env` built from a copy of platformio.ini + firmware/ (once per test session)."""
    if env not in _BUILT:
        proj = tmp_root / f"host_fw_{env}"
        if proj.exists():
            shutil.rmtree(proj)
        proj.mkdir(parents=True)
        shutil.copy(REPO / "platformio.ini", proj / "platformio.ini")
        shutil.copytree(REPO / "firmware", proj / "firmware", ignore=shutil.ignore_patterns(".pio", "bench"))
        _BUILT[env] = build(env, proj)
    return _BUILT[env]


def free_running(firmware=None, **kw) -> VirtualUno:
    kw.setdefault("wall_timeout", 180)
    return VirtualUno(firmware, lockstep=False, **kw)


class TickedUno:
    """The firmware in lockstep on the virtual UNO, advanced by a thread in 2 ms steps with a noisy level
    IMU (a constant sample would be IMU_STALE), so a host tool can talk to it on `port` as to a board."""

    def __init__(self, elf, **kw):
        self.uno = VirtualUno(elf, **kw)
        self.port = self.uno.port
        self.rng = random.Random(7)
        self._stop = threading.Event()
        self.error = None
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _imu(self):
        r = self.rng.randint
        return (r(-8, 8), r(-8, 8), 16384 + r(-8, 8), -1500 + r(-3, 3), 20 + r(-3, 3), r(-3, 3), r(-3, 3))

    def _run(self):
        try:
            while not self._stop.is_set():
                self.uno.step(16_000_000 // 500, imu=self._imu(), encoder=0)
        except Exception as e:  # reported by close()
            self.error = e

    def close(self):
        self._stop.set()
        self._thread.join(10)
        self.uno.close()
        if self.error:
            raise self.error

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def pty_pair():
    """(master fd, slave fd, slave path) of a fresh pseudo-terminal."""
    master, slave = os.openpty()
    return master, slave, os.ttyname(slave)


class PtyPeer(threading.Thread):
    """The far end of a pty: answers HELLO with `version` fields (or with `garbage` bytes)."""

    def __init__(self, fd, schema_hash=SCHEMA.schema_hash, protocol_version=SCHEMA.version, garbage=None):
        super().__init__(daemon=True)
        self.fd, self.hash, self.protocol_version, self.garbage = fd, schema_hash, protocol_version, garbage
        self.dec = FrameDecoder(accept=[m.name for m in SCHEMA.messages if m.direction == "to_fw"])
        self.stop = False
        self.hellos = 0

    def run(self):
        while not self.stop:
            r, _, _ = select.select([self.fd], [], [], 0.05)
            if not r:
                continue
            try:
                data = os.read(self.fd, 256)
            except OSError:
                return
            for m in self.dec.feed(data):
                if m.name != "HELLO":
                    continue
                self.hellos += 1
                if self.garbage is not None:
                    os.write(self.fd, self.garbage)
                else:
                    os.write(self.fd, encode(
                        "VERSION", nonce=m.nonce, protocol_version=self.protocol_version, schema_hash=self.hash,
                        fw_major=0, fw_minor=1, fw_patch=0, variant="BIKE", loop_rate_hz=500,
                        reset_cause="EXTERNAL", param_source="EEPROM", uptime_ms=1, param_count=len(SCHEMA.params)))


def run_denied(code: str, device: str):
    """Run python `code` in a process that may not open `device`: as a normal user, the device made
    mode 000; as root (CI containers), the device given to uid 65534 and the process run by setpriv without
    capabilities (root's CAP_DAC_OVERRIDE would open anything)."""
    import shutil
    import subprocess
    import sys
    cmd = [sys.executable, "-c", code]
    if os.geteuid() == 0:
        setpriv = shutil.which("setpriv")
        if not setpriv:
            import pytest
            pytest.skip("running as root without setpriv (util-linux): cannot drop CAP_DAC_OVERRIDE")
        os.chown(device, 65534, 65534)
        os.chmod(device, 0o600)
        cmd = [setpriv, "--bounding-set=-all", "--inh-caps=-all"] + cmd
    else:
        os.chmod(device, 0)
    return subprocess.run(cmd, capture_output=True, text=True, timeout=60)
