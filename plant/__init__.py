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
KEEP_CACHES = 16
"""At most this many fingerprint folders stay, beyond those in recent use."""
IN_USE_S = 24 * 3600.0
"""A folder imported within this time may belong to another checkout or a
running process (each import touches its folder) and is never pruned: with
several checkouts on one machine, pruning by count alone deleted kernels
other running processes were writing (numba's FileNotFoundError)."""
STALE_S = 7 * 24 * 3600.0
"""A folder not imported for this long is dropped whatever the count."""


def source_fingerprint(root: Path) -> str:
    """A digest of the Python sources of the packages with numba kernels."""
    h = hashlib.sha256()
    for pkg in COMPILED_PACKAGES:
        for path in sorted((root / pkg).glob("*.py")):
            h.update(path.name.encode())
            h.update(path.read_bytes())
    return h.hexdigest()[:16]


def folders_to_prune(ages_s: dict[str, float]) -> list[str]:
    """Which fingerprint folders to drop, given each one's age since last use (s).

    Stale ones always; of the rest, the oldest beyond KEEP_CACHES, except
    those used within IN_USE_S.
    """
    by_age = sorted(ages_s, key=lambda name: ages_s[name])
    drop = [name for name in by_age if ages_s[name] > STALE_S]
    fresh = [name for name in by_age if ages_s[name] <= STALE_S]
    drop += [name for name in fresh[KEEP_CACHES:] if ages_s[name] > IN_USE_S]
    return drop


def _prune(base: Path, keep: Path) -> None:
    """Drop fingerprint folders that no checkout has used lately."""
    import time

    try:
        now = time.time()
        ages = {p.name: now - p.stat().st_mtime for p in base.iterdir() if p.is_dir() and p != keep}
        for name in folders_to_prune(ages):
            shutil.rmtree(base / name, ignore_errors=True)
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
