"""Two defects of FMUs built with pythonfmu (0.6.4 to 0.7.0), made harmless in
the importing process, hvsc.

A pythonfmu FMU runs its Python model inside the importer's interpreter, and its
native library has two bugs that corrupt the importer's heap (it aborts, usually
at exit, with "corrupted double-linked list"):

1. Every fmi2Instantiate releases one reference to the model module's namespace
   (a borrowed reference from ``PyModule_GetDict`` is decref'd), so after a few
   instances the dict is freed while the module's functions still use it.
2. Its library destructor resets a static ``std::shared_ptr`` that the exit
   handlers have already destroyed (a write to freed memory at ``_dl_fini``).

:func:`after_instantiate` undoes both for one instance: it gives the namespace
back the references the garbage collector shows missing, and orders the
library's own release of its state (``finalizePythonInterpreter``) into an exit
handler that runs before the library's static destructors. An FMU of a fixed
pythonfmu has nothing missing and is left alone; an FMU not built with pythonfmu
(no ``resources/slavemodule.txt``) is never touched. hvsc's own plant FMU carries
both fixes itself (hvsc/fmu), since other tools import it.
"""

from __future__ import annotations

import ctypes
import gc
import sys
from pathlib import Path
from types import ModuleType

_KEPT_LIBRARIES: dict[str, ctypes.CDLL] = {}
"""Each pythonfmu library whose state release is ordered, held open so that the
exit handler's function stays mapped after fmpy unloads its own handle."""


def model_module(unzip_dir: str | Path) -> str | None:
    """The name of the Python module a pythonfmu FMU runs (resources/slavemodule.txt),
    or None for an FMU built otherwise."""
    try:
        name = (Path(unzip_dir) / "resources" / "slavemodule.txt").read_text().strip()
    except (OSError, UnicodeDecodeError):
        return None
    return name or None


def _references_unseen(module: ModuleType) -> int:
    """The module namespace's reference count less the references the garbage
    collector finds (plus the ones this frame holds, a constant)."""
    namespace = vars(module)
    gc.collect()
    found = sum(
        sum(1 for x in gc.get_referents(r) if x is namespace) for r in gc.get_referrers(namespace)
    )
    return sys.getrefcount(namespace) - found


def missing_references(module: ModuleType) -> int:
    """References released too many from ``module``'s namespace: how many fewer it
    counts than a fresh module's namespace held the same way, less those the
    collector finds (every container pointing at a dict holds a counted
    reference, so a right count is never below what the collector finds; the
    frame's own references cancel out, whatever the Python version)."""
    return _references_unseen(ModuleType("hvsc_reference_count_control")) - _references_unseen(
        module
    )


def restore_namespace_references(module_name: str) -> int:
    """Give the module's namespace the references pythonfmu released too many;
    returns how many. Taken in C (``Py_IncRef``): a Python container holding the
    dict would be emptied at module teardown and give them back too early."""
    module = sys.modules.get(module_name)
    if module is None:
        return 0
    missing = missing_references(module)
    incref = ctypes.PYFUNCTYPE(None, ctypes.py_object)(("Py_IncRef", ctypes.pythonapi))
    for _ in range(missing):
        incref(vars(module))
    return max(missing, 0)


def order_state_release(library_path: str) -> bool:
    """Have the library release its Python state from an exit handler registered
    now, after its static constructors, so that it runs before its static
    destructors (glibc runs both from one list, last registered first). Returns
    whether it was ordered (a library without ``finalizePythonInterpreter`` or a
    platform other than Linux: nothing to do)."""
    if not sys.platform.startswith("linux") or library_path in _KEPT_LIBRARIES:
        return False
    try:
        library = ctypes.CDLL(library_path)
        release = ctypes.cast(library.finalizePythonInterpreter, ctypes.c_void_p)
        cxa_atexit = ctypes.CDLL(None).__cxa_atexit
    except (OSError, AttributeError):
        return False
    cxa_atexit.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p]
    cxa_atexit.restype = ctypes.c_int
    if cxa_atexit(release, None, None) != 0:
        return False
    _KEPT_LIBRARIES[library_path] = library
    return True


def after_instantiate(unzip_dir: str | Path, library_path: str) -> None:
    """Both fixes for an instance just made from the FMU unpacked at ``unzip_dir``
    (whose binary fmpy loaded from ``library_path``); nothing for other FMUs."""
    module_name = model_module(unzip_dir)
    if module_name is None:
        return
    restore_namespace_references(module_name)
    order_state_release(library_path)
