"""Everything the studio writes, written once: atomic files, staged directories, JSON values.

Policy
------
Every command checks its outputs before the work (so that a mistake costs no minutes) and its
final write refuses again to replace what appeared meanwhile: a concurrent run's file is never
replaced unless the user passed ``--force``.  Callers pass the user's ``--force`` on, never
``True``.  Up front, an output must name a file (not a directory) in an existing directory, or
a directory whose nearest existing ancestor is a directory; and that directory must be
writable, which is tested by creating and removing a temporary file in it (permission bits do
not stop root, so :func:`os.access` is not enough).  Errors are one line naming the path and the
fix.

Files
-----
:func:`write_text` and :func:`write_bytes` (and :func:`atomic_file` for writers that want a
path, such as matplotlib's ``savefig`` or a Parquet writer) write into a temporary file
``.NAME.*.tmp`` in the target's directory, flush it to disk and then move it into place:

- without ``force`` with :func:`os.link`, which fails if the target exists: a file that appeared
  while the work ran (a concurrent run) is never replaced, and the error names it;
- with ``force`` with :func:`os.replace` (atomic on POSIX).

A reader sees the old file or the complete new one, never half of one; on any exception (and on
Ctrl-C, or SIGTERM turned into an exception by the CLI) the temporary file is removed.

Directories
-----------
:class:`StagedDirectory` builds a directory under a temporary name ``.NAME.tmp-*`` beside its
target and renames it into place when complete (:meth:`StagedDirectory.publish`) with a rename
that refuses to replace anything (``renameat2(RENAME_NOREPLACE)`` where the kernel has it).
``studio run`` publishes its report this way, ``studio codegen`` its C module.

The published directory lists the studio's files in ``.studio-files`` (one relative path a
line).  ``--force`` on an existing directory replaces only what the studio wrote there: the old
directory is renamed aside, the new one renamed in, and every file of the old one that its
``.studio-files`` does not list (a user's Makefile, notes) is moved into the new one; then the
aside directory is deleted.  A user's file whose path the new output writes too is refused at
publish, before anything is replaced, naming it.  A directory written before the listing
existed is judged by the caller's ``legacy_owned`` rule (the documented layout of a report, the
``files`` of ``codegen.json``); without one, every file in it counts as the user's.  Internal
directories that are wholly the studio's (the stage cache) pass ``keep_unlisted=False`` and are
replaced whole, without a listing.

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

The module is long because it is the one place where the studio writes: split, the policy above
would live in two places.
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
from studio.interrupts import deferring_signals, raise_if_stop_pending, signals_deferred

#: every output moved into place by this process, in order (the command line says which ones
#: were complete when a stop came)
WRITTEN: list[Path] = []

__all__ = ["check_out_file", "check_out_dir", "atomic_file", "write_text", "write_bytes",
           "StagedDirectory", "check_target", "LISTING", "json_safe", "private_tempdir", "csv_text",
           "write_csv", "read_csv", "write_parquet", "read_parquet", "parquet_metadata"]


# -- files ---------------------------------------------------------------------------------------

def _probe_writable(directory: Path, where: str) -> None:
    """Create and remove a temporary file in ``directory``: the only writability test that holds
    for root (who ignores permission bits) and for read-only mounts."""
    try:
        fd, name = tempfile.mkstemp(dir=directory, prefix=".studio-probe-", suffix=".tmp")
    except OSError as exc:
        raise StudioError(f"cannot write in {str(directory)!r} ({exc.strerror}); choose another "
                          "--out or make the directory writable", where=where) from None
    os.close(fd)
    os.unlink(name)


def _existing_ancestor(path: Path, where: str) -> Path:
    """The nearest existing ancestor of ``path`` (which is missing), refused if not a directory."""
    parent = path.parent if str(path.parent) else Path(".")
    while not (parent.exists() or parent.is_symlink()) and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise StudioError(f"{str(parent)!r} is not a directory; choose another --out",
                          where=where)
    return parent


def check_out_file(path, force: bool) -> Path:
    """Refuse an output file before any work: an existing one without ``force``, a missing or
    unwritable directory, a directory in its place.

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
        if parent.exists():
            raise StudioError(f"{str(parent)!r} is not a directory; choose another --out",
                              where=str(path))
        raise StudioError("output directory does not exist; create it first",
                          where=str(parent))
    _probe_writable(parent, str(path))
    return path


def check_out_dir(path) -> Path:
    """Refuse, before any work, a directory that files are to be written into (created if
    missing): a file in its place, a file among its ancestors, an unwritable directory.

    Parameters
    ----------
    path : str or os.PathLike
        The directory.

    Returns
    -------
    pathlib.Path

    Raises
    ------
    StudioError
        One line naming the directory and the fix.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise StudioError("exists and is not a directory; choose another --out", where=str(path))
    _probe_writable(path if path.is_dir() else _existing_ancestor(path, str(path)), str(path))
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
        raise_if_stop_pending()  # a stop a library swallowed while the file was made: not moved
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

#: the file of a published directory that lists the studio's files in it (see the module docstring)
LISTING = ".studio-files"
_LISTING_HEADER = ("# written by piezo-studio: its files in this directory, replaced or removed "
                   "by --force; any other file is kept\n")


def check_target(target, force: bool, what: str = "a report", allow_empty: bool = False) -> None:
    """Refuse an output directory before any work: an existing one without ``force`` (an empty
    one too, unless ``allow_empty``), a file in its place or among its ancestors, a parent that
    cannot be written."""
    target = Path(target)
    if target.exists() and not target.is_dir():
        raise StudioError("exists and is not a directory; choose another --out",
                          where=str(target))
    if target.exists() and not force and not (allow_empty and not any(target.iterdir())):
        raise StudioError(f"{what} exists here{' and is not empty' if allow_empty else ''}; "
                          "pass --force to replace it (or --out DIR)", where=str(target))
    _probe_writable(_existing_ancestor(target, str(target)), str(target))


_RENAME_NOREPLACE = 1
_renameat2 = None


def _rename_noreplace(src: Path, dst: Path) -> None:
    """Rename ``src`` to ``dst``; :class:`FileExistsError` if ``dst`` exists, even if it appeared
    a moment ago (``renameat2(RENAME_NOREPLACE)`` where available, else a check and a rename)."""
    global _renameat2
    if _renameat2 is None:
        _renameat2 = False
        try:
            import ctypes
            import ctypes.util

            libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
            fn = libc.renameat2
            fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p,
                           ctypes.c_uint]
            fn.restype = ctypes.c_int
            _renameat2 = fn
        except (OSError, AttributeError):
            pass
    if _renameat2:
        import ctypes
        import errno

        at_fdcwd = -100
        if _renameat2(at_fdcwd, os.fsencode(src), at_fdcwd, os.fsencode(dst),
                      _RENAME_NOREPLACE) == 0:
            return
        err = ctypes.get_errno()
        if err not in (errno.EINVAL, errno.ENOSYS, errno.EOPNOTSUPP):
            raise OSError(err, os.strerror(err), str(src), None, str(dst)) \
                if err != errno.EEXIST else FileExistsError(err, os.strerror(err), str(dst))
    if os.path.lexists(dst):  # no renameat2 (or not on this file system): two steps
        raise FileExistsError(17, "File exists", str(dst))
    os.rename(src, dst)


def _entries(root: Path) -> list[str]:
    """Relative POSIX paths of the files, symbolic links and empty directories under ``root``."""
    found = []
    for dirpath, dirnames, filenames in os.walk(root):
        here = Path(dirpath)
        for d in list(dirnames):
            if (here / d).is_symlink():
                dirnames.remove(d)
                filenames.append(d)
        if here != root and not dirnames and not filenames:
            found.append(here.relative_to(root).as_posix())
        found.extend((here / f).relative_to(root).as_posix() for f in filenames)
    return sorted(found)


def _read_listing(directory: Path):
    """The set of paths of ``directory``'s listing, or None if it has none."""
    try:
        text = (directory / LISTING).read_text(encoding="utf-8")
    except (FileNotFoundError, NotADirectoryError, UnicodeDecodeError):
        return None
    return {line for line in text.splitlines() if line and not line.startswith("#")}


class StagedDirectory:
    """A temporary directory that becomes ``target`` on :meth:`publish`.

    Parameters
    ----------
    target : str or os.PathLike
        The directory to (re)place.
    force : bool
        Replace an existing non-empty ``target`` (only the studio's files in it, see the module
        docstring); without it an existing one is a one-line :class:`StudioError` (raised by the
        constructor, before any work is done, and again at :meth:`publish`, in case another run
        wrote it meanwhile).
    what : str
        What the directory holds, for the error message ("a report", "a C module").
    allow_empty : bool
        An existing empty ``target`` is no obstacle.
    keep_unlisted : bool
        Write the listing ``.studio-files`` and, on ``force``, keep the files of the old target
        that its listing does not name (default).  False: the directory is wholly the studio's
        (a cache entry) and is replaced whole.
    legacy_owned : callable, optional
        ``legacy_owned(target) -> callable or None``: for a target without a listing (written
        before it existed), a rule ``owned(relative_posix_path) -> bool`` naming the studio's
        files, or None if the target is not the studio's at all (every file is the user's).
    is_output : bool
        Whether the directory is a result the command line reports as written when a stop
        comes (False for the studio's own stores, such as a cache entry).

    Examples
    --------
    >>> with StagedDirectory("results/thesis", force=True) as stage:  # doctest: +SKIP
    ...     (stage.path / "REPORT.md").write_text("...")
    ...     stage.publish()
    """

    def __init__(self, target, force: bool = False, what: str = "a report",
                 allow_empty: bool = False, keep_unlisted: bool = True, legacy_owned=None,
                 is_output: bool = True):
        self.target = Path(target)
        self.is_output = is_output  # False: the studio's own store (a cache entry), not a result
        self.force = bool(force)
        self.what = what
        self.allow_empty = allow_empty
        self.keep_unlisted = keep_unlisted
        self.legacy_owned = legacy_owned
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

    def _owned(self, directory: Path):
        """The rule ``owned(rel) -> bool`` for the studio's files in an existing directory."""
        listed = _read_listing(directory)
        if listed is None:
            rule = self.legacy_owned(directory) if self.legacy_owned is not None else None
            return rule or (lambda rel: False)
        parents = {q.as_posix() for rel in listed for q in Path(rel).parents}
        return lambda rel: rel in listed or rel in parents

    def _unlisted(self, directory: Path) -> list[str]:
        """The entries of ``directory`` that are not the studio's (see the module docstring)."""
        if not self.keep_unlisted or directory.is_symlink() or not directory.is_dir():
            return []
        owned = self._owned(directory)
        return [rel for rel in _entries(directory) if rel != LISTING and not owned(rel)]

    def _collision(self, rel: str) -> bool:
        """Whether keeping the user's ``rel`` would clash with the staged output."""
        new = self.path / rel
        if os.path.lexists(new):
            return True
        return any(os.path.lexists(self.path / q) and not (self.path / q).is_dir()
                   for q in Path(rel).parents if str(q) != ".")

    @deferring_signals  # a stop cannot leave the old report renamed aside and the new one out
    def publish(self) -> Path:
        """Move the staged directory onto the target (see the module docstring).

        Raises
        ------
        StudioError
            The target appeared meanwhile (without ``force``), or it holds a file of the user's
            at a path the new output writes; nothing is replaced then.
        """
        raise_if_stop_pending()  # a stop a library swallowed while it was made: not published
        # what is there now may be replaced (if the check allows); what appears from here on is
        # another run's, and the rename below refuses to replace it
        existed = self.target.exists() or self.target.is_symlink()
        check_target(self.target, self.force, self.what, self.allow_empty)
        if self.keep_unlisted:
            files = [rel for rel in _entries(self.path) if rel != LISTING]
            (self.path / LISTING).write_text(_LISTING_HEADER + "".join(f + "\n" for f in files),
                                             encoding="utf-8")
            for rel in self._unlisted(self.target) if existed else ():
                if self._collision(rel):
                    raise StudioError(
                        f"{rel} here is not the studio's (not in {LISTING}) and the new output "
                        "writes it too; move it away, or choose another --out",
                        where=str(self.target))
        aside = None
        if existed:
            aside = self.target.parent / f".{self.target.name}.old-{uuid.uuid4().hex[:8]}"
            _rename_noreplace(self.target, aside)
        try:
            _rename_noreplace(self.path, self.target)
        except FileExistsError:
            if aside is not None:
                try:
                    _rename_noreplace(aside, self.target)
                except OSError:
                    raise StudioError(f"another run published here meanwhile; the previous "
                                      f"directory is kept as {aside.name}",
                                      where=str(self.target)) from None
            raise StudioError(f"{self.what} appeared here while this run worked (another "
                              "run?); nothing was replaced, run again with --force to replace "
                              "it", where=str(self.target)) from None
        except BaseException:
            if aside is not None:
                _rename_noreplace(aside, self.target)
            raise
        self.published = True
        if self.is_output:
            WRITTEN.append(self.target)
        if aside is not None:
            self._keep_unlisted_from(aside)
        return self.target

    def _keep_unlisted_from(self, aside: Path) -> None:
        """Move the user's entries of the old directory into the published one, then delete it."""
        left = []
        for rel in self._unlisted(aside):
            src, dst = aside / rel, self.target / rel
            try:
                dst.parent.mkdir(parents=True, exist_ok=True)
                _rename_noreplace(src, dst)
            except OSError:
                left.append(rel)
        if left:  # a file that appeared meanwhile where the new output wrote one: keep it
            raise StudioError(f"published, but {left[0]} of the previous directory clashes with "
                              f"the new output; it is kept in {aside}: move it back by hand",
                              where=str(self.target))
        if aside.is_dir() and not aside.is_symlink():
            shutil.rmtree(aside, ignore_errors=True)
        else:
            aside.unlink(missing_ok=True)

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
