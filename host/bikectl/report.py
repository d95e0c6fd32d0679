"""Figures and the metrics table of a recorded log (`bikectl report LOG`).

The metrics are hil_sim.metrics.compute_metrics, the definition `bikectl sim` uses, computed on each armed
stretch of the log (ARMED set in TELEMETRY.status, within one firmware boot), with the stretch's first
sample as t = 0: an arm at -18 deg is the bench's step response. TELEMETRY carries the motor command
(-1..1 of full duty), not the torque, so the torque metrics are None and the motor command's peak and RMS
are given beside them. A log with no armed stretch gets one segment: the whole log, armed False.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import List, Optional

import numpy as np

from .errors import BikectlError
from .logs import RX, TX, LogReader
from .protocol.codec import SCHEMA

ARMED = SCHEMA.enums["status"]["ARMED"]
SET_MODE = SCHEMA.enums["command"]["SET_MODE"]
COMMAND_ID = SCHEMA.message("COMMAND").id
TRACK = SCHEMA.enums["mode"]["TRACK"]
SINE = SCHEMA.enums["ref_shape"]["SINE"]
ACK_WINDOW_S = 2.0
CHANNELS = ["time_ms", "phi_deg", "phi_ref_deg", "delta_deg", "delta_ref_deg", "motor_cmd", "critic_r",
            "status", "mode", "faults"]
FIGURES = {  # file stem -> (title, [(channel, label, style)], y label)
    "roll": ("roll", [("phi_deg", "roll (Kalman)", "-"), ("phi_ref_deg", "reference", "--")], "deg"),
    "steer": ("steering", [("delta_deg", "steering (encoder)", "-"), ("delta_ref_deg", "reference (outer loop)", "--")],
              "deg"),
    "motor": ("motor command", [("motor_cmd", "PID output", "-")], "fraction of full duty"),
    "critic": ("critic signal r = k1 e + k2 de", [("critic_r", "r", "-")], "rad"),
}


def load_telemetry(path):
    """(reader, arrays): every good TELEMETRY frame of the log, as numpy arrays per field, plus
    host_s (host receive time since the log's start)."""
    reader = LogReader(path)
    rows, host = [], []
    set_modes, acks = [], []
    for rec in reader:
        m = rec.message
        if m is None:
            continue
        if rec.kind == RX and m.name == "TELEMETRY":
            f = m.fields
            rows.append([f[c] for c in CHANNELS])
            host.append(rec.t_host - reader.t_start)
        elif rec.kind == TX and m.name == "COMMAND" and m.command == SET_MODE:
            set_modes.append((rec.t_host - reader.t_start, m))
        elif rec.kind == RX and m.name == "ACK" and m.request_id == COMMAND_ID:
            acks.append((rec.t_host - reader.t_start, m.request_seq))
    a = np.array(rows, dtype=float).reshape(-1, len(CHANNELS))
    data = {c: a[:, i] for i, c in enumerate(CHANNELS)}
    data["host_s"] = np.array(host, dtype=float)
    # the references the firmware took: SET_MODE frames this host sent that were ACKed within ACK_WINDOW_S
    data["references"] = [(t, m) for t, m in set_modes
                          if any(seq == m.seq and t <= ta <= t + ACK_WINDOW_S for ta, seq in acks)]
    return reader, data


def segments(data) -> List[tuple]:
    """(start, stop, armed) index ranges: runs of equal ARMED, split where the firmware time goes back
    (a reset)."""
    n = len(data["time_ms"])
    if n == 0:
        return []
    armed = (data["status"].astype(int) & ARMED) != 0
    cut = np.flatnonzero((armed[1:] != armed[:-1]) | (np.diff(data["time_ms"]) < 0)) + 1
    bounds = [0, *cut.tolist(), n]
    return [(a, b, bool(armed[a])) for a, b in zip(bounds[:-1], bounds[1:])]


def reference_of(data, start, stop) -> Optional[dict]:
    """The last accepted SET_MODE sent before the segment's end (None if this log has none)."""
    t_end = data["host_s"][stop - 1]
    refs = [m for t, m in data["references"] if t <= t_end]
    if not refs:
        return None
    m = refs[-1]
    return {"mode": SCHEMA.enum_name("mode", m.mode), "shape": SCHEMA.enum_name("ref_shape", m.shape),
            "ref_deg": m.ref_deg, "amplitude_deg": m.amplitude_deg, "freq_hz": m.freq_hz}


def segment_metrics(data, start, stop, band_deg=None, fall_limit_deg=None, period_s=None) -> dict:
    """compute_metrics on samples start..stop-1. A TRACK segment under a sine reference (from the log's
    SET_MODE, or period_s) also gets tracking_rms_deg over its last period, as `bikectl sim` reports it."""
    from hil_sim.metrics import compute_metrics
    t = (data["time_ms"][start:stop] - data["time_ms"][start]) * 1e-3
    phi, ref = data["phi_deg"][start:stop], data["phi_ref_deg"][start:stop]
    motor = data["motor_cmd"][start:stop]
    out = {"start_s": float(data["host_s"][start]), "duration_s": float(t[-1]) if len(t) else 0.0,
           "samples": int(stop - start), "mode": SCHEMA.enum_name("mode", int(data["mode"][start])),
           "faults_at_end": SCHEMA.bit_names("fault", int(data["faults"][stop - 1])),
           "peak_motor_cmd": float(np.max(np.abs(motor))), "rms_motor_cmd": float(np.sqrt(np.mean(motor ** 2))),
           "reference": reference_of(data, start, stop), "metrics": None}
    ref_info = out["reference"]
    if period_s is None and ref_info and ref_info["shape"] == "SINE" and ref_info["freq_hz"] > 0:
        period_s = 1.0 / ref_info["freq_hz"]
    if int(data["mode"][start]) != TRACK:
        period_s = None       # tracking applies to TRACK stretches only
    if stop - start < 2:
        out["note"] = "fewer than 2 samples: no metrics"
        return out
    try:
        m = compute_metrics(t, phi, ref, torque_Nm=None, band_deg=band_deg,
                            fall_limit_deg=fall_limit_deg if fall_limit_deg is not None
                            else SCHEMA.param("fall_limit_deg").default, period_s=period_s)
    except ValueError as e:
        out["note"] = f"{e} (give --band DEG)"
        return out
    d = m.as_dict()
    d["control_effort_Nm2s"] = d["peak_torque_Nm"] = None    # TELEMETRY has no torque
    out["metrics"] = d
    return out


def figures(data, segs, out_dir: Path, title: str) -> List[str]:
    from hil_sim.figures import pyplot
    plt = pyplot(False)
    paths = []
    x = data["host_s"]
    for stem, (name, series, ylabel) in FIGURES.items():
        fig, ax = plt.subplots(figsize=(9, 3.2), constrained_layout=True)
        for ch, label, ls in series:
            ax.plot(x, data[ch], ls=ls, lw=1.0, label=label, color="0.4" if ls == "--" else None)
        for a, b, armed in segs:
            if armed:
                ax.axvspan(x[a], x[b - 1], color="tab:green", alpha=0.08, lw=0)
        ax.set_xlabel("time since the start of the log (host) [s]; shaded: armed")
        ax.set_ylabel(ylabel)
        ax.set_title(f"{title}: {name}", fontsize=10)
        ax.grid(True, lw=0.3)
        ax.legend(loc="upper right", fontsize=8)
        p = out_dir / f"{stem}.png"
        try:
            fig.savefig(p, dpi=110)
        except OSError as e:
            raise BikectlError(f"cannot write {p}: {e.strerror}") from None
        finally:
            plt.close(fig)
        paths.append(str(p))
    return paths


def make_report(path, out_dir=None, band_deg: Optional[float] = None, fall_limit_deg: Optional[float] = None,
                with_figures: bool = True, period_s: Optional[float] = None) -> dict:
    """Metrics per segment and (with_figures) roll/steer/motor/critic PNGs in out_dir (default LOG_report/).
    period_s: the sine reference's period when the log does not hold the SET_MODE that set it."""
    if band_deg is not None and not band_deg > 0:
        raise BikectlError(f"--band must be > 0 deg, got {band_deg}")
    if period_s is not None and not period_s > 0:
        raise BikectlError(f"--period must be > 0 s, got {period_s}")
    reader, data = load_telemetry(path)
    n = len(data["time_ms"])
    if n < 2:
        raise BikectlError(f"{path} holds {n} TELEMETRY frame(s): nothing to report (was telemetry_divider 0, "
                           "or the recording stopped at once?)")
    segs = segments(data)
    armed = [s for s in segs if s[2]]
    chosen = armed or [(0, n, False)]
    result = {"log": os.fspath(path), "firmware": reader.firmware, "start_time_utc": reader.header.get("start_time_utc"),
              "port": reader.header.get("port"), "telemetry_frames": n,
              "duration_s": float(data["host_s"][-1] - data["host_s"][0]),
              "counters": reader.counters.as_dict(), "truncated_bytes": reader.truncated_bytes,
              "segments": [dict(segment_metrics(data, a, b, band_deg, fall_limit_deg, period_s), armed=armed_)
                           for a, b, armed_ in chosen],
              "figures": []}
    if with_figures:
        log = Path(os.fspath(path))
        out = Path(out_dir) if out_dir is not None else log.parent / (log.stem + "_report")
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise BikectlError(f"cannot create {out}: {e.strerror}") from None
        result["figures"] = figures(data, segs, out, Path(os.fspath(path)).name)
    return result


def format_report(r: dict) -> str:
    fw = r.get("firmware") or {}
    fw_text = (f"firmware {fw.get('fw_major')}.{fw.get('fw_minor')}.{fw.get('fw_patch')} "
               f"({SCHEMA.enum_name('variant', fw.get('variant', 0))})") if fw else "firmware unknown"
    c = r["counters"]
    lines = [f"{r['log']}: {r['telemetry_frames']} TELEMETRY frames over {r['duration_s']:.1f} s, {fw_text}, "
             f"port {r.get('port') or '?'}",
             f"  link: frames {c['frames_ok']}, lost {c['seq_gaps']}, CRC errors {c['crc_errors']}, other rejected "
             f"{c['cobs_errors'] + c['bad_length'] + c['unknown_id'] + c['oversized']}"
             + (f", last record cut short ({r['truncated_bytes']} B)" if r["truncated_bytes"] else "")]
    fmt = lambda v, unit: "did not settle" if v is None else f"{v:.3f} {unit}"
    for i, s in enumerate(r["segments"]):
        head = "armed" if s["armed"] else "not armed (whole log)"
        ref = s.get("reference")
        if ref and ref["shape"] == "SINE":
            head += f", sine {ref['amplitude_deg']:g} deg at {ref['freq_hz']:g} Hz around {ref['ref_deg']:g} deg"
        elif ref and ref["mode"] in ("TRACK", "MANUAL"):
            head += f", reference {ref['ref_deg']:g} deg"
        lines.append(f"segment {i + 1}: {head}, mode {s['mode']}, from {s['start_s']:.2f} s into the log, "
                     f"{s['duration_s']:.2f} s of firmware time ({s['samples']} samples)"
                     + (f", faults {' '.join(s['faults_at_end'])}" if s["faults_at_end"] else ""))
        m = s["metrics"]
        if m is None:
            lines.append(f"  no metrics: {s.get('note', '')}")
            continue
        rise = m["rise_time_s"]
        lines += [f"  overshoot      {m['overshoot_deg']:8.3f} deg",
                  f"  settling time  {fmt(m['settling_time_s'], 's'):>12}  (band {m['settling_band_deg']:.3f} deg)",
                  f"  rise time      {'-' if rise is None else fmt(rise, 's'):>12}",
                  f"  RMS error      {m['rms_error_deg']:8.3f} deg",
                  *([f"  tracking RMS   {m['tracking_rms_deg']:8.3f} deg (last period of the sine)"]
                    if m.get("tracking_rms_deg") is not None else []),
                  f"  motor command  peak {s['peak_motor_cmd']:.3f}, RMS {s['rms_motor_cmd']:.3f} of full duty "
                  "(torque: not in TELEMETRY)",
                  f"  balanced       {m['balanced']} (max |roll| {m['max_abs_roll_deg']:.2f} deg)"]
    if r["figures"]:
        lines.append("figures: " + ", ".join(r["figures"]))
    return "\n".join(lines)
