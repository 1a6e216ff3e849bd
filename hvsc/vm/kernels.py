"""The numba kernels of the SocketCAN tests, compiled on the host for the VM.

Under TCG emulation numba's LLVM takes about ten minutes to compile the
kernels the SocketCAN tests call; on the host it takes tens of seconds. A
kernel compiled for the host's CPU may use instructions the VM's CPU lacks
(it offers no AVX, see hvsc.vm.run), and numba's cache keys each entry by
(LLVM triple, CPU name, CPU features): so both sides compile for numba's
portable target, ``NUMBA_CPU_NAME=generic`` (baseline x86-64, no features),
and the VM finds the host's entries under the same key.

The cache folder is the VM's: ``.cache/vcan/numba-vm/<fingerprint>``, one
per fingerprint of the compiled packages' sources (plant.source_fingerprint),
so an edit never reuses stale kernels; numba's own per-file stamps (mtime,
size) hold inside it, and the VM sees the host's files through 9p with the
same stamps. A kernel the workloads below miss is compiled in the VM and
kept in the same folder (slow once, never wrong).
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from hvsc.vm.image import CACHE, PROJECT, VmError
from plant import source_fingerprint

# numba's portable code: the same key on the host and in the VM (see above).
VM_NUMBA_ENV = {"NUMBA_CPU_NAME": "generic"}
KEEP_FOLDERS = 4
MPL_FOLDER = "matplotlib"
"""The VM's matplotlib cache, beside the fingerprint folders (never pruned)."""


def vm_cache_root() -> Path:
    """The folder shared into the VM; one subfolder per source fingerprint."""
    return CACHE / "numba-vm"


def vm_cache_folder(project: Path = PROJECT) -> Path:
    return vm_cache_root() / source_fingerprint(project)


def _workload_digest(project: Path) -> str:
    """What decides which kernels the tests call with which types: the HIL
    package and these workloads (the kernels themselves are in the folder name)."""
    h = hashlib.sha256()
    for path in [*sorted((project / "hil").glob("*.py")), Path(__file__)]:
        h.update(path.name.encode())
        h.update(path.read_bytes())
    return h.hexdigest()[:16]


def _prune(root: Path, keep: Path) -> None:
    """Drop all but the newest KEEP_FOLDERS fingerprint folders."""
    folders = sorted(
        (p for p in root.iterdir() if p.is_dir() and p != keep and p.name != MPL_FOLDER),
        key=lambda p: p.stat().st_mtime,
    )
    for old in folders[: max(0, len(folders) - (KEEP_FOLDERS - 1))]:
        shutil.rmtree(old, ignore_errors=True)


def compile_for_vm(project: Path = PROJECT) -> Path:
    """Fill the VM's cache folder for the current sources on the host (once
    per fingerprint and workload digest); returns the folder."""
    folder = vm_cache_folder(project)
    stamp = folder / f".host-compiled-{_workload_digest(project)}"
    if stamp.exists():
        return folder
    folder.mkdir(parents=True, exist_ok=True)
    (vm_cache_root() / MPL_FOLDER).mkdir(exist_ok=True)
    _prune(vm_cache_root(), folder)
    env = {**os.environ, **VM_NUMBA_ENV, "NUMBA_CACHE_DIR": str(folder)}
    print("compiling the numba kernels for the VM's CPU on the host", flush=True)
    r = subprocess.run(
        [sys.executable, "-m", "hvsc.vm.kernels"],
        env=env, cwd=project, capture_output=True, text=True,
    )  # fmt: skip
    if r.returncode != 0:
        tail = (r.stderr.strip().splitlines() or ["no output"])[-1]
        raise VmError(f"compiling the kernels for the VM failed: {tail}")
    stamp.touch()
    return folder


def index_stamps(folder: Path) -> dict[str, int]:
    """numba's index files in ``folder`` and their modification times (ns):
    an index that changes during a VM run names a kernel compiled in the VM."""
    return {str(p.relative_to(folder)): p.stat().st_mtime_ns for p in folder.rglob("*.nbi")}


def _workloads() -> None:
    """What the SocketCAN tests run, over python-can's virtual bus: lockstep
    (the drive emulators, the master, the plant's kernels), `hvsc hil` with
    its logs (the log encoder), and the kernels a real-time run loads."""
    from engine.closed_loop import load_kernels
    from engine.hil_params import HilParams
    from engine.scenario import DisturbanceConfig, load_scenario
    from hil.run import run_lockstep
    from hvsc.cli import main

    sc = load_scenario(None)[0]
    short = dataclasses.replace(sc, period_s=0.002, duration_s=0.3, disturbance=DisturbanceConfig())
    run_lockstep(short, HilParams(), "virtual:warm", show_progress=False)
    load_kernels(dataclasses.replace(short, period_s=0.02))
    with tempfile.TemporaryDirectory() as tmp:
        args = ["hil", "--bus", "virtual:warm", "--duration", "0.3", "--no-progress"]
        if main([*args, "--out", str(Path(tmp) / "run")]) != 0:
            raise SystemExit("hvsc hil over the virtual bus failed")


if __name__ == "__main__":
    if os.environ.get("NUMBA_CPU_NAME") != VM_NUMBA_ENV["NUMBA_CPU_NAME"]:
        raise SystemExit("hvsc.vm.kernels: run through compile_for_vm (NUMBA_CPU_NAME unset)")
    _workloads()
