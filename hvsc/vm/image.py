"""The VM's boot image for `hvsc vcan` (see hvsc.vm.run): the tools it needs,
Debian's kernel unpacked from its .deb into a cache folder (not installed),
and a tiny busybox initramfs that loads the CAN, vcan, virtio, 9p and
overlay modules in dependency order and hands over to the job (INIT).

busybox does the system work: its depmod writes the unpacked kernel's
modules.dep, its cpio writes the initramfs archive.
"""

from __future__ import annotations

import gzip
import hashlib
import os
import re
import shutil
import subprocess
import tempfile
from pathlib import Path

PROJECT = Path(__file__).resolve().parents[2]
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
    try:
        return subprocess.run(cmd, capture_output=True, text=True, **kw)  # type: ignore[call-overload]
    except OSError as exc:  # the tool itself is missing or cannot run
        raise VmError(f"cannot run {cmd[0]}: {exc.strerror or exc}") from None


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


def _norm(name: str) -> str:
    return re.sub(r"\.ko(\.[a-z]+)?$", "", Path(name).name).replace("-", "_")


def load_order(modules_dep: str, wanted: tuple[str, ...] = WANTED_MODULES) -> list[str]:
    """Paths (as modules.dep names them) of ``wanted`` and their dependencies,
    each after the ones it needs; a wanted module missing from modules.dep is
    built into the kernel and skipped."""
    deps: dict[str, tuple[str, list[str]]] = {}
    for line in modules_dep.splitlines():
        path, sep, rest = line.partition(":")
        if sep:
            deps[_norm(path)] = (path.strip(), [_norm(d) for d in rest.split()])
    order: list[str] = []

    def visit(m: str) -> None:
        if m in order or m not in deps:
            return
        for d in deps[m][1]:
            visit(d)
        order.append(m)

    for w in wanted:
        visit(_norm(w))
    return [deps[m][0] for m in order]


def module_order(moddir: Path, wanted: tuple[str, ...] = WANTED_MODULES) -> list[Path]:
    """Module files for ``wanted`` and their dependencies, dependencies first.

    The unpacked package has no modules.dep (depmod runs at install): busybox's
    depmod writes it into the unpacked tree once.
    """
    dep = moddir / "modules.dep"
    if not dep.exists():
        base, kver = moddir.parents[2], moddir.name  # <base>/lib/modules/<kver>
        r = _run([str(_busybox()), "depmod", "-b", str(base), kver])
        if r.returncode != 0 or not dep.exists():
            raise VmError(f"depmod -b {base} {kver} failed: {r.stderr.strip()}")
    return [moddir / rel for rel in load_order(dep.read_text(), wanted)]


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
# POSIX shared memory (a live view's run shares the drive process's history through it)
mkdir -p /newroot/dev/shm
mount -t tmpfs -o mode=1777,size=64m shm /newroot/dev/shm || echo "@@HVSC-ERROR shm@@"
mkdir -p /newroot/var/cache/hvsc-numba
mount -t 9p -o trans=virtio,version=9p2000.L numbacache /newroot/var/cache/hvsc-numba || echo "@@HVSC-ERROR numba cache@@"
# mtu 72: CAN FD frames too (docs/can_fd.md); classic frames pass as before.
# loopback: the live view's WebSocket (a VM test connects a client to it)
ip link set lo up || echo "@@HVSC-ERROR lo@@"
ip link add dev vcan0 type vcan && ip link set vcan0 mtu 72 && ip link set up vcan0 || echo "@@HVSC-ERROR vcan@@"
JOB=$(sed -n 's/.*hvsc_job=\([^ ]*\).*/\1/p' /proc/cmdline)
echo "@@HVSC-BEGIN@@"
chroot /newroot /bin/sh "$JOB" </dev/null 2>&1
echo "@@HVSC-END rc=$?@@"
sync
poweroff -f
"""


def _cpio_newc(root: Path) -> bytes:
    """A newc cpio archive of ``root`` (files, dirs, symlinks; owned by root),
    written by busybox's cpio."""
    names = "".join(f"{p.relative_to(root)}\n" for p in sorted(root.rglob("*")))
    r = subprocess.run(
        [str(_busybox()), "cpio", "-o", "-H", "newc", "-R", "0:0"],
        input=names.encode(), cwd=root, capture_output=True,
    )  # fmt: skip
    if r.returncode != 0:
        raise VmError(f"busybox cpio failed: {r.stderr.decode(errors='replace').strip()}")
    return r.stdout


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
