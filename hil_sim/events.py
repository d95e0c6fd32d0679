"""Timed fault events of a scenario (`[[fault]]` tables in a scenario file), for firmware-in-the-loop runs.

    [[fault]]
    kind = "imu_frozen"      # one of FAULT_KINDS
    start_s = 0.2            # seconds after release
    duration_s = 0.5         # omitted: to the end of the run
    counts = 40              # encoder_glitch only: the jump in encoder counts (x4)
    roll_torque_Nm = 5.0     # push only
    speed_kmh = 6.0          # speed_change only (the new speed; duration_s does not apply)

`push` and `speed_change` are physics, not firmware faults: scenario.py turns them into the scenario's
[[disturbance]] and [[speed_change]], so the double-precision reference loop runs them too. The others act
only on what the firmware sees or drives (sensor words, encoder count, motor, link), so only `bikectl hil`
runs them; `bikectl sim` ignores them (and says so in docs/hil.md).

What the firmware must do about each one (its documented safe state, docs/firmware.md "Safety") is in
EXPECTED: the fault bit it latches and how many control ticks after the onset the motor must be off.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

FAULT_KINDS = {
    "imu_dropout": "the MPU6050 returns all-zero data (a supply glitch restarted it asleep)",
    "imu_frozen": "the MPU6050's data registers stop updating (HIL_SENSOR.fault_inject IMU_FROZEN)",
    "i2c_failure": "the MPU6050 does not answer on the bus (HIL_SENSOR.fault_inject IMU_NACK)",
    "encoder_glitch": "the encoder count jumps by `counts` (missed or extra edges) and stays off",
    "motor_stall": "the motor gives no torque (stalled gearbox, dead H-bridge)",
    "push": "a lateral push: a roll torque of `roll_torque_Nm` for `duration_s`",
    "link_loss": "no HIL_SENSOR frame reaches the firmware (the motor keeps its last output)",
    "corrupt_frames": "every HIL_SENSOR frame arrives with one byte changed (CRC fails)",
    "speed_change": "the forward speed becomes `speed_kmh`",
}

#: kinds that scenario.py turns into the scenario's own disturbance / speed_change
PHYSICAL_KINDS = ("push", "speed_change")

#: kinds that only exist on the HIL link (not in the --peripherals mode, which has no HIL frames)
LINK_KINDS = ("link_loss", "corrupt_frames")


@dataclass(frozen=True)
class Expectation:
    """The firmware's documented reaction: `fault` latched (a name of the schema's fault enum) and the motor
    off within `deadline_ticks` control ticks of the onset. `fault` None: the firmware cannot see this fault;
    the safe end is then its fall detection (FALL, motor off in the tick it trips) if the bike goes down."""
    fault: Optional[str]
    deadline_ticks: Optional[int]
    why: str


def expectation(kind: str, imu_timeout_ms: int = 20, hil_timeout_ms: int = 200, loop_rate_hz: int = 500) -> Expectation:
    tick_ms = 1000.0 / loop_rate_hz
    stale = int(math.ceil(imu_timeout_ms / tick_ms)) + 1
    link = int(math.ceil(hil_timeout_ms / tick_ms)) + 2
    table = {
        "i2c_failure": Expectation("IMU_ABSENT", 1, "a failed bus read disarms in the same tick"),
        "imu_frozen": Expectation("IMU_STALE", stale, f"identical bursts for imu_timeout_ms ({imu_timeout_ms} ms)"),
        "imu_dropout": Expectation("IMU_STALE", stale, f"all-zero (identical) bursts for imu_timeout_ms ({imu_timeout_ms} ms)"),
        "link_loss": Expectation("HIL_TIMEOUT", link, f"no HIL_SENSOR for hil_timeout_ms ({hil_timeout_ms} ms)"),
        "corrupt_frames": Expectation("HIL_TIMEOUT", link, f"bad frames are rejected: no good HIL_SENSOR for {hil_timeout_ms} ms"),
        "encoder_glitch": Expectation(None, None, "not detectable (a valid count); FALL if the bike goes down"),
        "motor_stall": Expectation(None, None, "not detectable without current sensing; FALL when the bike goes down"),
        "push": Expectation(None, None, "a disturbance: balanced, or FALL"),
        # a scenario (fault_scenarios/push_fall.toml) whose push no controller recovers from: the fall path
        "push_fall": Expectation(None, None, "a push beyond recovery: FALL, the motor off in the tick it is seen"),
        "speed_change": Expectation(None, None, "a disturbance: balanced, or FALL"),
    }
    return table[kind]


@dataclass(frozen=True)
class Fault:
    kind: str
    start_s: float
    duration_s: Optional[float] = None   # None: until the end of the run
    counts: int = 0                      # encoder_glitch
    roll_torque_Nm: float = 0.0          # push
    speed_kmh: Optional[float] = None    # speed_change

    def active(self, t_s: float) -> bool:
        return t_s >= self.start_s and (self.duration_s is None or t_s < self.start_s + self.duration_s)


class FaultState:
    """What the faults active at time t do, as the HIL loop asks for it each tick."""

    def __init__(self, faults):
        self.faults = tuple(f for f in faults if f.kind not in PHYSICAL_KINDS)

    def active(self, t_s: float) -> set:
        return {f.kind for f in self.faults if f.active(t_s)}

    def encoder_offset(self, t_s: float) -> int:
        return sum(f.counts for f in self.faults if f.kind == "encoder_glitch" and f.active(t_s))

    def first_onset(self) -> Optional[float]:
        return min((f.start_s for f in self.faults), default=None)


def fault_from_dict(item: dict, where: str, expect) -> Fault:
    """Validate one [[fault]] table (expect: scenario._expect, so errors read like the rest of the file)."""
    from .scenario import ScenarioError
    allowed = {"kind", "start_s", "duration_s", "counts", "roll_torque_Nm", "speed_kmh"}
    unknown = sorted(set(item) - allowed)
    if unknown:
        raise ScenarioError(f"{where}: unknown field(s) {', '.join(map(repr, unknown))}; allowed: {', '.join(sorted(allowed))}")
    if "kind" not in item:
        raise ScenarioError(f"{where}: missing field 'kind' (one of {', '.join(FAULT_KINDS)})")
    kind = expect(where, "kind", item["kind"], str, choices=tuple(FAULT_KINDS))
    start = expect(where, "start_s", item.get("start_s", 0.0), float, nonneg=True)
    dur = expect(where, "duration_s", item["duration_s"], float, positive=True) if "duration_s" in item else None
    kw = {}
    if kind == "encoder_glitch":
        if "counts" not in item:
            raise ScenarioError(f"{where}: an encoder_glitch needs 'counts' (the jump, in x4 counts)")
        kw["counts"] = expect(where, "counts", item["counts"], int)
    elif kind == "push":
        if "roll_torque_Nm" not in item or dur is None:
            raise ScenarioError(f"{where}: a push needs 'roll_torque_Nm' and 'duration_s'")
        kw["roll_torque_Nm"] = expect(where, "roll_torque_Nm", item["roll_torque_Nm"], float)
    elif kind == "speed_change":
        if "speed_kmh" not in item:
            raise ScenarioError(f"{where}: a speed_change needs 'speed_kmh'")
        kw["speed_kmh"] = expect(where, "speed_kmh", item["speed_kmh"], float, nonneg=True)
    for key in ("counts", "roll_torque_Nm", "speed_kmh"):
        if key in item and key not in kw:
            raise ScenarioError(f"{where}: '{key}' does not apply to a {kind}")
    return Fault(kind=kind, start_s=start, duration_s=dur, **kw)
