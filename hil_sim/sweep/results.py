"""A sweep's results on disk: one row per run, written as it comes (`--out FILE`), read back for `--resume`
and `bikectl sweep-report`.

The format follows the suffix: `.csv` (appended and flushed row by row) or `.parquet` (pyarrow). A Parquet
file cannot be appended to, so its rows go to a journal beside it (`FILE.journal.jsonl`, one JSON object per
line, flushed per row) and are written into FILE when the sweep ends; a killed sweep leaves the journal, which
`--resume` and the reader take as part of the results. Floats keep every bit (CSV and JSON write repr).
"""
from __future__ import annotations

import csv
import json
import os
from pathlib import Path

# The columns, in order, and their types (CSV cells are read back by these).
COLUMNS = {
    "run_key": str, "engine": str, "controller": str, "outcome": str, "success": bool, "balanced": bool,
    "settling_time_s": float, "overshoot_deg": float, "rms_error_deg": float, "max_abs_roll_deg": float,
    "base": str, "bike": str, "actuator": str, "sensors": str, "duration_s": float, "speed_kmh": float,
    "mass_scale": float, "phi0_deg": float, "sensor_noise_scale": float, "seed": int, "push_Nm": float,
    "supply_V": float, "fault": str, "firmware_sha256": str,
    "fault_latched": bool, "faults": str, "motor_off_tick": int, "fell_at_tick": int, "armed_at_end": bool,
    "late_ticks": int, "error": str,
}
FORMATS = (".csv", ".parquet")


class ResultsError(ValueError):
    """A results file that cannot be used as asked (wrong suffix, not ours, exists without --resume)."""


def _format(path: Path) -> str:
    suf = path.suffix.lower()
    if suf not in FORMATS:
        raise ResultsError(f"{path}: the format follows the suffix: .csv or .parquet")
    return suf


def _cell(typ, text: str):
    if text == "":
        return None
    if typ is bool:
        if text not in ("True", "False"):
            raise ResultsError(f"not a boolean: {text!r}")
        return text == "True"
    return typ(text)


def read_rows(path) -> list:
    """Every row of a results file (and of its journal, for Parquet), typed."""
    path = Path(path)
    fmt = _format(path)
    rows = []
    if fmt == ".csv":
        if path.is_file():
            with open(path, newline="") as fh:
                reader = csv.DictReader(fh)
                if reader.fieldnames is None:
                    return []
                missing = [c for c in ("run_key", "engine", "controller", "outcome") if c not in reader.fieldnames]
                if missing:
                    raise ResultsError(f"{path}: not a sweep's results (no column {', '.join(missing)})")
                for i, r in enumerate(reader, start=2):
                    try:
                        rows.append({k: _cell(COLUMNS.get(k, str), v) for k, v in r.items()})
                    except (ValueError, TypeError) as exc:
                        raise ResultsError(f"{path}, line {i}: {exc}") from None
        return rows
    if path.is_file():
        import pyarrow.parquet as pq
        try:
            rows = pq.read_table(path).to_pylist()
        except Exception as exc:      # pyarrow's errors have no common base but Exception
            raise ResultsError(f"{path}: not a readable Parquet file ({exc})") from None
    journal = journal_path(path)
    if journal.is_file():
        with open(journal) as fh:
            for line in fh:
                if line.strip():
                    try:
                        rows.append(json.loads(line))
                    except json.JSONDecodeError:
                        break        # a line cut short by a kill: the runs after it are run again
    return rows


def journal_path(path: Path) -> Path:
    return path.with_name(path.name + ".journal.jsonl")


class ResultsWriter:
    """Writes rows as they come; `close()` finishes the file (Parquet: journal -> FILE)."""

    def __init__(self, path, resume: bool = False):
        self.path = Path(path)
        self.fmt = _format(self.path)
        exists = self.path.is_file() or (self.fmt == ".parquet" and journal_path(self.path).is_file())
        if exists and not resume:
            raise ResultsError(f"{self.path} exists: --resume to continue that sweep, or give another --out")
        self.done = {r["run_key"] for r in read_rows(self.path)} if exists else set()
        self.created = not exists
        if self.fmt == ".csv":
            new = not self.path.is_file() or self.path.stat().st_size == 0
            if not new:
                with open(self.path, newline="") as fh:
                    header = next(csv.reader(fh), [])
                if header != list(COLUMNS):
                    raise ResultsError(f"{self.path}: its columns are not this version's; write to a new file")
            self._fh = open(self.path, "a", newline="")
            self._csv = csv.DictWriter(self._fh, fieldnames=list(COLUMNS))
            if new:
                self._csv.writeheader()
                self._fh.flush()
        else:
            import pyarrow  # noqa: F401  (fail now, not after the first run, when it is missing)
            self._fh = open(journal_path(self.path), "a")

    def write(self, row: dict) -> None:
        out = {c: row.get(c) for c in COLUMNS}
        if self.fmt == ".csv":
            self._csv.writerow(out)
        else:
            self._fh.write(json.dumps(out) + "\n")
        self._fh.flush()         # a killed sweep keeps every row written so far

    def abandon(self) -> None:
        """Close before any row (the sweep could not start): a file this writer created goes again."""
        self._fh.close()
        if self.created:
            Path(self._fh.name).unlink(missing_ok=True)

    def close(self) -> None:
        self._fh.close()
        if self.fmt == ".parquet":
            write_parquet(self.path, read_rows(self.path))
            journal_path(self.path).unlink(missing_ok=True)


def write_parquet(path: Path, rows: list) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq
    types = {str: pa.string(), float: pa.float64(), int: pa.int64(), bool: pa.bool_()}
    schema = pa.schema([(c, types[t]) for c, t in COLUMNS.items()])
    table = pa.Table.from_pylist([{c: r.get(c) for c in COLUMNS} for r in rows], schema=schema)
    tmp = path.with_name(path.name + ".tmp")
    pq.write_table(table, tmp)
    os.replace(tmp, path)
