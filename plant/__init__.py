"""plant: the simulated machine (geometry, kinematics, rigid body, hydraulics, sensors).

Where numba keeps compiled kernels. Its own cache notices an edit to a
kernel's file but not to the files that kernel calls into: the compiled
closed loop (engine/compiled_loop.py) inlines the plant's and the
controllers' kernels, so after an edit to controller/vsc.py it would go on
running the old controller, silently. Unless NUMBA_CACHE_DIR is set, the
cache therefore lives in the user's cache folder under a fingerprint of
every source file of the compiled packages: any edit starts a fresh folder
(one compile, tens of seconds), and an installed, read-only package works
too.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import sys
from pathlib import Path

COMPILED_PACKAGES = ("plant", "controller", "engine")
KEEP_CACHES = 4


def source_fingerprint(root: Path) -> str:
    """A digest of the Python sources of the packages with numba kernels."""
    h = hashlib.sha256()
    for pkg in COMPILED_PACKAGES:
        for path in sorted((root / pkg).glob("*.py")):
            h.update(path.name.encode())
            h.update(path.read_bytes())
    return h.hexdigest()[:16]


def _prune(base: Path, keep: Path) -> None:
    """Drop all but the newest KEEP_CACHES fingerprint folders."""
    try:
        folders = sorted(
            (p for p in base.iterdir() if p.is_dir() and p != keep),
            key=lambda p: p.stat().st_mtime,
        )
        for old in folders[: max(0, len(folders) - (KEEP_CACHES - 1))]:
            shutil.rmtree(old, ignore_errors=True)
    except OSError:
        pass


def _choose_numba_cache() -> None:
    if "NUMBA_CACHE_DIR" in os.environ:
        return
    root = Path(__file__).resolve().parent.parent
    home = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    base = home / "hvsc" / "numba"
    folder = base / source_fingerprint(root)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        os.utime(folder)
    except OSError:
        return  # numba falls back to its own choice (and says why if it cannot cache)
    _prune(base, folder)
    os.environ["NUMBA_CACHE_DIR"] = str(folder)
    numba = sys.modules.get("numba")
    if numba is not None:  # imported before us: its config has read the environment already
        numba.config.CACHE_DIR = str(folder)


_choose_numba_cache()
