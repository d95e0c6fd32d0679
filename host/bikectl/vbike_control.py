"""The virtual bike's side channel: a control socket beside its port, for what a person does to a real bike
(push it, pick it up, change its speed), never the bike's own protocol (docs/vbike.md).

    from bikectl.vbike_control import find_vbike
    bike = find_vbike("/tmp/bike")          # None unless a `bikectl vbike` serves that port
    bike.push(20.0, 0.2); bike.pick_up(); bike.set_speed(8.0); bike.status()

One text line per request, one reply line (`ok ...` or `err why`), as the virtual UNO's command channel.
The server is hil_sim.vbike (it imports the paths from here: imports run downward, bikectl never imports
hil_sim for this). Where the socket lives: `PORT.ctl` beside a port path the vbike was given (`--pty PATH`),
and always under the per-user run directory by the pty's own name (/dev/pts/N -> .../pts-N.ctl), so a client
given either the symlink or the /dev/pts path finds it.
"""
from __future__ import annotations

import json
import os
import socket
import tempfile
from pathlib import Path
from typing import Optional

from .errors import BikectlError

SUFFIX = ".ctl"
TIMEOUT_S = 2.0        # the vbike answers between physics steps: well under 0.1 s unless the machine stalls
PUSH_NM = 10.0         # the keyboard's push: swings the balanced bike about 5.5 deg at 10 km/h, rejected (20 N m is near
                       # what it recovers from: 23-25 deg of roll, the fall limit 35)
PUSH_S = 0.2
# Keys of `bikectl monitor` on a virtual bike (stripped from matplotlib's shortcuts with the monitor's own)
KEYS = {"]": f"push right ({PUSH_NM:g} N m, {PUSH_S:g} s)", "[": f"push left ({PUSH_NM:g} N m, {PUSH_S:g} s)",
        "u": "pick the bike up (held at its start roll until the next arm)", "+": "speed +1 km/h",
        "-": "speed -1 km/h"}


class VbikeError(BikectlError):
    """No virtual bike answers there, or it refused the request."""


def run_dir() -> Path:
    """Per-user directory of the vbike sockets: $XDG_RUNTIME_DIR/bikectl-vbike, else /tmp/bikectl-vbike-UID."""
    base = os.environ.get("XDG_RUNTIME_DIR")
    if base and os.path.isdir(base):
        return Path(base) / "bikectl-vbike"
    return Path(tempfile.gettempdir()) / f"bikectl-vbike-{os.getuid()}"


def registry_path(pty_device: str) -> Path:
    """The socket registered under the pty's own name: /dev/pts/7 -> RUN_DIR/pts-7.ctl."""
    name = os.path.realpath(pty_device).strip("/").replace("/", "-")
    if name.startswith("dev-"):
        name = name[4:]
    return run_dir() / (name + SUFFIX)


def beside_path(port: str) -> Path:
    """The socket beside a port path given to the vbike: /tmp/bike -> /tmp/bike.ctl."""
    return Path(os.fspath(port) + SUFFIX)


def socket_paths(port: str) -> list[Path]:
    """Where a vbike serving `port` has its control socket, in the order a client tries them."""
    return [beside_path(port), registry_path(port)]


class VbikeClient:
    """Requests to one running vbike (a connection per request: the server stays simple, and a vbike
    restarted meanwhile is found again)."""

    def __init__(self, path: Path, timeout: float = TIMEOUT_S):
        self.path = Path(path)
        self.timeout = timeout

    def request(self, line: str) -> str:
        """Send one request line; the reply after 'ok ' ('' for a bare ok). VbikeError on err or no answer."""
        if "\n" in line:
            raise VbikeError("one request per line")
        try:
            with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
                s.settimeout(self.timeout)
                s.connect(os.fspath(self.path))
                s.sendall(line.encode() + b"\n")
                buf = b""
                while not buf.endswith(b"\n"):
                    chunk = s.recv(4096)
                    if not chunk:
                        break
                    buf += chunk
        except socket.timeout:
            raise VbikeError(f"the virtual bike at {self.path} did not answer within {self.timeout:g} s") from None
        except OSError as e:
            raise VbikeError(f"no virtual bike answers at {self.path}: {e.strerror or e}") from None
        reply = buf.decode(errors="replace").strip()
        if reply == "ok" or reply.startswith("ok "):
            return reply[3:]
        if reply.startswith("err "):
            raise VbikeError(f"the virtual bike refused {line.split()[0]!r}: {reply[4:]}")
        raise VbikeError(f"the virtual bike at {self.path} sent no valid reply to {line!r} (got {reply!r})")

    def status(self) -> dict:
        return json.loads(self.request("status"))

    def push(self, torque_Nm: float, duration_s: float = PUSH_S) -> str:
        return self.request(f"push {float(torque_Nm)!r} {float(duration_s)!r}")

    def pick_up(self) -> str:
        return self.request("pick-up")

    def set_speed(self, speed_kmh: float) -> str:
        return self.request(f"speed {float(speed_kmh)!r}")

    def change_speed(self, delta_kmh: float) -> str:
        return self.request(f"speed-by {float(delta_kmh)!r}")


def find_vbike(port: Optional[str]) -> Optional[VbikeClient]:
    """The vbike that serves `port`, or None (a real board, or nothing there). A socket file left by a
    vbike that died is not a vbike."""
    if not port:
        return None
    for path in socket_paths(port):
        if not path.exists():
            continue
        client = VbikeClient(path, timeout=0.5)
        try:
            client.request("ping")
        except VbikeError:
            continue
        client.timeout = TIMEOUT_S
        return client
    return None


def key_request(client: VbikeClient, key: str) -> Optional[str]:
    """The monitor's vbike keys: send what `key` means and return the vbike's reply (None: not a vbike key)."""
    if key == "]":
        return client.push(PUSH_NM, PUSH_S)
    if key == "[":
        return client.push(-PUSH_NM, PUSH_S)
    if key == "u":
        return client.pick_up()
    if key in ("+", "-"):
        return client.change_speed(1.0 if key == "+" else -1.0)
    return None
