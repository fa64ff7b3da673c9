"""Cache of design-flow stage results, keyed by the hash of each stage's inputs.

Location
--------
``flow/`` in the studio's cache directory (:func:`studio.numerics.compile.cache_root`:
``$STUDIO_CACHE_DIR``, else ``$XDG_CACHE_HOME/piezo-studio``, else ``~/.cache/piezo-studio``);
``studio run --cache-dir DIR`` overrides it, ``--no-cache`` turns caching off.  A user cache rather than one inside ``results/`` because a report may be
written anywhere (``--out``) and the same stage (say, tuning the IMC on the thesis problem) is
shared by every report of that problem; deleting the directory is always safe.

Layout: ``<root>/<stage>/<key>/result.json`` plus, for stages that make files (the exported C),
``<root>/<stage>/<key>/files/``.  An entry is written into a temporary directory and renamed into
place, so a reader sees a complete entry or none; an unreadable entry counts as a miss.

Key
---
``sha256`` of the canonical JSON (:func:`studio.report.manifest.canonical_json`) of
``{"stage": name, "code": code_hash(), "inputs": inputs}``.  ``inputs`` is what the stage
declares it depends on (the problem's relevant sections, the flow options, the results of earlier
stages).  :func:`code_hash` covers the source of the whole ``studio`` package, so any change of
the code re-runs every stage: a stage cannot know which of the functions it calls has changed.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from functools import lru_cache
from pathlib import Path

from studio.errors import StudioError
from studio.outputs import StagedDirectory
from studio.report.manifest import canonical_json

CACHE_FORMAT = "piezo-studio/stage-cache/1"


def default_cache_dir() -> Path:
    """The cache directory when none is given: ``flow/`` in the studio's cache
    (:func:`studio.numerics.compile.cache_root`)."""
    from studio.numerics.compile import cache_root

    return cache_root() / "flow"


@lru_cache(maxsize=1)
def code_hash() -> str:
    """sha256 (hex) over the path and bytes of every ``.py`` file of the ``studio`` package."""
    import studio

    root = Path(studio.__file__).resolve().parent
    h = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        h.update(str(path.relative_to(root)).encode())
        h.update(b"\0")
        h.update(path.read_bytes())
        h.update(b"\0")
    return h.hexdigest()


def stage_key(stage: str, inputs) -> str:
    """Cache key (hex sha256) of ``stage`` with ``inputs`` under the current code."""
    text = canonical_json({"stage": stage, "code": code_hash(), "inputs": inputs})
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


class StageCache:
    """Stage results on disk (see the module docstring).

    Parameters
    ----------
    root : str or os.PathLike
        Cache directory (created on the first write).
    """

    def __init__(self, root):
        self.root = Path(root)

    def _entry(self, stage: str, key: str) -> Path:
        safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in stage)
        return self.root / safe / key

    def get(self, stage: str, key: str):
        """``(result, files_dir)`` of a stored entry, or None on a miss.

        ``files_dir`` is the entry's ``files/`` directory or None when the stage stored none.
        """
        entry = self._entry(stage, key)
        try:
            doc = json.loads((entry / "result.json").read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return None
        if not isinstance(doc, dict) or doc.get("format") != CACHE_FORMAT or "result" not in doc:
            return None
        files = entry / "files"
        return doc["result"], (files if files.is_dir() else None)

    def put(self, stage: str, key: str, result, files_dir: Path | None = None) -> None:
        """Store ``result`` (JSON-serialisable) and a copy of ``files_dir`` atomically.

        A failure to write (read-only or full disk) is not an error of the flow: the entry is
        simply not stored.
        """
        entry = self._entry(stage, key)
        try:
            # another run may store the same entry meanwhile: equal keys mean equal results
            with StagedDirectory(entry, force=True, what="a cache entry",
                                 keep_unlisted=False, is_output=False) as staged:
                (staged.path / "result.json").write_text(
                    json.dumps({"format": CACHE_FORMAT, "stage": stage, "result": result}),
                    encoding="utf-8")
                if files_dir is not None and Path(files_dir).is_dir():
                    shutil.copytree(files_dir, staged.path / "files")
                staged.publish()
        except (OSError, StudioError):
            pass
