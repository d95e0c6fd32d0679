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


# Learning stops at the first episode that does not improve the best RMS error so far by at least this share
# (docs/controllers.md, section 10, "When to stop"); the table kept is the one that started the best episode.
IMPROVE_REL = 0.01
SAVE_PERIODS = 1500  # the wait for PARAM_SAVE's reply, in control periods (3 s at 500 Hz)


@dataclass
class LearningCurve:
    scenario: str
    where: str                    # "reference", "virtual UNO", or the port
    episodes: list = field(default_factory=list)
    best: Optional[int] = None    # the episode whose initial table is kept (saved to the firmware)
    stopped_at: Optional[int] = None  # the episode that did not improve (learning stopped), None: ran them all
    fis: Optional[dict] = None    # the fixed FIS with the same initial table, same place (fis_beside)

    def kept_table(self) -> list:
        return self.episodes[self.best - 1].initial if self.best else None

    def advance(self, ep: Episode) -> bool:
        """Record episode `ep`; True if learning goes on from its final table, False if it stops (the episode
        did not improve the best RMS by IMPROVE_REL: the kept table is the best episode's initial one). The
        first episode (the mis-tuned start) is always taken."""
        self.episodes.append(ep)
        if self.best is not None:
            best = self.episodes[self.best - 1].rms_error_deg
            if not ep.balanced or ep.rms_error_deg > best * (1 - IMPROVE_REL):
                self.stopped_at = ep.index
                return False
        self.best = ep.index
        return True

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
                "monotone_until_converged": self.monotone_until_converged(), "best": self.best,
                "stopped_at": self.stopped_at, "fis": self.fis, "episodes": [e.as_dict() for e in self.episodes]}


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
    """Up to `episodes` runs of `sc` with the critic in the reference loop (motor mode), each from the last one's
    adapted table, until one does not improve (LearningCurve.advance)."""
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
        go_on = curve.advance(_episode(k, res, initial, table, first))
        if on_episode:
            on_episode(curve.episodes[-1])
        if not go_on:
            break
    return curve


def fis_beside(curve: LearningCurve, sc: Scenario, port: Optional[str] = None, elf=None) -> dict:
    """One run of `sc` with the fixed FIS and the same initial table where `curve` ran (the reference loop, the
    virtual UNO or the board on `port`): the comparison the learning curve is read against. Stored in curve.fis."""
    if curve.where == "reference":
        from .hil import motor_scenario
        res = run_scenario(motor_scenario(sc.with_controller("fis")))
    else:
        from .hil import PortHil, VunoHil, firmware_elf, run_hil
        fw = PortHil(port) if port else VunoHil(elf or firmware_elf("uno_hil"))
        try:
            res = run_hil(sc, fw, "fis")
        finally:
            fw.close()
    m = res.metrics
    curve.fis = {"balanced": bool(m.balanced), "rms_error_deg": float(m.rms_error_deg),
                 "settling_time_s": m.settling_time_s, "overshoot_deg": float(m.overshoot_deg)}
    return curve.fis


def learn_firmware(sc: Scenario, episodes: int, port: Optional[str] = None, elf=None,
                   eeprom_file: Optional[Path] = None,
                   on_episode: Optional[Callable[[Episode], None]] = None) -> LearningCurve:
    """`episodes` runs of `sc` with the critic on the firmware: the virtual UNO (uno_hil, a fresh boot per episode
    from `eeprom_file`, a temporary one by default) or a real UNO on `port`. After each episode the adapted table
    is written back (CONSEQUENTS_SET) and saved (PARAM_SAVE); when an episode does not improve
    (LearningCurve.advance) the best episode's initial table is written and saved instead, and learning stops."""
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
    first, initial = None, None
    try:
        for k in range(1, episodes + 1):
            fw = board or VunoHil(elf, eeprom_file=eeprom_file)
            try:
                # the scenario's table (a mis-tuned start) for the first episode; then the firmware's own, saved one
                # (the one written after the last episode)
                res = run_hil(sc if k == 1 else _without_table(sc), fw)
                initial = res.config.consequents if k == 1 else initial
                first = initial if first is None else first
                final = read_consequents(fw)
                go_on = curve.advance(_episode(k, res, initial, final, first))
                keep = final if go_on else curve.kept_table()   # the next start, or the best table when it stops
                # the run ends armed or disarmed (a fall disarms); the table is set and saved disarmed
                r = fw.request("COMMAND", command="DISARM")
                if r.name != "ACK":
                    raise HilError("the firmware refused DISARM after the episode")
                write_consequents(fw, keep)
                # the EEPROM takes 3.4 ms a changed byte: up to 282 bytes, about 1 s (docs/protocol.md)
                r = fw.request("PARAM_SAVE", reply=("ACK", "ERROR"), max_periods=SAVE_PERIODS)
                if r.name != "ACK":
                    raise HilError("the firmware refused PARAM_SAVE: the learned table was not saved")
                # CONSEQUENTS reads back float32 of the words written: the same words
                if table_words(read_consequents(fw)) != table_words(keep):
                    raise HilError("the firmware's table after CONSEQUENTS_SET is not the one written")
                initial = _table(keep)
            finally:
                if board is None:
                    fw.close()   # the virtual UNO writes its EEPROM file as it exits
            if on_episode:
                on_episode(curve.episodes[-1])
            if not go_on:
                break
    finally:
        if board is not None:
            board.close()
        if tmp is not None:
            tmp.cleanup()
    return curve


def plot_curve(curves, path, note: str = "") -> None:
    """RMS error, settling time and overshoot per episode, and the consequents' drift (a0, a1, a2 of every rule
    against the episode), one line per curve (reference and firmware side by side); `note` goes under the title
    (e.g. what the fixed FIS does with the same table)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    curves = list(curves)
    fig, ax = plt.subplots(2, 3, figsize=(14, 7))
    for c in curves:
        ks = [e.index for e in c.episodes]
        ax[0, 0].plot(ks, c.rms, "o-", label=c.where)
        ax[0, 1].plot(ks, [e.settling_time_s if e.settling_time_s is not None else math.nan for e in c.episodes],
                      "o-", label=c.where)
        ax[0, 2].plot(ks, [e.overshoot_deg for e in c.episodes], "o-", label=c.where)
        if c.best:
            ax[0, 0].plot([c.best], [c.rms[c.best - 1]], "k*", ms=12,
                          label="kept (best)" if c is curves[0] else None)
        if c.fis and c.fis["balanced"]:
            ax[0, 0].axhline(c.fis["rms_error_deg"], ls="--", lw=1, label=f"fixed FIS, {c.where}")
        for m in range(3):
            for j in range(9):
                series = [c.episodes[0].initial[j][m]] + [e.final[j][m] for e in c.episodes]
                ax[1, m].plot([0] + ks, series, "-", alpha=0.6, label=c.where if j == 0 else None)
    ax[0, 0].set(xlabel="episode", ylabel="RMS roll error (deg)", title="tracking error per episode")
    ax[0, 1].set(xlabel="episode", ylabel="settling time (s)", title="settling per episode (NaN: not settled)")
    ax[0, 2].set(xlabel="episode", ylabel="overshoot (deg)", title="overshoot per episode")
    for m, unit in enumerate(("rad", "rad/rad", "rad/(rad/tick)")):
        ax[1, m].set(xlabel="episode (0: the start)", ylabel=f"a{m} ({unit})", title=f"consequents a{m}, every rule")
    for a in ax.flat:
        a.grid(True, alpha=0.3)
        a.legend(fontsize=8)
    falls = [c.where for c in curves if c.fis and not c.fis["balanced"]]
    if falls and not note:
        note = "the fixed FIS with the same table falls (" + ", ".join(falls) + ")"
    fig.suptitle(f"learning across episodes: {curves[0].scenario}" + (f"\n{note}" if note else ""))
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
