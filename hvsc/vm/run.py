"""`hvsc vcan`: run a command inside a small QEMU VM where ``vcan0`` is up.

The host kernel here has no CAN support. The VM boots Debian's kernel
(unpacked from its .deb into a cache folder, not installed) with a tiny
busybox initramfs that loads the CAN, vcan, virtio, 9p and overlay modules
(in modules.dep order), mounts the host's root read-only over 9p under a
tmpfs overlay (so everything is readable and scratch writes stay in RAM),
chroots into it (the whole tree, /tmp included, is the host's as seen
through the overlay), brings up vcan0, runs the job script in the caller's
working directory and powers off. The command's output is streamed back
between markers on the serial console, and its exit status returned.

QEMU runs under TCG (KVM hangs on this class of machine). First use
installs qemu-system-x86, busybox-static and can-utils with apt-get (root).
"""

from __future__ import annotations

import os
import resource
import shlex
import subprocess
import sys
import threading
import time
from pathlib import Path

from hvsc.vm.image import (
    BEGIN,
    CACHE,
    END,
    PROJECT,
    VmError,
    build_initramfs,
    ensure_kernel,
    ensure_tools,
)  # fmt: skip
from hvsc.vm.kernels import (
    MPL_FOLDER,
    VM_NUMBA_ENV,
    compile_for_vm,
    index_stamps,
    vm_cache_folder,
)
from plant import source_fingerprint

__all__ = ["VmError", "run_in_vm", "socketcan_tests"]


def _children_cpu_s() -> float:
    """CPU time (user + system, s) of this process's waited-for children."""
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _job_script(cmd: list[str], workdir: Path) -> Path:
    jobs = CACHE / "jobs"
    jobs.mkdir(parents=True, exist_ok=True)
    job = jobs / f"job-{os.getpid()}-{time.monotonic_ns()}.sh"
    # HVSC_VM_OPEN: the known-open VM tests run only when it is set (tests/hil).
    keep = ("PATH", "VIRTUAL_ENV", "CI", "LANG", "PYTHONPATH", "HVSC_VCAN_CACHE", "HVSC_VM_OPEN")
    env = "".join(f"export {k}={shlex.quote(os.environ[k])}\n" for k in keep if k in os.environ)
    job.write_text(
        "#!/bin/sh\n"
        + env
        # The VM's compiled kernels persist in a share: one folder per source
        # fingerprint, so an edit never runs stale code there (see plant/__init__),
        # compiled for numba's portable target (hvsc.vm.kernels).
        + "export HOME=/tmp HVSC_IN_VM=1 "
        + "".join(f"{k}={shlex.quote(v)} " for k, v in VM_NUMBA_ENV.items())
        + f"NUMBA_CACHE_DIR=/var/cache/hvsc-numba/{source_fingerprint(PROJECT)} "
        # HOME is a fresh tmpfs each boot: matplotlib's font cache, built in
        # minutes under emulation, is kept in the share too.
        + f"MPLCONFIGDIR=/var/cache/hvsc-numba/{MPL_FOLDER}\n"
        f"cd {shlex.quote(str(workdir))} || exit 97\n" + shlex.join(cmd) + "\n"
    )
    return job


def run_in_vm(cmd: list[str], memory: str = "1024M", timeout_s: float = 1800.0) -> int:
    """Run ``cmd`` in the VM from the current directory; returns its exit status."""
    ensure_tools()
    vmlinuz, moddir = ensure_kernel()
    initrd = build_initramfs(moddir)
    job = _job_script(cmd, Path.cwd())
    # Compiled kernels for the VM's CPU differ from the host's: keep them in
    # a writable share (hvsc.vm.kernels fills it on the host).
    numba_cache = vm_cache_folder().parent
    numba_cache.mkdir(parents=True, exist_ok=True)
    qemu = [
        "qemu-system-x86_64",
        "-accel",
        "tcg",
        "-cpu",
        # No AVX: QEMU 7.2's emulation of it gives wrong results (seen: numpy's
        # argsort of nine reversed int64s out of order, then a segfault in
        # np.unique), and numpy and numba's LLVM use it wherever it is offered.
        "max,-avx,-avx2,-fma,-f16c,-avx-vnni",
        "-m",
        memory,
        "-smp",
        "1",
        "-nographic",
        "-no-reboot",
        "-nic",
        "none",
        "-kernel",
        str(vmlinuz),
        "-initrd",
        str(initrd),
        "-append",
        f"console=ttyS0 quiet loglevel=1 panic=-1 hvsc_job={job}",
        "-virtfs",
        "local,path=/,mount_tag=hostroot,security_model=none,readonly=on,multidevs=remap",
        "-virtfs",
        f"local,path={numba_cache},mount_tag=numbacache,security_model=none,multidevs=remap",
    ]
    rc: int | None = None
    inside = False
    expired = threading.Event()
    t0, cpu0 = time.monotonic(), _children_cpu_s()
    t_begin = t_end = None  # host time the job started and ended in the VM
    errors = []
    try:
        proc = subprocess.Popen(
            qemu,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            text=True,
            errors="replace",
        )
        assert proc.stdout is not None

        # A silent VM (a hung boot, a test waiting forever) must not hang the
        # caller: a timer kills QEMU at the deadline, which ends the read.
        def expire() -> None:
            expired.set()
            proc.kill()

        timer = threading.Timer(timeout_s, expire)
        timer.start()
        try:
            for line in proc.stdout:
                text = line.rstrip("\r\n")
                if "@@HVSC-ERROR" in text:
                    errors.append(text)
                if BEGIN in text:
                    inside, t_begin = True, time.monotonic()
                    continue
                if END in text:
                    t_end = time.monotonic()
                    rc = int(text.split(END, 1)[1].split("@@")[0])
                    inside = False
                    continue
                if inside:
                    print(text, flush=True)
        finally:
            timer.cancel()
        if expired.is_set():
            raise VmError(f"the VM did not finish within {timeout_s:g} s")
        proc.wait(timeout=60)
    finally:
        job.unlink(missing_ok=True)
    # QEMU's CPU time beside the wall time (on a loaded machine the two
    # part), and where the wall time went: boot, the job, power-off.
    t_exit = time.monotonic()
    split = ""
    if t_begin is not None and t_end is not None:
        split = (f": boot {t_begin - t0:.0f} s, job {t_end - t_begin:.0f} s, "
                 f"power-off {t_exit - t_end:.0f} s")  # fmt: skip
    print(f"hvsc vcan: the VM ran {t_exit - t0:.0f} s "
          f"({_children_cpu_s() - cpu0:.0f} s of CPU){split}", file=sys.stderr)  # fmt: skip
    if rc is None:
        raise VmError(
            "the VM stopped without reporting the command's status"
            + (f" ({'; '.join(errors)})" if errors else "")
        )
    for e in errors:
        print(f"hvsc vcan: warning: {e}", file=sys.stderr)
    return rc


def socketcan_tests(extra: list[str] | None = None) -> int:
    """Run the tests marked socketcan: natively where vcan0 exists, else in the VM."""
    args = [
        sys.executable,
        "-m",
        "pytest",
        "-m",
        "socketcan",
        "-p",
        "no:cacheprovider",
        # Plugins these tests do not use: hypothesis's alone is about a third
        # of pytest's start-up (1.9 of 5.2 s of CPU on the host, collecting
        # these files), many times that under the VM's emulation.
        "-p",
        "no:hypothesispytest",
        "-p",
        "no:xdist",
        "tests/hil/test_socketcan.py",
        "tests/hil/test_socketcan_fd.py",
        *(extra or []),
    ]
    if Path("/sys/class/net/vcan0").exists():
        return subprocess.call(args)
    print("no vcan0 on this kernel: running the socketcan tests inside the VM", flush=True)
    ensure_tools()
    folder = compile_for_vm()
    before = index_stamps(folder)
    rc = run_in_vm(args)
    changed = sorted(k for k, t in index_stamps(folder).items() if before.get(k) != t)
    if changed:  # the host's workloads missed them: a slow VM run, still correct
        print(f"hvsc vcan: note: {len(changed)} kernel file(s) compiled inside the VM: "
              + ", ".join(Path(c).name for c in changed[:8]), file=sys.stderr)  # fmt: skip
    return rc
