"""The developer tools under tools/: the mutant list stays in step with the
sources, mutants run in a copy, and `make test`'s phase timer stops at the
first failing phase."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def tool(name: str):
    spec = importlib.util.spec_from_file_location(f"tools_{name}", ROOT / "tools" / f"{name}.py")
    assert spec and spec.loader
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


def test_every_mutant_names_text_that_is_once_in_its_file_and_existing_tests():
    mutants = tool("mutants")
    for m in mutants.MUTANTS:
        assert (ROOT / m.path).read_text().count(m.original) == 1, m.name
        assert m.mutated != m.original, m.name
        assert all((ROOT / t).exists() for t in m.tests), m.name


def test_the_throwaway_copy_holds_the_checkouts_files(tmp_path):
    mutants = tool("mutants")
    root = mutants.throwaway_copy(tmp_path)
    git = ["git", "ls-files", "--cached", "--others", "--exclude-standard"]
    listed = subprocess.run(
        git, cwd=ROOT, capture_output=True, text=True, check=True
    ).stdout.split()
    present = [f for f in listed if (ROOT / f).is_file()]
    assert present and all((root / f).read_bytes() == (ROOT / f).read_bytes() for f in present)
    assert not (root / ".git").exists()


def test_phases_stop_at_the_first_failure_and_print_each_time():
    r = subprocess.run(
        [sys.executable, str(ROOT / "tools" / "phases.py"), "a=true", "b=exit 3", "c=echo never"],
        capture_output=True, text=True,
    )  # fmt: skip
    assert r.returncode == 3
    lines = r.stdout.splitlines()
    assert "phase a: 0 s" in lines and "phase b: 0 s (exit 3)" in lines
    assert "never" not in r.stdout
    assert lines[-1].startswith("time per phase: a 0 s, b 0 s; total")
