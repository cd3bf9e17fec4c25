"""Disk cache of front-end results (``.npz`` files keyed by a SHA-256 of their inputs).

Key = SHA-256 of a canonical JSON document holding: the result kind (``features`` or
``triplets``), the dataset name, the frame ids, a fingerprint of each image (file size and
modification time in ns, or the SHA-256 of the file's bytes, or of an in-memory array's
bytes, shape and dtype), the front-end parameters, the calibration, the OpenCV version and
:data:`CACHE_FORMAT`.  Anything that changes a result changes the key, so stale entries are
never read; they are only left behind (delete the folder to reclaim space).

Location: the ``cache_dir`` passed in, else ``$JAXNAV_FRONTEND_CACHE_DIR``, else
``$XDG_CACHE_HOME/jaxnav/frontend``, else ``~/.cache/jaxnav/frontend``.  (It is not the XLA
compilation cache's ``$JAXNAV_CACHE_DIR``: that one is size-capped and may be ``off``.)  Files are written to
a temporary name and renamed, so a crashed or concurrent run never leaves a half-written
entry under a valid name; an unreadable entry is treated as a miss.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import tempfile
import zipfile
from pathlib import Path
from typing import Any

import cv2
import numpy as np

#: Bump when the layout or meaning of a cached result changes.
CACHE_FORMAT = 1


def default_cache_dir() -> Path:
    """``$JAXNAV_FRONTEND_CACHE_DIR``, else ``$XDG_CACHE_HOME/jaxnav/frontend``, else
    ``~/.cache/jaxnav/frontend``."""
    if os.environ.get("JAXNAV_FRONTEND_CACHE_DIR"):
        return Path(os.environ["JAXNAV_FRONTEND_CACHE_DIR"]).expanduser()
    base = Path(os.environ["XDG_CACHE_HOME"]) if os.environ.get("XDG_CACHE_HOME") else Path.home() / ".cache"
    return base / "jaxnav" / "frontend"


def file_fingerprint(path: str | Path, mode: str = "stat") -> dict[str, Any]:
    """Fingerprint of an image file: ``{"size", "mtime_ns"}`` (``mode="stat"``, cheap) or
    ``{"size", "sha256"}`` (``mode="content"``, survives copies and touches)."""
    p = Path(path)
    st = p.stat()
    if mode == "stat":
        return {"size": st.st_size, "mtime_ns": st.st_mtime_ns}
    if mode == "content":
        return {"size": st.st_size, "sha256": hashlib.sha256(p.read_bytes()).hexdigest()}
    raise ValueError(f"fingerprint mode must be 'stat' or 'content', got {mode!r}")


def array_fingerprint(image: np.ndarray) -> dict[str, Any]:
    """Fingerprint of an in-memory image: SHA-256 of its bytes, plus shape and dtype."""
    a = np.ascontiguousarray(image)
    return {"shape": list(a.shape), "dtype": str(a.dtype), "sha256": hashlib.sha256(a.tobytes()).hexdigest()}


def cache_key(parts: dict[str, Any]) -> str:
    """Hex SHA-256 (first 32 characters) of the canonical JSON of ``parts`` plus the OpenCV
    version and :data:`CACHE_FORMAT`."""
    doc = dict(parts, opencv=cv2.__version__, cache_format=CACHE_FORMAT)
    text = json.dumps(doc, sort_keys=True, default=_jsonable, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:32]


def _jsonable(x: Any) -> Any:
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, Path):
        return str(x)
    if isinstance(x, tuple | set):
        return list(x)
    raise TypeError(f"not JSON-able in a cache key: {type(x).__name__}")


class DiskCache:
    """``.npz`` entries under ``root/<dataset>/<kind>-<key>.npz``.

    Attributes:
        root: the cache folder.
        hits, misses, writes: counters (for tests and reports).
    """

    def __init__(self, root: str | Path | None = None) -> None:
        self.root = Path(root) if root is not None else default_cache_dir()
        self.hits = 0
        self.misses = 0
        self.writes = 0

    def path(self, dataset: str, kind: str, key: str) -> Path:
        """Where the entry ``(dataset, kind, key)`` lives."""
        slug = re.sub(r"[^A-Za-z0-9._-]+", "_", dataset) or "unnamed"
        return self.root / slug / f"{kind}-{key}.npz"

    def load(self, dataset: str, kind: str, key: str) -> dict[str, np.ndarray] | None:
        """The stored arrays, or ``None`` on a miss (absent or unreadable file)."""
        p = self.path(dataset, kind, key)
        if not p.is_file():
            self.misses += 1
            return None
        try:
            with np.load(p, allow_pickle=False) as z:
                out = {k: z[k] for k in z.files}
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
            self.misses += 1
            return None
        self.hits += 1
        return out

    def store(self, dataset: str, kind: str, key: str, arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> Path:
        """Write ``arrays`` (plus ``meta`` as JSON in ``__meta__``) atomically; returns the path."""
        p = self.path(dataset, kind, key)
        p.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{p.stem}-", suffix=".npz", dir=p.parent)
        try:
            payload: dict[str, Any] = dict(arrays)
            payload["__meta__"] = np.array(json.dumps(meta, sort_keys=True, default=_jsonable))
            with os.fdopen(fd, "wb") as fh:
                np.savez(fh, **payload)
            os.replace(tmp, p)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        self.writes += 1
        return p
