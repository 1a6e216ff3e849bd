"""The VM's boot pieces that run on the host: module load order from
modules.dep, and the initramfs archive."""

from __future__ import annotations

import os
import shutil
import subprocess

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hvsc.vm.image import _cpio_newc, load_order


@st.composite
def module_graphs(draw):
    """A random acyclic modules.dep: module i may need only modules j < i;
    some modules are built in (no line), names mix '-' and '_' as the kernel's do."""
    n = draw(st.integers(1, 25))
    needs = {i: draw(st.sets(st.integers(0, i - 1), max_size=4)) if i else set() for i in range(n)}
    builtin = draw(st.sets(st.integers(0, n - 1), max_size=n // 3))
    name = {i: f"kernel/m/mod{'-' if i % 2 else '_'}{i}.ko" for i in range(n)}
    lines = [
        f"{name[i]}: {' '.join(name[j] for j in sorted(needs[i]) if j not in builtin)}"
        for i in draw(st.permutations(range(n)))
        if i not in builtin
    ]
    wanted = draw(st.lists(st.integers(0, n - 1), min_size=1, max_size=5, unique=True))
    return "\n".join(lines) + "\n", needs, builtin, name, wanted


@settings(max_examples=200, deadline=None)
@given(module_graphs())
def test_load_order_puts_every_module_after_what_it_needs(graph):
    text, needs, builtin, name, wanted = graph
    wanted_names = tuple(
        name[w].split("/")[-1].replace(".ko", "").replace("_", "-") for w in wanted
    )
    order = load_order(text, wanted_names)
    index = {path: k for k, path in enumerate(order)}
    assert len(index) == len(order)  # each once
    # Everything wanted, and everything it needs transitively, unless built in.
    closure, todo = set(), [w for w in wanted]
    while todo:
        m = todo.pop()
        if m in closure or m in builtin:
            continue
        closure.add(m)
        todo += needs[m]
    assert set(order) == {name[m] for m in closure}
    for m in closure:
        for d in needs[m] - builtin:
            assert index[name[d]] < index[name[m]]


@pytest.mark.skipif(shutil.which("busybox") is None, reason="busybox not installed")
def test_initramfs_archive_extracts_to_the_same_tree(tmp_path):
    root = tmp_path / "root"
    (root / "bin").mkdir(parents=True)
    (root / "bin" / "tool").write_bytes(b"#!/bin/sh\necho hi\n")
    (root / "bin" / "tool").chmod(0o755)
    (root / "lib" / "modules").mkdir(parents=True)
    (root / "lib" / "modules" / "x.ko").write_bytes(os.urandom(70001))
    (root / "empty").write_bytes(b"")
    (root / "init").symlink_to("bin/tool")
    out = tmp_path / "out"
    out.mkdir()
    subprocess.run(["busybox", "cpio", "-id"], input=_cpio_newc(root), cwd=out, check=True,
                   capture_output=True)  # fmt: skip

    def tree(d):
        return {
            str(p.relative_to(d)): (
                os.readlink(p)
                if p.is_symlink()
                else p.is_dir() or (p.read_bytes(), os.access(p, os.X_OK))
            )
            for p in d.rglob("*")
        }

    assert tree(out) == tree(root)


@pytest.mark.skipif(shutil.which("busybox") is None, reason="busybox not installed")
def test_module_order_runs_depmod_on_an_unpacked_kernel_tree(tmp_path):
    """An unpacked package has lib/modules/<version>/ without modules.dep:
    depmod writes it there (no modules in this tree, so nothing to load)."""
    from hvsc.vm.image import module_order

    moddir = tmp_path / "kernel" / "lib" / "modules" / "6.1.0-test-amd64"
    (moddir / "kernel").mkdir(parents=True)
    (moddir / "modules.order").write_text("")
    assert module_order(moddir) == []
    assert (moddir / "modules.dep").exists()


def test_a_vm_that_cannot_be_prepared_is_one_line_not_a_traceback(tmp_path):
    import subprocess
    import sys

    env = {**os.environ, "HVSC_VCAN_CACHE": str(tmp_path / "cache"), "PATH": str(tmp_path)}
    r = subprocess.run([sys.executable, "-m", "hvsc.vm", "socketcan-tests"], env=env,
                       capture_output=True, text=True, timeout=120)  # fmt: skip
    if "running the socketcan tests inside the VM" not in r.stdout:
        pytest.skip("vcan0 exists here: the tests run natively")
    assert r.returncode != 0
    assert "Traceback" not in r.stderr
    assert r.stderr.strip().startswith("hvsc vcan:") and len(r.stderr.strip().splitlines()) == 1


KERNEL = """
from numba import njit

@njit(cache=True)
def f(x):
    return 2.0 * x + 1.0

f(1.0)
print(f.stats.cache_hits and 1 or 0, len(f.stats.cache_misses))
"""


def _kernel_run(tmp_path, env_extra):
    import sys

    env = {k: v for k, v in os.environ.items() if not k.startswith("NUMBA_")}
    env.update(NUMBA_CACHE_DIR=str(tmp_path / "cache"), PYTHONPATH=str(tmp_path), **env_extra)
    r = subprocess.run([sys.executable, "-c", "import kern"], cwd=tmp_path, env=env,
                       capture_output=True, text=True, timeout=300, check=True)  # fmt: skip
    hits, misses = map(int, r.stdout.split())
    return hits, misses


def test_kernels_compiled_for_the_portable_cpu_are_what_the_vm_loads(tmp_path):
    """The host compiles with the VM's numba environment; a process with the
    same environment (the VM's) loads the entry instead of compiling, and a
    process compiling for the host's own CPU does not take it (numba keys
    its cache by CPU name and features)."""
    from hvsc.vm.kernels import VM_NUMBA_ENV

    (tmp_path / "kern.py").write_text(KERNEL)
    assert _kernel_run(tmp_path, VM_NUMBA_ENV) == (0, 1)  # compiled
    assert _kernel_run(tmp_path, VM_NUMBA_ENV) == (1, 0)  # loaded from the cache
    assert _kernel_run(tmp_path, {}) == (0, 1)  # the host's CPU: its own entry


def test_the_vm_job_runs_with_the_portable_cpu_and_a_cache_per_source_fingerprint():
    from hvsc.vm.image import PROJECT
    from hvsc.vm.kernels import VM_NUMBA_ENV, vm_cache_folder
    from hvsc.vm.run import _job_script
    from plant import source_fingerprint

    job = _job_script(["true"], PROJECT)
    try:
        text = job.read_text()
    finally:
        job.unlink()
    fp = source_fingerprint(PROJECT)
    assert f"NUMBA_CACHE_DIR=/var/cache/hvsc-numba/{fp}" in text
    assert all(f"{k}={v}" in text for k, v in VM_NUMBA_ENV.items())
    assert "MPLCONFIGDIR=/var/cache/hvsc-numba/matplotlib" in text
    assert vm_cache_folder().name == fp and vm_cache_folder().parent.name == "numba-vm"


def test_an_edit_to_a_kernel_source_moves_the_vm_cache_folder(tmp_path):
    """Stale kernels are never reused: the folder is named by the sources."""
    import shutil

    from hvsc.vm.image import PROJECT
    from hvsc.vm.kernels import vm_cache_folder

    for pkg in ("plant", "controller", "engine"):
        shutil.copytree(PROJECT / pkg, tmp_path / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    before = vm_cache_folder(tmp_path)
    path = tmp_path / "controller" / "vsc.py"
    path.write_text(path.read_text() + "\n# an edit\n")
    assert vm_cache_folder(tmp_path) != before


def test_a_silent_vm_is_killed_at_its_deadline_not_waited_for(tmp_path, monkeypatch):
    """A QEMU that prints nothing (a hung boot) still ends at the timeout."""
    import hvsc.vm.run as vm_run
    from hvsc.vm.image import VmError

    fake = tmp_path / "qemu-system-x86_64"
    fake.write_text("#!/bin/sh\nexec sleep 120\n")
    fake.chmod(0o755)
    monkeypatch.setenv("PATH", f"{tmp_path}:{os.environ['PATH']}")
    monkeypatch.setattr(vm_run, "ensure_tools", lambda: None)
    monkeypatch.setattr(vm_run, "ensure_kernel", lambda: (tmp_path / "vmlinuz", tmp_path))
    monkeypatch.setattr(vm_run, "build_initramfs", lambda moddir: tmp_path / "initrd")
    with pytest.raises(VmError, match="did not finish within 0.5 s"):
        vm_run.run_in_vm(["true"], timeout_s=0.5)


@pytest.mark.parametrize("value", [None, "1"])
def test_the_vm_job_gets_the_open_tests_switch_when_the_host_has_it(monkeypatch, value):
    """HVSC_VM_OPEN=1 on the host runs the known-open VM tests (tests/hil's
    open_in_the_vm): the job's shell must see it (before, the job dropped it
    and the opt-in could not take effect); unset on the host, unset there."""
    import subprocess

    from hvsc.vm.image import PROJECT
    from hvsc.vm.run import _job_script

    if value is None:
        monkeypatch.delenv("HVSC_VM_OPEN", raising=False)
    else:
        monkeypatch.setenv("HVSC_VM_OPEN", value)
    job = _job_script(["true"], PROJECT)
    try:
        lines = job.read_text().splitlines()
        exports = "".join(ln + "\n" for ln in lines if ln.startswith("export "))
    finally:
        job.unlink()
    # A shell with none of this process's environment: only the job's exports.
    seen = subprocess.run(["/bin/sh", "-c", exports + 'printf %s "${HVSC_VM_OPEN-unset}"'],
                          capture_output=True, text=True, check=True, env={}).stdout  # fmt: skip
    assert seen == (value or "unset")
