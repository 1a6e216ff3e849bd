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

import gzip
import hashlib
import os
import re
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

PROJECT = Path(__file__).resolve().parents[1]
CACHE = Path(os.environ.get("HVSC_VCAN_CACHE", PROJECT / ".cache" / "vcan"))
WANTED_MODULES = (
    "virtio_ring",
    "virtio",
    "virtio_pci_legacy_dev",
    "virtio_pci_modern_dev",
    "virtio_pci",
    "netfs",
    "fscache",
    "9pnet",
    "9pnet_virtio",
    "9p",
    "overlay",
    "can",
    "can-raw",
    "can-dev",
    "vcan",
)
BEGIN, END = "@@HVSC-BEGIN@@", "@@HVSC-END rc="
APT_PACKAGES = ("qemu-system-x86", "busybox-static", "can-utils")


class VmError(RuntimeError):
    """The VM could not be prepared or did not report the command's status."""


def _run(cmd: list[str], **kw: object) -> subprocess.CompletedProcess[str]:
    return subprocess.run(cmd, capture_output=True, text=True, **kw)  # type: ignore[call-overload]


def ensure_tools() -> None:
    missing = [t for t in ("qemu-system-x86_64", "candump") if shutil.which(t) is None]
    if not Path("/bin/busybox").exists() and not Path("/usr/bin/busybox").exists():
        missing.append("busybox")
    if not missing:
        return
    if os.geteuid() != 0:
        raise VmError(f"missing {missing}; install {' '.join(APT_PACKAGES)} (as root)")
    env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
    for cmd in (["apt-get", "update", "-qq"], ["apt-get", "install", "-y", "-qq", *APT_PACKAGES]):
        r = _run(cmd, env=env)
        if r.returncode != 0:
            raise VmError(f"{' '.join(cmd)} failed:\n{r.stderr[-2000:]}")


def _busybox() -> Path:
    for p in (Path("/bin/busybox"), Path("/usr/bin/busybox")):
        if p.exists():
            return p
    raise VmError("busybox not found")


def ensure_kernel() -> tuple[Path, Path]:
    """(vmlinuz, modules dir) of Debian's linux-image-amd64, unpacked in the cache."""
    kdir = CACHE / "kernel"
    found = sorted((kdir / "boot").glob("vmlinuz-*")) if kdir.exists() else []
    if not found:
        kdir.mkdir(parents=True, exist_ok=True)
        r = _run(["apt-cache", "depends", "linux-image-amd64"])
        if r.returncode != 0 or "Depends" not in r.stdout:
            _run(["apt-get", "update", "-qq"])
            r = _run(["apt-cache", "depends", "linux-image-amd64"])
        m = re.search(r"Depends:\s*(linux-image-[0-9][^\s]*)", r.stdout)
        if not m:
            raise VmError(f"cannot find the kernel package behind linux-image-amd64:\n{r.stdout}")
        with tempfile.TemporaryDirectory() as tmp:
            d = _run(["apt-get", "download", m.group(1)], cwd=tmp)
            debs = list(Path(tmp).glob("*.deb"))
            if d.returncode != 0 or not debs:
                raise VmError(f"apt-get download {m.group(1)} failed:\n{d.stderr[-2000:]}")
            x = _run(["dpkg-deb", "-x", str(debs[0]), str(kdir)])
            if x.returncode != 0:
                raise VmError(f"dpkg-deb -x failed: {x.stderr}")
        found = sorted((kdir / "boot").glob("vmlinuz-*"))
        if not found:
            raise VmError("the kernel package holds no vmlinuz")
    vmlinuz = found[-1]
    kver = vmlinuz.name.removeprefix("vmlinuz-")
    return vmlinuz, kdir / "lib" / "modules" / kver


def _elf_modinfo(path: Path) -> dict[str, str]:
    """Key/value strings of a kernel module's .modinfo section (ELF64, LE)."""
    import lzma
    import struct

    raw = path.read_bytes()
    if path.name.endswith(".xz"):
        raw = lzma.decompress(raw)
    shoff = struct.unpack_from("<Q", raw, 0x28)[0]
    shentsize, shnum, shstrndx = struct.unpack_from("<HHH", raw, 0x3A)

    def section(i: int) -> tuple[int, int, int]:
        name, _type, _flags, _addr, off, size = struct.unpack_from(
            "<IIQQQQ", raw, shoff + i * shentsize
        )
        return name, off, size

    _, stroff, _ = section(shstrndx)
    info: dict[str, str] = {}
    for i in range(shnum):
        name, off, size = section(i)
        end = raw.index(b"\0", stroff + name)
        if raw[stroff + name : end] == b".modinfo":
            for item in raw[off : off + size].split(b"\0"):
                if b"=" in item:
                    k, v = item.split(b"=", 1)
                    info.setdefault(k.decode(), v.decode(errors="replace"))
    return info


def _norm(name: str) -> str:
    return re.sub(r"\.ko(\.[a-z]+)?$", "", Path(name).name).replace("-", "_")


def module_order(moddir: Path, wanted: tuple[str, ...] = WANTED_MODULES) -> list[Path]:
    """Module files for ``wanted`` and their dependencies, dependencies first.

    The unpacked package has no modules.dep (depmod runs at install), so the
    dependencies come from each module's own .modinfo ``depends=``.
    """
    paths = {
        _norm(line): moddir / line.strip()
        for line in (moddir / "modules.order").read_text().splitlines()
        if line.strip()
    }
    order: list[str] = []

    def visit(m: str) -> None:
        if m in order or m not in paths:  # absent: built into the kernel
            return
        for d in filter(None, _elf_modinfo(paths[m]).get("depends", "").split(",")):
            visit(_norm(d))
        order.append(m)

    for w in wanted:
        visit(_norm(w))
    found = [paths[m] for m in order]
    return [p if p.exists() else p.with_name(p.name + ".xz") for p in found]


INIT = r"""#!/bin/busybox sh
/bin/busybox mkdir -p /proc /sys /dev /host /rw /newroot /bin
/bin/busybox --install -s /bin
mount -t proc proc /proc
mount -t sysfs sys /sys
mount -t devtmpfs dev /dev 2>/dev/null
for m in $(cat /modules.order); do insmod /lib/modules/$m 2>/dev/null; done
mount -t 9p -o trans=virtio,version=9p2000.L,ro hostroot /host || echo "@@HVSC-ERROR 9p mount@@"
mount -t tmpfs -o size=75% tmpfs /rw
mkdir -p /rw/upper /rw/work
if ! mount -t overlay overlay -o lowerdir=/host,upperdir=/rw/upper,workdir=/rw/work /newroot; then
  echo "@@HVSC-ERROR overlay@@"; mount --bind /host /newroot
fi
for d in proc sys dev; do mount --bind /$d /newroot/$d 2>/dev/null || mount --move /$d /newroot/$d; done
mkdir -p /newroot/var/cache/hvsc-numba
mount -t 9p -o trans=virtio,version=9p2000.L numbacache /newroot/var/cache/hvsc-numba || echo "@@HVSC-ERROR numba cache@@"
ip link add dev vcan0 type vcan && ip link set up vcan0 || echo "@@HVSC-ERROR vcan@@"
JOB=$(sed -n 's/.*hvsc_job=\([^ ]*\).*/\1/p' /proc/cmdline)
echo "@@HVSC-BEGIN@@"
chroot /newroot /bin/sh "$JOB" </dev/null 2>&1
echo "@@HVSC-END rc=$?@@"
sync
poweroff -f
"""


def _cpio_newc(root: Path) -> bytes:
    """A newc cpio archive of ``root`` (files, dirs, symlinks)."""
    out = bytearray()
    ino = 1

    def entry(name: str, mode: int, data: bytes) -> None:
        nonlocal ino
        nb = name.encode() + b"\0"
        hdr = "070701" + "".join(
            f"{v:08X}" for v in (ino, mode, 0, 0, 1, 0, len(data), 0, 0, 0, 0, len(nb), 0)
        )
        out.extend(hdr.encode() + nb)
        out.extend(b"\0" * ((4 - len(out) % 4) % 4))
        out.extend(data)
        out.extend(b"\0" * ((4 - len(out) % 4) % 4))
        ino += 1

    for path in sorted(root.rglob("*")):
        rel = str(path.relative_to(root))
        if path.is_symlink():
            entry(rel, 0o120777, os.readlink(path).encode())
        elif path.is_dir():
            entry(rel, 0o040755, b"")
        else:
            entry(rel, 0o100755 if os.access(path, os.X_OK) else 0o100644, path.read_bytes())
    entry("TRAILER!!!", 0, b"")
    return bytes(out)


def build_initramfs(moddir: Path) -> Path:
    mods = module_order(moddir)
    key = hashlib.sha256((INIT + "".join(str(m) for m in mods)).encode()).hexdigest()[:16]
    target = CACHE / f"initramfs-{key}.gz"
    if target.exists():
        return target
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        (root / "bin").mkdir()
        shutil.copy2(_busybox(), root / "bin" / "busybox")
        (root / "init").write_text(INIT)
        (root / "init").chmod(0o755)
        names = []
        for m in mods:
            dest = root / "lib" / "modules" / m.name.split(".ko")[0]
            dest = dest.with_name(dest.name + ".ko")
            dest.parent.mkdir(parents=True, exist_ok=True)
            raw = m.read_bytes()
            if m.name.endswith(".xz"):
                import lzma

                raw = lzma.decompress(raw)
            elif m.name.endswith(".zst"):
                raise VmError(f"zstd-compressed module {m.name} is not supported")
            dest.write_bytes(raw)
            names.append(dest.name)
        (root / "modules.order").write_text("\n".join(names) + "\n")
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_bytes(gzip.compress(_cpio_newc(root), 6))
    return target


def _job_script(cmd: list[str], workdir: Path) -> Path:
    jobs = CACHE / "jobs"
    jobs.mkdir(parents=True, exist_ok=True)
    job = jobs / f"job-{os.getpid()}-{time.monotonic_ns()}.sh"
    keep = ("PATH", "VIRTUAL_ENV", "CI", "LANG", "PYTHONPATH", "HVSC_VCAN_CACHE")
    env = "".join(f"export {k}={shlex.quote(os.environ[k])}\n" for k in keep if k in os.environ)
    job.write_text(
        "#!/bin/sh\n"
        + env
        + "export HOME=/tmp HVSC_IN_VM=1 NUMBA_CACHE_DIR=/var/cache/hvsc-numba\n"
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
    # a writable share so that only the first VM run compiles them.
    numba_cache = CACHE / "numba-vm"
    numba_cache.mkdir(parents=True, exist_ok=True)
    qemu = [
        "qemu-system-x86_64",
        "-accel",
        "tcg",
        "-cpu",
        "max",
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
        deadline = time.monotonic() + timeout_s
        for line in proc.stdout:
            if time.monotonic() > deadline:
                proc.kill()
                raise VmError(f"the VM did not finish within {timeout_s:g} s")
            text = line.rstrip("\r\n")
            if "@@HVSC-ERROR" in text:
                errors.append(text)
            if BEGIN in text:
                inside = True
                continue
            if END in text:
                rc = int(text.split(END, 1)[1].split("@@")[0])
                inside = False
                continue
            if inside:
                print(text, flush=True)
        proc.wait(timeout=60)
    finally:
        job.unlink(missing_ok=True)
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
        "tests/hil/test_socketcan.py",
        *(extra or []),
    ]
    if Path("/sys/class/net/vcan0").exists():
        return subprocess.call(args)
    print("no vcan0 on this kernel: running the socketcan tests inside the VM", flush=True)
    return run_in_vm(args)


if __name__ == "__main__":
    if sys.argv[1:2] == ["socketcan-tests"]:
        sys.exit(socketcan_tests(sys.argv[2:]))
    raise SystemExit("usage: python -m hil.vm socketcan-tests [PYTEST ARGS]")
