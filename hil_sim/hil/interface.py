"""What every firmware in the loop offers run_hil, and the names they share: the firmware's constants, the
reply of one tick, the error a run raises, the host protocol (imported lazily: bikectl is the host package).

A firmware in the loop (VunoHil, VunoPeripherals, PortHil in .link; TwinHil in .twin) has `boot()`,
`request(name, reply=..., **fields)`, `tick(k, counts, encoder, fault_bits, corrupt)`, `idle()`,
`telemetry()`, `consequents()`, `stats()`, `close()`, a `name` and `deterministic`.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

F_CPU = 16_000_000
MOTOR_TOP = 799                # Timer1 TOP: HIL_ACTUATOR.duty 0..799


class HilError(RuntimeError):
    """The firmware in the loop did not do what the run needs (no reply, refused a parameter, ...)."""


def host_protocol():
    """The host protocol (bikectl is the host package; hil_sim imports it lazily)."""
    from bikectl.protocol import SCHEMA, FrameDecoder, encode
    return SCHEMA, FrameDecoder, encode


@dataclass
class TickReply:
    duty: float                  # 0..1
    direction: int
    status: int
    latency_s: Optional[float]   # frame sent -> reply complete (simulated s on the vuno, wall s on a port)


def read_consequents(fw):
    """The firmware's current consequents (9 rules x (a0, a1, a2)) through CONSEQUENTS_GET."""
    table = []
    for g in range(3):
        m = fw.request("CONSEQUENTS_GET", reply=("CONSEQUENTS", "ERROR"), group=g)
        if m.name != "CONSEQUENTS":
            raise HilError(f"the firmware refused CONSEQUENTS_GET {g}")
        table += [list(m.a[3 * i:3 * i + 3]) for i in range(3)]
    return table
