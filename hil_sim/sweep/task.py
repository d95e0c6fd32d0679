"""One run of a sweep, as a worker gets it and gives it back: a Task in, one row out.

A Task carries everything the run needs and nothing of the machine that made it: the base scenario, the
point, the controller, the engine, and for the firmware in the loop the firmware itself (FirmwareBlob: the
ELF's bytes and their sha256). A worker writes the firmware into its temporary directory once, checks the hash,
and keeps one virtual UNO per firmware for every run it is given (power-cycled before each run, which gives
the run a fresh process would: tests/hil/test_sweep_hil.py). The runs themselves are the project's one HIL
runner (hil_sim.hil.run_hil) and reference loop (hil_sim.loop.run_scenario), as `bikectl hil` and
`bikectl sim` run them.

Engines (the `engine` column):
- `reference`: the double-precision reference loop on the scenario as it is (`bikectl sim`);
- `reference_motor`: the same loop on the scenario as the firmware runs it (motor and MPU6050: the
  reference beside a firmware row, `--compare-reference`; hil_sim.hil.reference_run);
- `hil`: the uno_hil build on the virtual UNO, HIL frames (`bikectl hil`);
- `hil_peripherals`: the bike build at register level (`bikectl hil --peripherals`).
"""
from __future__ import annotations

import hashlib
import json
import os
import tempfile
import threading
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from ..events import LINK_KINDS, PHYSICAL_KINDS
from ..scenario import Scenario
from .points import point_scenario, scenario_fields

ENGINES = ("reference", "reference_motor", "hil", "hil_peripherals")
HIL_ENGINES = ("hil", "hil_peripherals")
FIRMWARE_ENV = {"hil": "uno_hil", "hil_peripherals": "uno"}


@dataclass(frozen=True)
class FirmwareBlob:
    """A firmware as shipped to workers: the ELF's bytes, their sha256 and the build it is."""
    env: str
    data: bytes
    sha256: str

    @classmethod
    def from_file(cls, env: str, path) -> "FirmwareBlob":
        data = Path(path).read_bytes()
        return cls(env, data, hashlib.sha256(data).hexdigest())

    def materialize(self) -> Path:
        """The ELF in this machine's temporary directory (written once per hash, checked)."""
        if hashlib.sha256(self.data).hexdigest() != self.sha256:
            raise ValueError(f"firmware {self.env}: the bytes do not match their sha256 {self.sha256[:12]}")
        d = Path(tempfile.gettempdir()) / "bikectl-sweep-firmware"
        d.mkdir(parents=True, exist_ok=True)
        path = d / f"{self.sha256}.elf"
        if not path.is_file() or hashlib.sha256(path.read_bytes()).hexdigest() != self.sha256:
            tmp = d / f"{self.sha256}.{os.getpid()}.{threading.get_ident()}.tmp"
            tmp.write_bytes(self.data)
            os.replace(tmp, path)
        return path


@dataclass(frozen=True)
class Task:
    base: Scenario
    point: dict
    controller: str
    engine: str
    firmware_sha256: Optional[str] = None   # the firmware the run needs (hil engines); its bytes travel beside

    def scenario(self) -> Scenario:
        return point_scenario(self.base, self.point, self.controller)

    @property
    def key(self) -> str:
        """The run's identity for --resume: a hash of the whole scenario it runs, the controller, the
        engine and the firmware's hash (a rebuilt firmware is a new run)."""
        spec = {"scenario": asdict(self.scenario()), "controller": self.controller, "engine": self.engine,
                "firmware_sha256": self.firmware_sha256}
        return hashlib.sha256(json.dumps(spec, sort_keys=True, default=str).encode()).hexdigest()[:32]


def not_applicable(task: Task) -> Optional[str]:
    """Why this engine cannot run this controller on this scenario (the row is then not a failure), or None."""
    sc = task.scenario()
    firmware_faults = [f.kind for f in sc.faults if f.kind not in PHYSICAL_KINDS]
    if task.engine in HIL_ENGINES:
        if task.controller not in ("critic", "fis"):
            return "the firmware carries the critic and the fixed FIS, not the LQR"
        if task.engine == "hil_peripherals" and any(k in LINK_KINDS for k in firmware_faults):
            return "link faults act on HIL frames, which the bike build at register level does not use"
        return None
    if firmware_faults:
        return f"{', '.join(firmware_faults)} acts on the firmware's inputs: only the firmware in the loop runs it"
    motor = task.engine == "reference_motor" or sc.actuator != "ideal" or sc.sensors != "ideal"
    if task.controller == "lqr" and motor:
        return "the LQR yardstick runs with the ideal actuator and the true state only (no motor mode)"
    return None


# ------------------------------------------------------------------------------------------ worker state
_local = threading.local()     # per worker thread: {sha256: (VirtualUno, elf path)}


def _uno_for(blob: FirmwareBlob):
    from ..vuno import VirtualUno
    cache = getattr(_local, "unos", None)
    if cache is None:
        cache = _local.unos = {}
    got = cache.get(blob.sha256)
    if got is not None and got.poll() is None:
        got.power_cycle()
        return got
    uno = VirtualUno(blob.materialize())
    uno.power_cycle()           # every run starts the same way, first or not
    cache[blob.sha256] = uno
    return uno


def _drop_uno(blob: FirmwareBlob) -> None:
    cache = getattr(_local, "unos", {})
    uno = cache.pop(blob.sha256, None)
    if uno is not None:
        uno.close()


def close_worker_unos() -> None:
    """End this thread's virtual UNOs (a serial sweep does it at the end; worker processes at exit)."""
    for sha in list(getattr(_local, "unos", {})):
        _local.unos.pop(sha).close()


# ------------------------------------------------------------------------------------------ one run
def _metrics_row(m) -> dict:
    ok = bool(m.balanced and m.settling_time_s is not None)
    return {"outcome": "success" if ok else "failed", "success": ok, "balanced": bool(m.balanced),
            "settling_time_s": m.settling_time_s, "overshoot_deg": m.overshoot_deg,
            "rms_error_deg": m.rms_error_deg, "max_abs_roll_deg": m.max_abs_roll_deg}


EMPTY_METRICS = {"settling_time_s": None, "overshoot_deg": None, "rms_error_deg": None, "max_abs_roll_deg": None}
EMPTY_SAFETY = {"fault_latched": None, "faults": None, "motor_off_tick": None, "fell_at_tick": None,
                "armed_at_end": None, "late_ticks": None}


def run_task(task: Task, blob: Optional[FirmwareBlob] = None) -> dict:
    """Run one task and return its row (hil_sim.sweep.results.COLUMNS). Never raises for a run that cannot
    be done: the row says `not_applicable` or `error` and why."""
    from ..hil import HilError
    from ..vuno import VunoError
    sc = task.scenario()
    if task.engine != "reference":
        from ..hil import motor_scenario
        sc = motor_scenario(sc)      # what the firmware runs (and the reference beside it): motor, MPU6050
    row = {"run_key": task.key, "engine": task.engine, "controller": task.controller,
           **scenario_fields(sc, task.point), "firmware_sha256": task.firmware_sha256}
    why = not_applicable(task)
    if why is not None:
        return {**row, "outcome": "not_applicable", "success": False, "balanced": None, **EMPTY_METRICS,
                **EMPTY_SAFETY, "error": why}
    try:
        if task.engine in HIL_ENGINES:
            if blob is None or blob.sha256 != task.firmware_sha256:
                raise ValueError("the task's firmware did not come with it")
            res = _run_hil(task, sc, blob)
            s, st = res.safety, res.stats
            safety = {"fault_latched": bool(s["fault_latched"]), "faults": ",".join(s["faults"]),
                      "motor_off_tick": s["motor_off_tick"], "fell_at_tick": s["fell_at_tick"],
                      "armed_at_end": bool(s["armed_at_end"]), "late_ticks": st.get("late_ticks")}
        else:
            from ..loop import run_scenario
            res = run_scenario(sc)
            safety = dict(EMPTY_SAFETY)
        return {**row, **_metrics_row(res.metrics), **safety, "error": None}
    except (ValueError, HilError, VunoError, np.linalg.LinAlgError, FloatingPointError) as exc:
        if task.engine in HIL_ENGINES and blob is not None:
            _drop_uno(blob)      # whatever state it is in, the next run gets a new one
        return {**row, "outcome": "error", "success": False, "balanced": None, **EMPTY_METRICS, **EMPTY_SAFETY,
                "error": f"{type(exc).__name__}: {exc}"}


def _run_hil(task: Task, sc: Scenario, blob: FirmwareBlob):
    from ..hil import VunoHil, VunoPeripherals, run_hil
    uno = _uno_for(blob)
    fw = VunoHil(uno=uno) if task.engine == "hil" else VunoPeripherals(uno=uno)
    return run_hil(sc, fw, task.controller)
