"""Everything the studio writes, written once: atomic files, staged directories, JSON values.

Files
-----
:func:`write_text` and :func:`write_bytes` (and :func:`atomic_file` for writers that want a
path, such as matplotlib's ``savefig`` or a Parquet writer) write into a temporary file in the
target's directory, flush it to disk and then move it into place:

- without ``force`` with :func:`os.link`, which fails if the target exists: a file that appeared
  while the work ran (a concurrent run) is never replaced, and the error names it;
- with ``force`` with :func:`os.replace` (atomic on POSIX).

A reader sees the old file or the complete new one, never half of one; on any exception (and on
Ctrl-C) the temporary file is removed.

Directories
-----------
:class:`StagedDirectory` builds a directory under a temporary name beside its target and renames
it into place when complete (:meth:`StagedDirectory.publish`); an existing target is renamed
aside first and deleted only once the new one is in.  ``studio run`` publishes its report this
way, ``studio codegen`` its C module.

Columns
-------
Named float columns go to CSV (:func:`write_csv`, ``repr`` floats, for records a user edits) or
to Parquet (:func:`write_parquet`, for the long series of a report): one row group of required
DOUBLE columns, PLAIN-encoded and zstd-compressed, with the file's key-value metadata for what
the columns are about.  Both read back bit-identically (:func:`read_csv`, :func:`read_parquet`).
No dictionary or byte-stream-split encoding, no Arrow extension types and no stored Arrow schema:
every Parquet reader (pandas, polars, MATLAB's ``parquetread``, DuckDB) reads the file as plain
columns of doubles.

JSON
----
:func:`json_safe` is the one converter from result trees (numpy scalars and arrays, tuples,
paths) to JSON values.  ``nonfinite="null"`` (the default) gives strict JSON for ``results.json``
and ``--json``; ``"keep"`` leaves NaN and infinities as floats (the stage cache's JSON allows
them, so a cached result reads back exactly); ``float_format`` and ``drop_key`` let the manifest
build its canonical hashing form on the same walk.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
import uuid
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from studio.errors import StudioError
from studio.interrupts import deferring_signals, signals_deferred

#: every output moved into place by this process, in order (the command line says which ones
#: were complete when a stop came)
WRITTEN: list[Path] = []

__all__ = ["check_out_file", "atomic_file", "write_text", "write_bytes", "StagedDirectory",
           "check_target", "json_safe", "private_tempdir", "csv_text", "write_csv", "read_csv",
           "write_parquet", "read_parquet", "parquet_metadata"]


# -- files ---------------------------------------------------------------------------------------

def check_out_file(path, force: bool) -> Path:
    """Refuse an output file before any work: an existing one without ``force``, a missing
    directory, a directory in its place.

    Parameters
    ----------
    path : str or os.PathLike
        The file to be written.
    force : bool
        Whether an existing file may be replaced.

    Returns
    -------
    pathlib.Path

    Raises
    ------
    StudioError
        One line naming the file and the fix.
    """
    path = Path(path)
    if path.is_dir():
        raise StudioError("is a directory; name a file to write", where=str(path))
    if path.exists() and not force:
        raise StudioError("output exists; pass --force to overwrite it", where=str(path))
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise StudioError("output directory does not exist; create it first",
                          where=str(parent))
    return path


def _umask_mode(path: Path, directory: bool = False) -> None:
    # mkstemp and mkdtemp create private files (0600) and directories (0700); an output is an
    # ordinary file or directory, as open() or mkdir() would make it under the user's umask.
    mask = os.umask(0)
    os.umask(mask)
    os.chmod(path, (0o777 if directory else 0o666) & ~mask)


@contextmanager
def atomic_file(path, force: bool = False, suffix: str = ""):
    """A temporary path beside ``path`` that becomes ``path`` when the block ends without error.

    Parameters
    ----------
    path : str or os.PathLike
        The destination file.
    force : bool
        Replace an existing file; without it the move fails if ``path`` exists by then.
    suffix : str
        Ending of the temporary name (some writers choose the format by it, e.g. ``".png"``).

    Yields
    ------
    pathlib.Path
        Where to write.

    Raises
    ------
    StudioError
        The destination exists (without ``force``) or its directory is missing.
    """
    path = check_out_file(path, force)
    parent = path.parent if str(path.parent) else Path(".")
    fd, tmp_name = tempfile.mkstemp(dir=parent, prefix=f".{path.name}.", suffix=f".tmp{suffix}")
    os.close(fd)
    tmp = Path(tmp_name)
    held = None
    try:
        _umask_mode(tmp)
        yield tmp
        # a stop now waits until the file is in place (or not) and the temporary one is gone
        held = signals_deferred()
        held.__enter__()
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        if force:
            os.replace(tmp, path)
        else:
            try:
                os.link(tmp, path)
            except FileExistsError:
                raise StudioError("output appeared while this run worked (another run?); "
                                  "nothing was replaced, pass --force to overwrite it",
                                  where=str(path)) from None
            except OSError:
                # a file system without hard links: the check and the rename are two steps
                check_out_file(path, False)
                os.replace(tmp, path)
        WRITTEN.append(path)
    finally:
        tmp.unlink(missing_ok=True)
        if held is not None:
            held.__exit__(None, None, None)


def write_bytes(path, data: bytes, force: bool = False) -> Path:
    """Write ``data`` to ``path`` atomically (see the module docstring)."""
    with atomic_file(path, force) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def write_text(path, text: str, force: bool = False) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically (see the module docstring)."""
    return write_bytes(path, text.encode("utf-8"), force)


def private_tempdir(prefix: str) -> Path:
    """A new temporary directory (removed by its user), with ordinary permissions."""
    path = Path(tempfile.mkdtemp(prefix=prefix))
    _umask_mode(path, directory=True)
    return path


# -- directories ---------------------------------------------------------------------------------

def check_target(target, force: bool, what: str = "a report", allow_empty: bool = False) -> None:
    """Refuse an existing output directory without ``force`` (an empty one too, unless
    ``allow_empty``), and a target that is a file."""
    target = Path(target)
    if target.exists() and not target.is_dir():
        raise StudioError("exists and is not a directory; choose another --out",
                          where=str(target))
    if target.exists() and not force and not (allow_empty and not any(target.iterdir())):
        raise StudioError(f"{what} exists here{' and is not empty' if allow_empty else ''}; "
                          "pass --force to replace it (or --out DIR)", where=str(target))


class StagedDirectory:
    """A temporary directory that becomes ``target`` on :meth:`publish`.

    Parameters
    ----------
    target : str or os.PathLike
        The directory to (re)place.
    force : bool
        Replace an existing non-empty ``target``; without it an existing one is a one-line
        :class:`StudioError` (raised by the constructor, before any work is done, and again at
        :meth:`publish`, in case another run wrote it meanwhile).
    what : str
        What the directory holds, for the error message ("a report", "a C module").
    allow_empty : bool
        An existing empty ``target`` is no obstacle.

    Examples
    --------
    >>> with StagedDirectory("results/thesis", force=True) as stage:  # doctest: +SKIP
    ...     (stage.path / "REPORT.md").write_text("...")
    ...     stage.publish()
    """

    def __init__(self, target, force: bool = False, what: str = "a report",
                 allow_empty: bool = False):
        self.target = Path(target)
        self.force = bool(force)
        self.what = what
        self.allow_empty = allow_empty
        check_target(self.target, self.force, what, allow_empty)
        self.path: Path | None = None
        self.published = False

    def __enter__(self) -> "StagedDirectory":
        parent = self.target.parent
        try:
            parent.mkdir(parents=True, exist_ok=True)
            self.path = Path(tempfile.mkdtemp(dir=parent, prefix=f".{self.target.name}.tmp-"))
        except OSError as exc:
            raise StudioError(f"cannot create the output directory ({exc.strerror}); choose "
                              "another --out", where=str(self.target)) from None
        _umask_mode(self.path, directory=True)
        return self

    @deferring_signals  # a stop cannot leave the old report renamed aside and the new one out
    def publish(self) -> Path:
        """Move the staged directory onto the target (see the module docstring)."""
        check_target(self.target, self.force, self.what, self.allow_empty)
        aside = None
        if self.target.exists() or self.target.is_symlink():
            aside = self.target.parent / f".{self.target.name}.old-{uuid.uuid4().hex[:8]}"
            os.replace(self.target, aside)
        try:
            os.replace(self.path, self.target)
        except BaseException:
            if aside is not None:
                os.replace(aside, self.target)
            raise
        self.published = True
        WRITTEN.append(self.target)
        if aside is not None:
            if aside.is_dir() and not aside.is_symlink():
                shutil.rmtree(aside, ignore_errors=True)
            else:
                aside.unlink(missing_ok=True)
        return self.target

    def discard(self) -> None:
        """Delete the staged directory (nothing else is touched)."""
        if self.path is not None and self.path.exists() and not self.published:
            shutil.rmtree(self.path, ignore_errors=True)

    def __exit__(self, exc_type, exc, tb):
        self.discard()
        return False


# -- JSON values ---------------------------------------------------------------------------------

def json_safe(obj, nonfinite: str = "null", float_format=None, drop_key=None):
    """A JSON-ready copy of a result tree.

    Parameters
    ----------
    obj : dict, list, tuple, numpy array or scalar, pathlib.Path, float, int, bool, str or None
        The tree (any units).
    nonfinite : {"null", "keep", "string"}
        NaN and infinities as None (strict JSON), kept as floats, or as the strings ``"nan"``,
        ``"inf"``, ``"-inf"``.
    float_format : callable, optional
        Applied to every finite float (the manifest's canonical form writes 12 digits).
    drop_key : callable, optional
        ``drop_key(key) -> bool``: dictionary entries to leave out.

    Returns
    -------
    object
        Dict keys as strings, sequences as lists, numpy values as Python ones, paths as strings.
    """
    def walk(v):
        if isinstance(v, dict):
            return {str(k): walk(x) for k, x in v.items()
                    if drop_key is None or not drop_key(str(k))}
        if isinstance(v, (list, tuple)):
            return [walk(x) for x in v]
        if isinstance(v, np.ndarray):
            return walk(v.tolist())
        if isinstance(v, (bool, np.bool_)):
            return bool(v)
        if isinstance(v, (int, np.integer)):
            return int(v)
        if isinstance(v, (float, np.floating)):
            f = float(v)
            if not math.isfinite(f):
                if nonfinite == "null":
                    return None
                if nonfinite == "string":
                    return "nan" if math.isnan(f) else ("inf" if f > 0 else "-inf")
                return f
            return float_format(f) if float_format is not None else f
        if isinstance(v, Path):
            return str(v)
        return v

    if nonfinite not in ("null", "keep", "string"):
        raise ValueError("nonfinite must be 'null', 'keep' or 'string'")
    return walk(obj)


# -- columns of numbers --------------------------------------------------------------------------

def csv_text(columns: dict) -> str:
    """CSV text of named float columns: a header, then ``repr`` floats (the shortest strings that
    read back bit-identically)."""
    names = list(columns)
    arrays = [np.asarray(columns[n], float).tolist() for n in names]
    lines = [",".join(names)]
    lines.extend(",".join(repr(v) for v in row) for row in zip(*arrays))
    return "\n".join(lines) + "\n"


def write_csv(path, columns: dict, force: bool = False) -> Path:
    """Write named float columns (see :func:`csv_text`) to ``path`` atomically."""
    return write_text(path, csv_text(columns), force)


def read_csv(path) -> dict:
    """The columns (name -> float array) of a CSV written by :func:`write_csv`."""
    with open(path, encoding="utf-8") as fh:
        names = fh.readline().strip().split(",")
    data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    return {n: data[:, i] for i, n in enumerate(names)}


#: zstd level of :func:`write_parquet`.  On the thesis' series (100 001 rows of five columns)
#: levels 17 to 22 give the same size, 20 % below the default level 3, and 17 takes half the
#: time of 19 (about 1.5 s a file).
PARQUET_ZSTD_LEVEL = 17


def write_parquet(path, columns: dict, metadata: dict | None = None, force: bool = False) -> Path:
    """Write named float columns to a zstd-compressed Parquet file atomically.

    Parameters
    ----------
    path : str or os.PathLike
        The destination file (``.parquet``).
    columns : dict
        Column name -> 1-D array of equal length (any unit; stored as float64, unchanged).
    metadata : dict, optional
        The file's key-value metadata: string values as they are, any other value as JSON text
        (:func:`json_safe` first, so numpy values and NaN are fine).
    force : bool
        Replace an existing file.

    Returns
    -------
    pathlib.Path

    Raises
    ------
    ValueError
        A column that is not 1-D, or columns of different lengths.
    StudioError
        The destination exists (without ``force``) or its directory is missing.

    Examples
    --------
    >>> write_parquet("ff.parquet", {"t_s": t, "x_m": x},
    ...               metadata={"scenario_index": 3})  # doctest: +SKIP
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    arrays = {str(k): np.asarray(v, dtype=np.float64) for k, v in columns.items()}
    lengths = {a.shape[0] if a.ndim == 1 else -1 for a in arrays.values()}
    if -1 in lengths or len(lengths) > 1:
        raise ValueError("write_parquet: columns must be 1-D arrays of one length; got shapes "
                         + ", ".join(f"{k} {a.shape}" for k, a in arrays.items()))
    # required (non-nullable) doubles: NaN stays a value, and there are no definition levels
    schema = pa.schema([pa.field(k, pa.float64(), nullable=False) for k in arrays])
    table = pa.table(list(arrays.values()), schema=schema)
    kv = {str(k): v if isinstance(v, str) else json.dumps(json_safe(v), allow_nan=False)
          for k, v in (metadata or {}).items()}
    with atomic_file(path, force, suffix=".parquet") as tmp:
        with pq.ParquetWriter(tmp, schema, compression="zstd",
                              compression_level=PARQUET_ZSTD_LEVEL, use_dictionary=False,
                              store_schema=False, write_statistics=True) as writer:
            writer.write_table(table, row_group_size=max(1, table.num_rows))
            # here rather than in the schema: without the stored Arrow schema (store_schema),
            # pyarrow drops a schema's metadata (add_key_value_metadata: pyarrow >= 17)
            if kv:
                writer.add_key_value_metadata(kv)
    return Path(path)


def read_parquet(path) -> dict:
    """The columns (name -> float64 array, writable) of a Parquet file such as
    :func:`write_parquet` writes."""
    import pyarrow.parquet as pq

    table = pq.read_table(path)
    # a copy: Arrow's zero-copy view would be read-only, unlike the arrays of read_csv
    return {name: np.array(table.column(name).to_numpy(), dtype=np.float64)
            for name in table.column_names}


def parquet_metadata(path) -> dict:
    """The key-value metadata (str -> str) of a Parquet file, without Arrow's own schema entry.

    Values that :func:`write_parquet` got as other than strings are JSON text
    (``json.loads`` them).
    """
    import pyarrow.parquet as pq

    raw = pq.read_metadata(path).metadata or {}
    return {k.decode("utf-8"): v.decode("utf-8") for k, v in raw.items()
            if k != b"ARROW:schema"}
