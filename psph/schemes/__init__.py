"""The two discretisations of the Euler equations, one module each.

``kd``: classic kernel-derivative SPH; ``df``: the derivative-free scheme. Each module
holds the pair equations as the numba (CPU) loop; the CUDA version of the same loop
lives beside it (``*.cu``) with the same names and order of operations. ``common`` has
what both share: kernel evaluation, density, artificial viscosity and conductivity.

A scheme declares the halo fields its right-hand side reads (``HALO_FIELDS``), which the
domain exchanges after the density stage.

numba's on-disk cache (``cache=True``) keys a compiled function on its own source file
only (its mtime and size), but the pair functions of ``common`` are inlined into the
loops of ``kd``, ``df`` and ``psph/backends/cpu.py``: after an edit of ``common.py``
alone numba would load the old machine code of those loops. So before ``kd`` and ``df``
are imported, :func:`refresh_numba_cache` hashes the sources of ``psph/schemes/*.py`` and
``psph/backends/cpu.py`` and, in every cache directory numba may use for them where the
stored stamp differs, deletes their cache files (``*.nbi`` index, ``*.nbc`` data) and
writes the new stamp. A stale cache costs one compile; it never runs old code.
"""
from __future__ import annotations

import hashlib
import os
from pathlib import Path

_HERE = Path(__file__).resolve().parent
STAMP_NAME = "psph-numba-source-stamp"


def cached_sources() -> list[Path]:
    """The files whose numba functions inline each other (the stamp covers them all)."""
    return sorted(_HERE.glob("*.py")) + [_HERE.parent / "backends" / "cpu.py"]


def source_stamp(files=None) -> str:
    """sha256 over the names and contents of ``files`` (default: cached_sources())."""
    h = hashlib.sha256()
    for f in files or cached_sources():
        h.update(f.name.encode() + b"\0")
        try:
            h.update(f.read_bytes())
        except OSError:
            h.update(b"<missing>")
        h.update(b"\0")
    return h.hexdigest()


def cache_dirs(py_file: Path) -> list[Path]:
    """Every directory numba's locators may keep ``py_file``'s cache in, in numba's order
    of preference: NUMBA_CACHE_DIR (when set), the in-tree ``__pycache__``, the user-wide
    cache. Computed with numba's own locator classes, so the paths are numba's. A missing
    stamp counts as stale, so a directory numba creates later is checked correctly."""
    try:
        from numba.core import caching
    except ImportError:  # pragma: no cover - numba is a dependency
        return []

    def probe():  # the locators read only __code__.co_firstlineno of the function
        pass

    out = []
    for name in ("UserProvidedCacheLocator", "InTreeCacheLocator", "UserWideCacheLocator"):
        cls = getattr(caching, name, None) or getattr(caching, "_" + name, None)
        if cls is None:
            continue
        if name == "UserProvidedCacheLocator":
            from numba.core import config
            if not config.CACHE_DIR:
                continue
        try:
            out.append(Path(cls(probe, str(py_file)).get_cache_path()))
        except Exception:  # a locator that cannot place this file: numba skips it too
            continue
    return list(dict.fromkeys(out))


def refresh_numba_cache() -> list[Path]:
    """Delete the numba cache files of :func:`cached_sources` in every cache directory
    whose stamp differs from the sources' hash, and write the new stamp there. Returns
    the deleted files. Safe when several processes start at once (MPI ranks): a file
    deleted twice is skipped, the stamp is replaced atomically, and a cache written by a
    process that already compiled the current sources is at worst compiled again."""
    files = cached_sources()
    stamp = source_stamp(files)
    by_dir: dict[Path, list[Path]] = {}
    for f in files:
        for d in cache_dirs(f):
            by_dir.setdefault(d, []).append(f)
    deleted = []
    primary = {cache_dirs(f)[0] for f in files if cache_dirs(f)}
    for d, fs in by_dir.items():
        if not d.is_dir():
            if d not in primary:
                continue
            try:  # the directory numba will use first: stamp it now (numba creates it too)
                d.mkdir(parents=True, exist_ok=True)
            except OSError:
                continue
        stamp_file = d / STAMP_NAME
        try:
            if stamp_file.read_text().strip() == stamp:
                continue
        except OSError:
            pass
        for f in fs:
            for c in list(d.glob(f"{f.stem}.*.nbi")) + list(d.glob(f"{f.stem}.*.nbc")):
                try:
                    c.unlink()
                    deleted.append(c)
                except FileNotFoundError:
                    pass
                except OSError:
                    pass
        try:
            tmp = d / f"{STAMP_NAME}.{os.getpid()}.tmp"
            tmp.write_text(stamp + "\n")
            os.replace(tmp, stamp_file)
        except OSError:  # a read-only cache directory: numba will not write there either
            pass
    return deleted


refresh_numba_cache()

from . import df, kd  # noqa: E402  (after the cache check)

SCHEMES = {"KD": kd, "DF": df}
