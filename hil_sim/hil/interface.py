"""What every firmware in the loop offers run_hil, and the names they share: the firmware's constants, the
reply of one tick, the error a run raises, the host protocol (imported lazily: bikectl is the host package).

A firmware in the loop (VunoHil, VunoPeripherals, PortHil in .link; TwinHil in .twin) has `boot()`,
`request(name, reply=..., **fields)`, `tick(k, counts, encoder, fault_bits, corrupt)`, `idle()`,
`telemetry()`, `consequents()`, `stats()`, `close()`, a `name` and `deterministic`.
"""
from __future__ import annotations

import math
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


TABLE_Q = 22  # the firmware's consequents are FXQ_A words: round(a 2^22) (firmware/core/fixed.h)
TABLE_LIMIT = 500.0  # FuzzyQ::set_consequent's and CONSEQUENTS_SET's +-500


def table_words(table):
    """The 27 FXQ_A words of a 9 x (a0, a1, a2) table, as CONSEQUENTS_SET carries them (fx::from_real's
    rounding: floor(a 2^22 + 0.5)); HilError naming the value if one is not a finite number within +-500."""
    rows = [list(r) for r in table]
    if len(rows) != 9 or any(len(r) != 3 for r in rows):
        raise HilError("consequents must be 9 rules of (a0, a1, a2)")
    words = []
    for j, r in enumerate(rows):
        for m, v in enumerate(r):
            v = float(v)
            if not math.isfinite(v) or abs(v) > TABLE_LIMIT:
                raise HilError(f"consequent a{m} of rule {j} is {v}: it must be a finite number within "
                               f"+-{TABLE_LIMIT:g} (the firmware's table)")
            words.append(math.floor(v * (1 << TABLE_Q) + 0.5))
    return words


def write_consequents(fw, table) -> None:
    """Set the firmware's initial (and current) consequents through CONSEQUENTS_SET: 9 rules x (a0, a1, a2),
    one frame a rule, sent as the firmware's FXQ_A words (table_words)."""
    words = table_words(table)
    for j in range(9):
        m = fw.request("CONSEQUENTS_SET", reply=("ACK", "ERROR"), rule=j, a=words[3 * j:3 * j + 3])
        if m.name != "ACK":
            err = host_protocol()[0].enum_name("error", m.code)
            raise HilError(f"the firmware refused CONSEQUENTS_SET of rule {j}: {err} (a{m.detail})")


def read_consequents(fw):
    """The firmware's current consequents (9 rules x (a0, a1, a2)) through CONSEQUENTS_GET."""
    table = []
    for g in range(3):
        m = fw.request("CONSEQUENTS_GET", reply=("CONSEQUENTS", "ERROR"), group=g)
        if m.name != "CONSEQUENTS":
            raise HilError(f"the firmware refused CONSEQUENTS_GET {g}")
        table += [list(m.a[3 * i:3 * i + 3]) for i in range(3)]
    return table
