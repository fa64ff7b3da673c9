"""Measured records: CSV in, validated; CSV out, atomically and bit-exactly.

A record is a CSV file with a header line and one sample per line::

    t_s,u_V,x_m
    0.0,0.0,-1.6174316e-06
    0.00020001,0.0,-1.7242432e-06

``t_s`` is the time in s, ``x_m`` the displacement in m, and the input column is ``u_V`` (voltage
in V) or ``u_N`` (force in N, e.g. the Bouc-Wen benchmark).  Other columns are ignored.  The time
step must be uniform: the real stage record's step jitters by about 2e-9 s on 2e-4 s (1e-5
relative), so steps are accepted within 1e-3 of the median step, which still catches a dropped
sample (a step of 2x) or a merged file.

Every rejection is a single-line :class:`~studio.errors.DataError` naming the file, the CSV line
(and data row, 1-based, the header being line 1), and the fix.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from studio.errors import DataError, StudioError
from studio.limits import MAX_LENGTH_M, MAX_RECORD_BYTES, MAX_RECORD_ROWS, MAX_VOLTAGE_V

__all__ = ["Record", "load_record", "write_record", "record_slice", "INPUT_COLUMNS",
           "STEP_RTOL"]

#: how a record's input behaves between samples (:class:`Record` ``hold``)
HOLDS = ("foh", "zoh")

#: Input columns recognised when ``input_column`` is not given, with their unit.
INPUT_COLUMNS = {"u_V": "V", "u_N": "N"}

#: Largest magnitude of a sample per column or input unit, and the limit's name
_MAGNITUDE = {"x_m": (MAX_LENGTH_M, "MAX_LENGTH_M"), "V": (MAX_VOLTAGE_V, "MAX_VOLTAGE_V")}

#: Relative tolerance of the uniform-step check, against the median step (see module docstring).
STEP_RTOL = 1e-3

_EXPECTED = "t_s,u_V,x_m (or t_s,u_N,x_m for a force input)"


@dataclass(frozen=True, eq=False)
class Record:
    """A validated, uniformly sampled input/displacement record.

    The arrays are read-only copies, so a record can be shared safely.

    Attributes
    ----------
    t_s : numpy.ndarray
        Times in s, strictly increasing, uniform step.
    u : numpy.ndarray
        Input in ``input_unit`` (V or N).
    x_m : numpy.ndarray
        Displacement in m.
    input_name : str
        Name of the input column, e.g. ``"u_V"`` or ``"u_N"``.
    input_unit : str
        Unit of the input, e.g. ``"V"`` or ``"N"``.
    path : pathlib.Path or None
        The file the record was read from, if any.
    hold : {"foh", "zoh"}
        How the input behaves between samples: linear (``"foh"``, a smoothly sampled measured
        input, the default) or held over ``[t_k, t_k + Ts)`` (``"zoh"``: a DAC's or a wave
        generator's output as a controller's data recorder logs it).  The identification model
        integrates the input the same way (:mod:`studio.identify.output_error`).
    """

    t_s: np.ndarray
    u: np.ndarray
    x_m: np.ndarray
    input_name: str = "u_V"
    input_unit: str = "V"
    path: Path | None = None
    hold: str = "foh"

    def __post_init__(self):
        arrays = {}
        for name in ("t_s", "u", "x_m"):
            arr = np.array(getattr(self, name), dtype=float)  # a copy, then frozen
            if arr.ndim != 1:
                raise StudioError(f"Record: {name} must be 1-D, got shape {arr.shape}")
            arr.setflags(write=False)
            arrays[name] = arr
        if not (arrays["t_s"].size == arrays["u"].size == arrays["x_m"].size):
            raise StudioError(
                f"Record: t_s, u and x_m differ in length ({arrays['t_s'].size}, "
                f"{arrays['u'].size}, {arrays['x_m'].size}); pass equal-length arrays")
        for name, arr in arrays.items():
            object.__setattr__(self, name, arr)
        if self.path is not None:
            object.__setattr__(self, "path", Path(self.path))
        if self.hold not in HOLDS:
            raise StudioError(f"Record: hold must be one of {', '.join(HOLDS)}, got {self.hold!r}")

    @property
    def n(self) -> int:
        """Number of samples."""
        return int(self.t_s.size)

    @property
    def Ts_s(self) -> float:
        """Sampling step in s, the mean step ``(t[-1] - t[0]) / (n - 1)`` (nan for one sample)."""
        if self.n < 2:
            return float("nan")
        return float((self.t_s[-1] - self.t_s[0]) / (self.n - 1))

    @property
    def duration_s(self) -> float:
        """``t[-1] - t[0]`` in s."""
        return float(self.t_s[-1] - self.t_s[0]) if self.n else 0.0

    def __repr__(self) -> str:
        return (f"Record(n={self.n}, Ts_s={self.Ts_s!r}, input_name={self.input_name!r}, "
                f"path={str(self.path) if self.path else None!r})")


def _unit_of(column: str) -> str:
    # Units live in the column name after the last underscore (u_V, force_N).
    if column in INPUT_COLUMNS:
        return INPUT_COLUMNS[column]
    head, sep, unit = column.rpartition("_")
    return unit if sep and head and unit else ""


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def load_record(path, input_column: str | None = None, min_samples: int = 2,
                check_limits: bool = True) -> Record:
    """Read and validate a record CSV.

    Parameters
    ----------
    path : str or os.PathLike
        The CSV file, header ``t_s,u_V,x_m`` or ``t_s,u_N,x_m``.
    input_column : str, optional
        Name of the input column.  By default the one of ``u_V`` / ``u_N`` present in the header
        is used (the record's :attr:`Record.input_name` and :attr:`Record.input_unit` report which);
        if both are present, name one.
    min_samples : int, optional
        Fewest samples accepted (at least 2, to define a step).
    check_limits : bool, optional
        Refuse samples beyond the physical limits of :mod:`studio.limits` (|x_m| above
        ``MAX_LENGTH_M``, |u_V| above ``MAX_VOLTAGE_V``: a unit mistake, not a stage).  False
        reads any finite value (the format itself round-trips every double).

    Returns
    -------
    Record
        The validated record.

    Raises
    ------
    DataError
        One line naming the file, the line or row, and the fix, for: a missing file, a missing or
        misnamed column, a row with the wrong number of cells, a non-numeric, NaN or inf cell,
        non-increasing time, a non-uniform step (beyond :data:`STEP_RTOL` of the median), fewer
        than ``min_samples`` samples, a constant input, or a file, a row count or a value beyond
        the limits of :mod:`studio.limits` (size, rows, |x_m| and |u_V|).
    """
    p = Path(path)
    where = str(p)
    if not p.is_file():
        raise DataError("file not found; check the path (records are CSV with header "
                        f"{_EXPECTED})", where=where)
    need = max(int(min_samples), 2)
    size = p.stat().st_size
    if size > MAX_RECORD_BYTES:
        raise DataError(f"{size / 2 ** 20:.0f} MB, above the studio's limit MAX_RECORD_BYTES = "
                        f"{MAX_RECORD_BYTES / 2 ** 20:.0f} MB; cut the record into shorter pieces",
                        where=where)

    try:
        fh = open(p, newline="", encoding="utf-8-sig")  # -sig: tolerate a spreadsheet's BOM
    except OSError as exc:
        raise DataError(f"cannot read the file ({exc.strerror}); check its permissions",
                        where=where) from None
    with fh:
        reader = csv.reader(fh)
        try:
            header = next(reader, None)
            if header is None:
                raise DataError(f"empty file; expected a header line {_EXPECTED} and data rows",
                                where=where)
            header = [c.strip() for c in header]
            found = ",".join(header)
            if header and all(_is_number(c) for c in header):
                raise DataError(f"line 1 is data, not a header; insert the header line {_EXPECTED}",
                                where=where)
            dup = sorted({c for c in header if header.count(c) > 1})
            if dup:
                raise DataError(f"line 1 (header): duplicate column(s) {dup}; keep one of each",
                                where=where)

            if input_column is None:
                present = [c for c in INPUT_COLUMNS if c in header]
                if len(present) > 1:
                    raise DataError(
                        f"line 1 (header): both {present} present; pass input_column= to choose "
                        "the input", where=where)
                in_col = present[0] if present else None
            else:
                in_col = str(input_column)
            missing = [c for c in ("t_s", in_col or "u_V or u_N", "x_m") if c not in header]
            if missing:
                exp = f"t_s,{in_col},x_m" if input_column is not None else _EXPECTED
                raise DataError(
                    f"line 1 (header): missing column(s) {', '.join(missing)}; found '{found}', "
                    f"expected {exp}; rename the header", where=where)
            unit = _unit_of(in_col)
            if not unit:
                raise DataError(
                    f"line 1 (header): input column '{in_col}' has no unit suffix; name it "
                    "<name>_<unit>, e.g. u_V or u_N", where=where)

            cols = [header.index("t_s"), header.index(in_col), header.index("x_m")]
            names = ["t_s", in_col, "x_m"]
            ncell = len(header)
            data: list[tuple[float, float, float]] = []
            line_of: list[int] = []  # CSV line of each data row, for messages after parsing
            for row in reader:
                if not row or all(not c.strip() for c in row):
                    continue  # blank lines (a trailing newline, an editor's empty last line)
                line = reader.line_num
                loc = f"line {line} (data row {len(data) + 1})"
                if len(data) >= MAX_RECORD_ROWS:
                    raise DataError(f"{loc}: more than {MAX_RECORD_ROWS} data rows (the studio's "
                                    "limit MAX_RECORD_ROWS); cut the record into shorter pieces",
                                    where=where)
                if len(row) != ncell:
                    raise DataError(
                        f"{loc}: {len(row)} cell(s), the header has {ncell}; fix the row's "
                        "separators or remove it", where=where)
                values = []
                for j, name in zip(cols, names):
                    cell = row[j].strip()
                    try:
                        v = float(cell)
                    except ValueError:
                        raise DataError(
                            f"{loc}, column {name}: non-numeric value {cell!r}; write a number "
                            "(decimal point '.', no units)", where=where) from None
                    if not math.isfinite(v):
                        raise DataError(
                            f"{loc}, column {name}: {cell!r} is not finite; remove or fill the "
                            "sample", where=where)
                    most = _MAGNITUDE.get(name if name != in_col else unit)
                    if check_limits and most is not None and abs(v) > most[0]:
                        raise DataError(
                            f"{loc}, column {name}: |{cell}| is above the studio's limit "
                            f"{most[1]} = {most[0]:g} {unit if name == in_col else 'm'}; check "
                            "the column's unit (SI: m, V)", where=where)
                    values.append(v)
                data.append((values[0], values[1], values[2]))
                line_of.append(line)
        except csv.Error as exc:
            raise DataError(f"line {reader.line_num}: malformed CSV ({exc}); fix the quoting",
                            where=where) from None
        except UnicodeDecodeError:
            raise DataError("not a UTF-8 text file; save the record as CSV text",
                            where=where) from None

    n = len(data)
    if n < need:
        raise DataError(
            f"{n} data row(s), fewer than the {need} required (min_samples); use a longer record",
            where=where)
    arr = np.array(data, dtype=float)
    t, u, x = arr[:, 0], arr[:, 1], arr[:, 2]

    dt = np.diff(t)
    bad = np.flatnonzero(dt <= 0.0)
    if bad.size:
        k = int(bad[0]) + 2  # 1-based data row of the later sample of the bad step
        raise DataError(
            f"line {line_of[k - 1]} (data row {k}): time {float(t[k - 1])!r} s is not after the "
            f"previous {float(t[k - 2])!r} s; sort the rows by t_s and remove duplicates", where=where)
    median = float(np.median(dt))
    dev = np.abs(dt - median) > STEP_RTOL * median
    if np.any(dev):
        i = int(np.flatnonzero(dev)[0])
        k = i + 2
        raise DataError(
            f"line {line_of[k - 1]} (data row {k}): time step {float(dt[i])!r} s differs from the median "
            f"step {median!r} s by more than {STEP_RTOL:g} relative; resample the record to a "
            "uniform step or fill the missing samples", where=where)
    if np.all(u == u[0]):
        raise DataError(
            f"data rows 1-{n}: input column '{in_col}' is constant ({float(u[0])!r} {unit}); a record "
            "without excitation cannot identify a model, record one with the input varying",
            where=where)
    return Record(t_s=t, u=u, x_m=x, input_name=in_col, input_unit=unit, path=p)


def write_record(path, t_s, u, x_m, input_name: str = "u_V", force: bool = False) -> Path:
    """Write a record CSV atomically, with floats that reload bit-identically.

    The file is written atomically (:func:`studio.outputs.write_csv`: a temporary file in the same
    directory, flushed to disk and moved into place), so a reader never sees a half-written
    record and a crash leaves the old file intact.  Floats are written with ``repr`` (the shortest string that
    round-trips), so :func:`load_record` gives back the same bits.

    Parameters
    ----------
    path : str or os.PathLike
        Destination CSV file; its directory must exist.
    t_s : array_like
        Times in s.
    u : array_like
        Input in the unit of ``input_name`` (V for ``u_V``, N for ``u_N``).
    x_m : array_like
        Displacement in m.
    input_name : str, optional
        Header of the input column, ``<name>_<unit>`` (default ``"u_V"``).
    force : bool, optional
        Overwrite an existing file (default False: refuse).

    Returns
    -------
    pathlib.Path
        The written file.

    Raises
    ------
    StudioError
        The file exists and ``force`` is False, the directory is missing, the arrays differ in
        length or hold NaN/inf, or ``input_name`` has no unit suffix.
    """
    p = Path(path)
    where = str(p)
    cols = {}
    for name, values in (("t_s", t_s), (input_name, u), ("x_m", x_m)):
        arr = np.asarray(values, dtype=float)
        if arr.ndim != 1:
            raise StudioError(f"{name} must be a 1-D array, got shape {arr.shape}", where=where)
        bad = np.flatnonzero(~np.isfinite(arr))
        if bad.size:
            raise StudioError(
                f"{name} has NaN or inf at index {bad[0]}; a record must be finite, fill or drop "
                "those samples", where=where)
        cols[name] = arr
    if len({a.size for a in cols.values()}) != 1:
        sizes = ", ".join(f"{k}={a.size}" for k, a in cols.items())
        raise StudioError(f"arrays differ in length ({sizes}); pass equal-length arrays",
                          where=where)
    if input_name in ("t_s", "x_m") or not _unit_of(input_name) or "," in input_name:
        raise StudioError(
            f"input_name {input_name!r} must be <name>_<unit>, e.g. u_V or u_N", where=where)
    from studio.outputs import write_csv

    # write_csv refuses an existing file (without force), a missing or unwritable directory, and
    # a file that appears while it writes (a concurrent run)
    write_csv(p, cols, force=force)
    return p


def record_slice(record: Record, t_start_s: float | None = None,
                 t_end_s: float | None = None) -> Record:
    """The samples of ``record`` with ``t_start_s <= t <= t_end_s``, times unchanged.

    Parameters
    ----------
    record : Record
        The record to cut.
    t_start_s : float, optional
        Start time in s (default: the first sample).
    t_end_s : float, optional
        End time in s, inclusive (default: the last sample).

    Returns
    -------
    Record
        A new record (same input name, unit and path) with at least two samples.  Its times are
        not shifted to start at zero.

    Raises
    ------
    StudioError
        If the window holds fewer than two samples.
    """
    t = record.t_s
    lo = -math.inf if t_start_s is None else float(t_start_s)
    hi = math.inf if t_end_s is None else float(t_end_s)
    # Grid times carry rounding errors (and the real record a 1e-5 relative jitter); a
    # tolerance of a thousandth of a step keeps samples that sit on the window's edges.
    tol = 1e-3 * record.Ts_s if record.n > 1 else 0.0
    mask = (t >= lo - tol) & (t <= hi + tol)
    if np.count_nonzero(mask) < 2:
        where = str(record.path) if record.path else None
        raise StudioError(
            f"window [{lo!r}, {hi!r}] s holds {int(np.count_nonzero(mask))} sample(s) of a "
            f"record spanning [{float(t[0])!r}, {float(t[-1])!r}] s; widen the window",
            where=where)
    return Record(t_s=t[mask], u=record.u[mask], x_m=record.x_m[mask],
                  input_name=record.input_name, input_unit=record.input_unit, path=record.path)
