"""Learning across episodes (issue 12, part 3): the critic's adapted consequents carried from one run of a
scenario to the next, as a bike would keep them from one ride to the next (docs/controllers.md, section 10).

One episode is one run of the scenario with the critic. After it the adapted consequents are read back
(CONSEQUENTS_GET), written as the firmware's initial table (CONSEQUENTS_SET) and saved with the parameters
(PARAM_SAVE: EEPROM, with the parameters' version and CRC), so that the next episode starts from them:

- `learn_firmware`: the firmware in the loop. On the virtual UNO every episode is a fresh boot with the same
  EEPROM file, so the next episode's table comes back from EEPROM (the saving is what carries it); on a real
  board (`port`) the board stays up and keeps it in RAM as well.
- `learn_reference`: the same episodes in the double-precision reference loop (`run_scenario`, motor mode),
  the table passed on directly.

The scenario's own `[controller_params] consequents` (a mis-tuned start: hil_sim/scenarios/mistuned.toml) is
the first episode's table only. Each `Episode` has the run's figures (RMS error, settling time, balanced),
its initial and final table, and the drift: how far the table has moved from the first episode's.
"""
from __future__ import annotations

import math
import tempfile
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable, Optional

import numpy as np

from .loop import RunResult, run_scenario
from .scenario import Scenario


@dataclass
class Episode:
    index: int                    # 1, 2, ...
    balanced: bool
    rms_error_deg: float
    settling_time_s: Optional[float]
    overshoot_deg: float
    initial: list                 # 9 x (a0, a1, a2) the episode started from
    final: list                   # ... and ended with (the next episode's initial)
    drift: float = 0.0            # max |final - the first episode's initial| over the 27 consequents

    def as_dict(self) -> dict:
        return {k: v for k, v in self.__dict__.items()}


@dataclass
class LearningCurve:
    scenario: str
    where: str                    # "reference", "virtual UNO", or the port
    episodes: list = field(default_factory=list)

    @property
    def rms(self) -> list:
        return [e.rms_error_deg for e in self.episodes]

    def converged_at(self, rel: float = 0.01) -> Optional[int]:
        """The first episode whose RMS error is within `rel` of the one before it (None if none is)."""
        r = self.rms
        for k in range(1, len(r)):
            if abs(r[k] - r[k - 1]) <= rel * r[k - 1]:
                return k + 1
        return None

    def monotone_until_converged(self, rel: float = 0.01) -> bool:
        """Episode k+1's RMS error is at most episode k's (within `rel` of it once converged)."""
        r = self.rms
        conv = self.converged_at(rel)
        for k in range(1, len(r)):
            if conv is not None and k + 1 > conv:
                if r[k] > r[k - 1] * (1 + rel):
                    return False
            elif r[k] > r[k - 1]:
                return False
        return True

    def as_dict(self) -> dict:
        return {"scenario": self.scenario, "where": self.where, "converged_at": self.converged_at(),
                "monotone_until_converged": self.monotone_until_converged(),
                "episodes": [e.as_dict() for e in self.episodes]}


def _table(a) -> list:
    return [[float(v) for v in row] for row in np.asarray(a, dtype=float).reshape(9, 3)]


def _episode(k: int, res: RunResult, initial, final, first) -> Episode:
    m = res.metrics
    drift = float(np.max(np.abs(np.asarray(final) - np.asarray(first))))
    return Episode(k, bool(m.balanced), float(m.rms_error_deg), m.settling_time_s, float(m.overshoot_deg),
                   _table(initial), _table(final), drift)


def _without_table(sc: Scenario) -> Scenario:
    params = {k: v for k, v in sc.controller_params.items() if k != "consequents"}
    return replace(sc, controller_params=params)


def learn_reference(sc: Scenario, episodes: int,
                    on_episode: Optional[Callable[[Episode], None]] = None) -> LearningCurve:
    """`episodes` runs of `sc` with the critic in the reference loop (motor mode), each from the last one's
    adapted table."""
    from .hil import motor_scenario
    if episodes < 1:
        raise ValueError("episodes must be at least 1")
    sc = motor_scenario(sc.with_controller("critic"))
    curve = LearningCurve(sc.name, "reference")
    table, first = None, None
    for k in range(1, episodes + 1):
        run = sc if table is None else replace(_without_table(sc), controller_params={
            **_without_table(sc).controller_params, "consequents": table})
        res = run_scenario(run)
        initial = res.config.consequents
        first = initial if first is None else first
        table = _table(res.final_consequents)
        curve.episodes.append(_episode(k, res, initial, table, first))
        if on_episode:
            on_episode(curve.episodes[-1])
    return curve


def learn_firmware(sc: Scenario, episodes: int, port: Optional[str] = None, elf=None,
                   eeprom_file: Optional[Path] = None,
                   on_episode: Optional[Callable[[Episode], None]] = None) -> LearningCurve:
    """`episodes` runs of `sc` with the critic on the firmware: the virtual UNO (uno_hil, a fresh boot per episode
    from `eeprom_file`, a temporary one by default) or a real UNO on `port`. After each episode the adapted table
    is written back (CONSEQUENTS_SET) and saved (PARAM_SAVE)."""
    from .hil import HilError, PortHil, VunoHil, firmware_elf, run_hil
    from .hil.interface import read_consequents, table_words, write_consequents
    if episodes < 1:
        raise ValueError("episodes must be at least 1")
    sc = sc.with_controller("critic")
    curve = LearningCurve(sc.name, port or "virtual UNO")
    tmp = None
    if port is None and eeprom_file is None:
        tmp = tempfile.TemporaryDirectory(prefix="bikectl-learn-")
        eeprom_file = Path(tmp.name) / "eeprom.bin"
    elf = elf or (None if port else firmware_elf("uno_hil"))
    board = PortHil(port) if port else None
    first = None
    try:
        for k in range(1, episodes + 1):
            fw = board or VunoHil(elf, eeprom_file=eeprom_file)
            try:
                # the scenario's table (a mis-tuned start) for the first episode; then the firmware's own, saved one
                res = run_hil(sc if k == 1 else _without_table(sc), fw)
                initial = res.config.consequents
                first = initial if first is None else first
                final = read_consequents(fw)
                # the run ends armed or disarmed (a fall disarms); the table is set and saved disarmed
                r = fw.request("COMMAND", command="DISARM")
                if r.name != "ACK":
                    raise HilError("the firmware refused DISARM after the episode")
                write_consequents(fw, final)
                r = fw.request("PARAM_SAVE", reply=("ACK", "ERROR"))
                if r.name != "ACK":
                    raise HilError("the firmware refused PARAM_SAVE: the learned table was not saved")
                # CONSEQUENTS reads back float32 of the words written: the same words
                if table_words(read_consequents(fw)) != table_words(final):
                    raise HilError("the firmware's table after CONSEQUENTS_SET is not the one written")
            finally:
                if board is None:
                    fw.close()   # the virtual UNO writes its EEPROM file as it exits
            curve.episodes.append(_episode(k, res, initial, final, first))
            if on_episode:
                on_episode(curve.episodes[-1])
    finally:
        if board is not None:
            board.close()
        if tmp is not None:
            tmp.cleanup()
    return curve


def plot_curve(curves, path) -> None:
    """RMS error and settling time per episode, and the consequents' drift (a1 and a2 of every rule against the
    episode), one line per curve (reference and firmware side by side)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    curves = list(curves)
    fig, ax = plt.subplots(2, 2, figsize=(10, 7))
    for c in curves:
        ks = [e.index for e in c.episodes]
        ax[0, 0].plot(ks, c.rms, "o-", label=c.where)
        ax[0, 1].plot(ks, [e.settling_time_s if e.settling_time_s is not None else math.nan for e in c.episodes],
                      "o-", label=c.where)
        for m, axis in ((1, ax[1, 0]), (2, ax[1, 1])):
            for j in range(9):
                series = [c.episodes[0].initial[j][m]] + [e.final[j][m] for e in c.episodes]
                axis.plot([0] + ks, series, "-", alpha=0.6, label=c.where if j == 0 else None)
    ax[0, 0].set(xlabel="episode", ylabel="RMS roll error (deg)", title="tracking error per episode")
    ax[0, 1].set(xlabel="episode", ylabel="settling time (s)", title="settling per episode (NaN: not settled)")
    ax[1, 0].set(xlabel="episode (0: the start)", ylabel="a1 (rad/rad)", title="consequents a1, every rule")
    ax[1, 1].set(xlabel="episode (0: the start)", ylabel="a2 (rad/(rad/tick))", title="consequents a2, every rule")
    for a in ax.flat:
        a.grid(True, alpha=0.3)
        a.legend(fontsize=8)
    fig.suptitle(f"learning across episodes: {curves[0].scenario}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
