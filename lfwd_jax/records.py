"""Field records: reading, validating and writing plate-acceleration (and other channel) CSV files.

Format (docs/records.md): a CSV file with ``#`` comment lines anywhere before the data, one header row,
then one row per sample. Required: ``time_s`` (uniform, increasing, any rate from 1 kHz up, t = 0 at the
device's trigger) and at least one channel column (SI units, positive downward):

================================  ==========  ======================================
column                            series      instrument
================================  ==========  ======================================
``plate_acceleration_m_s2``       ap          accelerometer in the plate (standard)
``plate_velocity_m_s``            vp          geophone
``plate_displacement_m``          zp          displacement transducer
``buffer_force_N``                Fb          load cell under the buffer (ASTM E2583)
================================  ==========  ======================================

A column may also be given in the units device exports often use (:data:`UNIT_COLUMNS`: ``time_ms``,
``plate_acceleration_g``, ``plate_velocity_mm_s``, ``plate_displacement_mm``, ``buffer_force_kN``); it is
converted to the SI column on reading. Other columns are allowed and ignored. Comment lines of the form ``# key = value`` are kept as metadata;
``# band_limit_hz = 8, 100`` says that the channel went through the device's band-limiting filter, and
``# band_order = 4`` gives that filter's Butterworth order (of each part, 1..8; without the line: 2).
"""
from __future__ import annotations

import csv
import dataclasses
import io
import math
from pathlib import Path

import numpy as np

from ._io import write_atomic
from .constants import STANDARD_GRAVITY
from .errors import ParameterError

#: Channel column -> name of the simulated series it measures.
CHANNELS = {
    "plate_acceleration_m_s2": "ap",
    "plate_velocity_m_s": "vp",
    "plate_displacement_m": "zp",
    "buffer_force_N": "Fb",
}

#: Columns in other units that a record file may hold instead of the SI ones: name -> (SI column, factor to
#: SI). Device exports often give the time in ms, the acceleration in g (standard gravity, 9.80665 m/s^2), the
#: settlement in mm. They are converted on reading; a Record holds, and writes, the SI columns.
UNIT_COLUMNS = {
    "time_ms": ("time_s", 1e-3),
    "plate_acceleration_g": ("plate_acceleration_m_s2", STANDARD_GRAVITY),
    "plate_velocity_mm_s": ("plate_velocity_m_s", 1e-3),
    "plate_displacement_mm": ("plate_displacement_m", 1e-3),
    "buffer_force_kN": ("buffer_force_N", 1e3),
}


def si_column(name: str) -> str:
    """The SI column of a column name: ``plate_acceleration_g`` -> ``plate_acceleration_m_s2``; any other name
    is returned as it is."""
    return UNIT_COLUMNS.get(name, (name, 1.0))[0]


#: Lowest sampling rate accepted [Hz]: the contact pulse (15-20 ms) then spans at least 15 samples. Fits of
#: reference-solver records at 1 kHz (1 % noise) recover the soil with honest intervals: over 33 records
#: the estimates' z-scores had mean -0.004 to 0.14 and sd 1.02-1.06 (docs/fit.md). The load-driven mode
#: needs :data:`DRIVEN_MIN_RATE_HZ`.
MIN_RATE_HZ = 1000.0

#: Lowest sampling rate of a load-driven fit's record [Hz]: its measured force is interpolated between
#: samples (driven.cubic_nodes; the jump at the impact is resolved by the fitted onset). At 2 kHz reference
#: records came back within 1.6 sd; at 1 kHz two of six took an onset one interval early (docs/driven.md).
DRIVEN_MIN_RATE_HZ = 2000.0

#: Shortest record accepted [s]: the contact pulse alone lasts ~15-20 ms.
MIN_DURATION_S = 0.02

#: Allowed relative jitter of the sampling interval.
UNIFORM_TOL = 1e-3


class RecordError(ParameterError):
    """A record file is missing, unreadable or malformed; ``field`` is ``record <name>`` or a column."""


@dataclasses.dataclass(frozen=True)
class Record:
    """A validated record: uniform time [s], channels (column -> array), rate [Hz], metadata, name."""

    time: np.ndarray
    channels: dict
    name: str = "record"
    metadata: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        # a record built in Python obeys the rules of a record file (finite, uniform, >= 1 kHz, >= 20 ms)
        where = f"record {self.name}"
        unknown = [c for c in self.channels if c not in CHANNELS]
        if unknown:
            other = [c for c in unknown if si_column(c) in CHANNELS]
            hint = (f" ({', '.join(f'{c}: give its values in SI as {si_column(c)}' for c in other)}; only a record "
                    "file may use other units, read_record converts them)") if other else ""
            raise RecordError(where, f"unknown channel columns {unknown}; allowed: {', '.join(CHANNELS)}{hint}")
        if not self.channels:
            raise RecordError(where, f"has no channel; expected one of: {', '.join(CHANNELS)}")
        t = np.asarray(self.time, dtype=np.float64)
        arrays = {c: np.asarray(v, dtype=np.float64) for c, v in self.channels.items()}
        t = _validate(t, arrays, where)
        object.__setattr__(self, "time", t)
        object.__setattr__(self, "channels", arrays)

    @property
    def fs(self) -> float:
        """Sampling rate [Hz]."""
        return 1.0 / self.dt

    @property
    def dt(self) -> float:
        """Sampling interval [s]: the mean over the record, rounded to 12 significant digits. The mean of a
        5 kHz record's stamps can come out 1.9999999999999998e-4 s or 2e-4 s; a fit compiles one program per
        interval (lfwd_jax.inverse.Spec), so without the rounding records of one rate would not share it
        (tests/test_fit.py's 5 kHz record of three drops compiled a program of its own, 48 s). The rounding
        changes the interval by at most 5e-13 of itself."""
        return float(f"{(self.time[-1] - self.time[0]) / (len(self.time) - 1):.12g}")

    @property
    def band_limit(self):
        """(low_hz, high_hz) if the metadata says the channels are band-limited, else None; high must lie
        below the Nyquist frequency fs/2."""
        v = self.metadata.get("band_limit_hz")
        if v is None:
            return None
        field = f"record {self.name}: band_limit_hz"
        lo, hi = _parse_band(v, field)
        if not hi < 0.5 * self.fs:
            raise RecordError(field, f"high = {hi:g} Hz must lie below fs/2 = {0.5 * self.fs:g} Hz, got {v!r}")
        return lo, hi

    @property
    def band_order(self):
        """The Butterworth order (1..8) of each part of the band limit if the metadata gives one
        (``# band_order = 4``), else None (a fit then models the default order 2). Only meaningful beside
        ``band_limit_hz``: a ``band_order`` line without one is an error."""
        v = self.metadata.get("band_order")
        if v is None:
            return None
        field = f"record {self.name}: band_order"
        try:
            order = float(str(v).strip())
        except ValueError:
            order = math.nan
        if not (math.isfinite(order) and order == int(order) and 1 <= order <= 8):
            raise RecordError(field, f"must be an integer in [1, 8], got {v!r}")
        if self.metadata.get("band_limit_hz") is None:
            raise RecordError(field, "is given without band_limit_hz (the corners of the filter it belongs to)")
        return int(order)

    def channel(self, column: str) -> np.ndarray:
        if column not in self.channels:
            have = ", ".join(self.channels) or "none"
            raise RecordError(f"record {self.name}", f"has no column {column!r} (channel columns present: {have})")
        return self.channels[column]

    def segment(self, start: int, stop: int, name: str | None = None) -> "Record":
        """Samples [start, stop) as a new Record (times kept)."""
        return Record(self.time[start:stop], {k: v[start:stop] for k, v in self.channels.items()},
                      name or self.name, dict(self.metadata))

    def write(self, path, comments: dict | None = None, atomic: bool = True) -> None:
        """Write the record as CSV (atomically), with ``# key = value`` metadata lines."""
        write_record(path, self.time, self.channels, {**self.metadata, **(comments or {})}, atomic=atomic)


def _parse_band(value, field: str):
    try:
        parts = [float(x) for x in str(value).replace(";", ",").split(",")]
    except ValueError:
        raise RecordError(field, f"must be 'low, high' in Hz, got {value!r}") from None
    if len(parts) != 2 or not (0 < parts[0] < parts[1]) or not all(math.isfinite(p) for p in parts):
        raise RecordError(field, f"must be 'low, high' in Hz with 0 < low < high, got {value!r}")
    return parts[0], parts[1]


def read_record(path, require: str | None = "plate_acceleration_m_s2") -> Record:
    """Read and validate a record CSV; ``require`` names a channel column that must be present. Fields are
    separated by commas, or by semicolons or tabs (then a decimal comma is read as a point). Columns in the
    other units of :data:`UNIT_COLUMNS` (``time_ms``, ``plate_acceleration_g``, ...) are converted to SI.

    Raises RecordError (one line, naming the file and the problem) for: a missing or empty file, no
    header, a missing ``time_s`` or channel column, non-numeric, NaN or inf values, a time column that
    is not increasing or not uniform, a rate below 1 kHz, or a record shorter than 20 ms.
    """
    path = Path(path)
    name = path.name
    where = f"record {name}"
    if not path.exists():
        raise RecordError(where, f"file not found: {path}")
    if path.is_dir():
        raise RecordError(where, f"is a directory, not a CSV file: {path}")
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise RecordError(where, f"cannot read {path}: {e}") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:  # device exports often write Latin-1 (a comment "# Ort = München")
        text = raw.decode("latin-1")
    return parse_record(text, name, require)


#: Field separators a record may use; the header row decides which (a comma unless it holds none).
DELIMITERS = (",", ";", "\t")


def _delimiter(header: str) -> str:
    """The field separator of a record: a comma, or where the header row has none, a semicolon or a tab
    (what spreadsheets write in locales with a decimal comma)."""
    for d in DELIMITERS:
        if d in header:
            return d
    return ","


def parse_record(text: str, name: str = "record", require: str | None = "plate_acceleration_m_s2") -> Record:
    """Parse the CSV text of a record (see :func:`read_record`)."""
    where = f"record {name}"
    text = text.removeprefix("\ufeff")  # the byte-order mark that spreadsheets write before the first line
    metadata, rows, file_lines = {}, [], []
    for number, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if not stripped:
            continue
        if stripped.startswith("#"):
            body = stripped.lstrip("#").strip()
            if "=" in body:
                key, _, value = body.partition("=")
                metadata[key.strip()] = value.strip()
            continue
        rows.append(line)
        file_lines.append(number)
    if not rows:
        raise RecordError(where, "is empty (no header row and no samples)")
    delimiter = _delimiter(rows[0])
    reader = csv.reader(io.StringIO("\n".join(rows)), delimiter=delimiter)
    header = [h.strip() for h in next(reader)]
    twice = sorted({h for h in header if h and header.count(h) > 1})
    if twice:
        raise RecordError(where, f"has the column(s) {', '.join(twice)} more than once; keep one of each")
    si = [si_column(h) for h in header]  # a column in other units (time_ms, plate_acceleration_g, ...) -> its SI one
    same = [(a, b) for i, a in enumerate(header) for b in header[i + 1:] if si_column(a) == si_column(b) and a != b]
    if same:
        a, b = same[0]
        raise RecordError(where, f"has both {a} and {b}, the same quantity in two units; keep one")
    if "time_s" not in si:
        raise RecordError(where, f"has no 'time_s' (or 'time_ms') column (header: {', '.join(header)})")
    present = [c for c in si if c in CHANNELS]
    if not present:
        raise RecordError(where, f"has no channel column; expected one of: {', '.join(CHANNELS)} "
                                 f"(or in other units: {', '.join(u for u in UNIT_COLUMNS if u != 'time_ms')})")
    if require is not None and si_column(require) not in si:
        raise RecordError(where, f"has no column {require!r} (channel columns present: "
                                 f"{', '.join(h for h in header if si_column(h) in CHANNELS)})")
    cols = {c: i for i, c in enumerate(si)}  # SI column -> its field in a row
    named = {c: header[i] for c, i in cols.items()}  # SI column -> the file's name of it, for the errors
    data = {c: [] for c in ["time_s"] + present}
    for k, row in enumerate(reader, start=1):
        lineno = f"{k} (line {file_lines[k]} of the file)" if k < len(file_lines) else str(k)
        if len(row) != len(header):
            raise RecordError(where, f"data row {lineno} has {len(row)} fields, the header has {len(header)}")
        for c in data:
            cell = row[cols[c]].strip()
            try:
                if "_" in cell:  # Python's float() reads 1_000 as 1000; a record's number has no such digit groups
                    raise ValueError(cell)
                # with a semicolon or a tab between the fields a comma is a decimal comma (1,5e-3)
                data[c].append(float(cell if delimiter == "," else cell.replace(",", ".")))
            except ValueError:
                raise RecordError(f"{where}: {named[c]}", f"data row {lineno} is not a number: {cell!r}") from None
    arrays = {c: np.asarray(v, dtype=np.float64) * UNIT_COLUMNS.get(named[c], (c, 1.0))[1] for c, v in data.items()}
    t = arrays.pop("time_s")
    try:
        return Record(time=t, channels=arrays, name=name, metadata=metadata)  # validated by Record
    except RecordError as e:  # name the file's column, where it was in other units (values stay quoted in SI)
        column = e.field.rpartition(": ")[2]
        if named.get(column, column) == column:
            raise
        raise RecordError(f"{where}: {named[column]}", f"{e.message} (converted to {column})") from None


def check_rate(where: str, fs: float, minimum: float = MIN_RATE_HZ, of: str = "") -> None:
    """A one-line RecordError naming ``where``'s time_s when the rate fs [Hz] is below ``minimum`` (``of``: what
    the minimum is for, e.g. " of the load-driven mode")."""
    if fs < minimum * (1 - 1e-9):
        raise RecordError(f"{where}: time_s", f"sampling rate {fs:.0f} Hz is below the {minimum:.0f} Hz minimum{of}")


def _quantum(t) -> float | None:
    """The decimal resolution of the time stamps (1e-6 for times written to 6 decimals), or None where they
    are not all multiples of a power of ten down to 1e-12 s."""
    scale = np.max(np.abs(t))
    for d in range(13):
        q = 10.0 ** -d
        if q < 1e-9 * scale:  # float64 cannot tell such a resolution at these times
            return None
        if np.all(np.abs(t / q - np.round(t / q)) < 1e-6):
            return q
    return None


def _validate(t, arrays: dict, where: str) -> np.ndarray:
    """The rules of a record (docs/records.md): finite values, increasing and uniform time, a rate of at
    least MIN_RATE_HZ, a span of at least MIN_DURATION_S; one-line RecordErrors naming the column. Returns
    the time: ``t`` itself, or where a logger rounded uniform time stamps to a decimal resolution (every
    stamp within half of it, and of 0.1 % of the interval, from a uniform grid) that grid."""
    if t.ndim != 1:
        raise RecordError(f"{where}: time_s", f"must be 1-D, got shape {t.shape}")
    for c, a in arrays.items():
        if a.ndim != 1 or len(a) != len(t):
            raise RecordError(f"{where}: {c}", f"must be 1-D with one value per time sample ({len(t)}), got shape {a.shape}")
    for c, a in [("time_s", t)] + list(arrays.items()):
        bad = ~np.isfinite(a)
        if bad.any():
            k = int(np.argmax(bad))
            raise RecordError(f"{where}: {c}", f"holds NaN or inf values (first at sample {k}, t = {float(t[k]):g} s)")
    if len(t) < 3:
        raise RecordError(where, f"is too short: {len(t)} samples")
    steps = np.diff(t)
    if np.any(steps <= 0):
        k = int(np.argmax(steps <= 0))
        raise RecordError(f"{where}: time_s", f"must increase; it does not after sample {k} (t = {t[k]:g} s)")
    dt = (t[-1] - t[0]) / (len(t) - 1)
    jitter = np.max(np.abs(steps - dt)) / dt
    q = _quantum(t) if jitter > UNIFORM_TOL else None
    if q is not None and q <= 0.5 * dt:  # rounded stamps: compare them with the uniform grid they round
        k = np.arange(len(t), dtype=np.float64)
        slope, start = np.polyfit(k, t, 1)
        off = np.max(np.abs(t - (start + slope * k)))
        if off <= 0.5 * q + UNIFORM_TOL * slope:
            t, jitter = start + slope * k, 0.0
    if jitter > UNIFORM_TOL:
        hint = ""
        if abs(t[0]) > 1e6 * dt:  # e.g. epoch time stamps: float64 keeps too few digits of the interval
            hint = f"; times of {t[0]:.6g} s keep too few digits for a {dt:.3g} s interval, give them from the record's start"
        raise RecordError(f"{where}: time_s", f"must be uniformly sampled (interval varies by {jitter:.2%}, allowed {UNIFORM_TOL:.2%}{hint})")
    check_rate(where, 1.0 / dt)
    if t[-1] - t[0] < MIN_DURATION_S:
        raise RecordError(where, f"is too short to hold an impact: {(t[-1] - t[0]) * 1e3:.1f} ms, needs >= {MIN_DURATION_S * 1e3:.0f} ms")
    return t


def write_record(path, time, channels: dict, comments: dict | None = None, atomic: bool = True) -> None:
    """Write a record CSV (atomically unless ``atomic`` is false, e.g. into an already staged file):
    ``# key = value`` lines, header, rows with 17 significant digits."""
    unknown = [c for c in channels if c not in CHANNELS]
    if unknown:
        raise ParameterError("channels", f"unknown channel columns {unknown}; allowed: {', '.join(CHANNELS)}")
    cols = ["time_s"] + list(channels)
    data = np.column_stack([np.asarray(time, float)] + [np.asarray(channels[c], float) for c in channels])

    def write(tmp):
        with open(tmp, "w", newline="") as f:
            for k, v in (comments or {}).items():
                f.write(f"# {k} = {v}\n")
            f.write(",".join(cols) + "\n")
            np.savetxt(f, data, delimiter=",", fmt="%.17g")

    if atomic:
        write_atomic(path, write)
    else:
        write(path)


#: A cumulative signal's drops are found in its change over this span [s] (:func:`detect_drops`).
STEP_SPAN_S = 0.002


def detect_drops(signal, fs: float, min_gap_s: float = 0.2, level: float = 0.5,
                 cumulative: bool = False) -> list[tuple[int, int]]:
    """Sample ranges [start, stop) of the drops in a record holding one or several.

    A drop is a group of samples whose deviation from the record's median exceeds ``level`` times the
    largest deviation; groups closer than ``min_gap_s`` belong to the same drop. Each range runs from
    halfway to the previous drop (or the start) to halfway to the next (or the end).

    ``cumulative``: the signal keeps a step after each drop (a displacement measured from the rest position
    before the first drop grows by each drop's permanent set). Its deviation from the median then holds the
    plateaus, which join drops into one (a soft soil's three drops were found as two); the drops are found
    in the signal's change over ``STEP_SPAN_S`` instead, which is large only while the plate moves.
    """
    x = np.asarray(signal, float)
    if cumulative:
        lag = max(1, int(round(STEP_SPAN_S * fs)))
        change = np.zeros(len(x))  # |x(t + span) - x(t)|, zero over the last span
        change[:-lag] = np.abs(x[lag:] - x[:-lag])
        x = change
    else:
        x = np.abs(x - np.median(x))
    peak = x.max()
    if not np.isfinite(peak) or peak <= 0:
        return []
    idx = np.flatnonzero(x >= level * peak)
    gap = max(1, int(round(min_gap_s * fs)))
    groups = [[idx[0], idx[0]]]
    for i in idx[1:]:
        if i - groups[-1][1] > gap:
            groups.append([i, i])
        else:
            groups[-1][1] = i
    bounds = [0] + [(a[1] + b[0]) // 2 for a, b in zip(groups[:-1], groups[1:])] + [len(x)]
    return [(bounds[i], bounds[i + 1]) for i in range(len(groups))]


__all__ = ["CHANNELS", "UNIT_COLUMNS", "Record", "RecordError", "detect_drops", "parse_record", "read_record", "si_column",
           "write_record"]
