"""controller.pythonfmu_guard: an FMU built with plain pythonfmu no longer
corrupts the importing process (hvsc) by losing references to its model module's
namespace or by its library's teardown at exit."""

from __future__ import annotations

import ctypes
import ctypes.util
import json
import os
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import pytest

from controller import pythonfmu_guard as guard

from .fmu_builders import build_c_pid_fmu, build_pd_fmu

PROCESSES = 8


@pytest.fixture(scope="module")
def fmus(tmp_path_factory):
    d = tmp_path_factory.mktemp("fmus")
    return {"pd": build_pd_fmu(d), "pid": build_c_pid_fmu(d)}


def test_a_count_released_too_many_is_found_and_a_right_count_reads_zero():
    module = ModuleType("hvsc_guard_probe")
    holder = [vars(module)] * 3  # collector-visible owners keep it alive while short
    decref = ctypes.PYFUNCTYPE(None, ctypes.py_object)(("Py_DecRef", ctypes.pythonapi))
    incref = ctypes.PYFUNCTYPE(None, ctypes.py_object)(("Py_IncRef", ctypes.pythonapi))
    assert guard.missing_references(module) == 0
    decref(vars(module))
    decref(vars(module))
    try:
        assert guard.missing_references(module) == 2
    finally:
        incref(vars(module))
        incref(vars(module))
    incref(vars(module))  # one more than the collector can see: never "missing"
    assert guard.missing_references(module) == -1
    assert all(d is vars(module) for d in holder)


def test_other_fmus_and_absent_modules_are_left_alone(tmp_path):
    assert guard.model_module(tmp_path) is None  # no resources/slavemodule.txt
    (tmp_path / "resources").mkdir()
    (tmp_path / "resources" / "slavemodule.txt").write_bytes(b"\xff\xfe\x00")
    assert guard.model_module(tmp_path) is None  # not text
    (tmp_path / "resources" / "slavemodule.txt").write_text("no_such_module_here\n")
    assert guard.model_module(tmp_path) == "no_such_module_here"
    assert guard.restore_namespace_references("no_such_module_here") == 0
    libm = ctypes.util.find_library("m")
    assert libm is not None and guard.order_state_release(libm) is False  # no such symbol
    assert guard.order_state_release(str(tmp_path / "missing.so")) is False


@pytest.mark.slow
def test_importing_processes_of_a_plain_pythonfmu_controller_exit_normally(fmus, tmp_path):
    """PROCESSES fresh processes, each making and freeing four instances of the PD
    example FMU (plain pythonfmu) through FmuController and exiting normally, all
    exit 0 and lose no reference. Without the guard 4 of 16 such processes aborted
    at exit ("corrupted double-linked list"), so all 8 passing had a chance of about
    (12/16)**8 = 10 %, and the figure below grew by one per instance."""
    child = Path(__file__).with_name("pythonfmu_exit_child.py")
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).parents[2])}
    procs = [subprocess.Popen([sys.executable, str(child), str(fmus["pd"]), "pd_controller"],
                              cwd=tmp_path, env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True)
             for _ in range(PROCESSES)]  # fmt: skip
    results = [(p.returncode, out, err) for p in procs for out, err in [p.communicate()]]
    assert [status for status, _, _ in results] == [0] * PROCESSES, [e[-500:] for *_, e in results]
    for _, out, _ in results:
        figures = json.loads(out)
        assert len(set(figures)) == 1, figures


@pytest.mark.slow
def test_a_controller_fmu_not_from_pythonfmu_is_not_touched(fmus, tmp_path):
    from fmpy import extract

    unzipped = extract(str(fmus["pid"]), str(tmp_path / "pid"))
    assert guard.model_module(unzipped) is None
