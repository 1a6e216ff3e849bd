"""plant: the simulated machine (geometry, kinematics, rigid body, hydraulics, sensors).

numba caches compiled kernels beside the sources; where those folders
cannot be written (an installed package, a read-only checkout) it would
refuse to compile, so the cache moves to the user's cache folder.
"""

from __future__ import annotations

import os
from pathlib import Path


def _writable(folder: Path) -> bool:
    cache = folder / "__pycache__"
    return os.access(folder, os.W_OK) and (not cache.exists() or os.access(cache, os.W_OK))


def _numba_cache_fallback() -> None:
    if "NUMBA_CACHE_DIR" in os.environ:
        return
    root = Path(__file__).resolve().parent.parent
    if all(_writable(root / pkg) for pkg in ("plant", "controller")):
        return
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    os.environ["NUMBA_CACHE_DIR"] = str(base / "hvsc" / "numba")


_numba_cache_fallback()
