"""Deliberate mutations of formulas the tests must guard, each run against
the tests that should kill it: ``python tools/mutants.py [NAME ...]``.

One line per mutant (killed / SURVIVED and the test that failed); exits 1 if
any survives or its original text is no longer (once) in its file.

The mutants run in a throwaway copy of the checkout (its tracked and
untracked, not ignored files, uncommitted edits included), imported from
there (PYTHONPATH; checked before the first mutant), with the copy's own
numba cache (XDG_CACHE_HOME inside it: one folder per source fingerprint,
so a mutated kernel compiles afresh and the others are shared): the
checkout is never edited, and the user's compiled kernels are never pruned
or deleted. Other test runs of the checkout may run beside it. Runs
serially (a mutant of a kernel compiles its kernels: about a minute).
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("plant", "controller", "engine", "hil", "hvsc")


@dataclass(frozen=True)
class Mutant:
    name: str
    path: str
    original: str
    mutated: str
    tests: tuple[str, ...]


MUTANTS = (
    Mutant("derivative filter cut-off halved", "controller/estimator.py",
           "math.exp(-2.0 * math.pi * cutoff_hz * period_s)",
           "math.exp(-math.pi * cutoff_hz * period_s)",
           ("tests/controller/test_parts.py",)),
    Mutant("saturated lambda: middle of the bounds", "controller/allocation.py",
           "lam = minimax_preload(f_out, n_out, f_min, f_max)",
           "lam = 0.5 * (lo + hi)",
           ("tests/controller/test_parts.py", "tests/controller/test_allocation.py")),
    Mutant("feed-forward area: piston side both ways", "controller/force_loop.py",
           "ff = ab * velocity / (kv * math.sqrt(max(ps - p_b, MIN_DROP_PA)))",
           "ff = aa * velocity / (kv * math.sqrt(max(ps - p_b, MIN_DROP_PA)))",
           ("tests/controller/test_parts.py",)),
    Mutant("feed-forward velocity: the estimate only", "controller/structure.py",
           "r = ff_reference_share\n", "r = 0.0 * ff_reference_share\n",
           ("tests/controller/test_parts.py",)),
    Mutant("reference return: rate not the pose's derivative", "controller/structure.py",
           "dw = -30.0 * x * x * (1.0 - x) ** 2 / t_return",
           "dw = -25.0 * x * x * (1.0 - x) ** 2 / t_return",
           ("tests/controller/test_parts.py",)),
    Mutant("a quiet drive taken as passive", "hil/health.py",
           "    return True\n",
           "    return (w.status & p.SW_STATE_MASK) != p.STATE_ACTIVE\n",
           ("tests/hil/test_faults.py",)),
    Mutant("RMS computed as std", "engine/metrics.py",
           "rms = float(np.sqrt(np.mean(e[:, i] ** 2)))",
           "rms = float(np.std(e[:, i]))",
           ("tests/engine/test_metrics.py",)),
    Mutant("stale-heartbeat limit 3 periods", "hil/link.py",
           "hb_limit = 1.5 * self.heartbeat_ms / 1000.0 + 1e-9",
           "hb_limit = 3.0 * self.heartbeat_ms / 1000.0 + 1e-9",
           ("tests/hil/test_link_parts.py",)),
    Mutant("a faulted drive's fault reaction ignored", "hil/health.py",
           "return w.blocks_on_fault\n", "return False\n",
           ("tests/hil/test_lockstep.py",)),
    Mutant("log chunk closed at chunk_size, not past it", "engine/mcap_writer.py",
           'room, side="right"', 'room, side="left"',
           ("tests/engine/test_mcap_writer.py",)),
    Mutant("message indexes not in message order", "engine/mcap_writer.py",
           'np.argsort(of_message, kind="stable")', 'np.argsort(of_message, kind="quicksort")',
           ("tests/engine/test_mcap_writer.py",)),
    Mutant("a false boolean logged as true", "engine/log_encoding.py",
           "elif ints[k, a] != 0:", "elif ints[k, a] != 2:",
           ("tests/engine/test_mcap_writer.py",)),
    Mutant("pressure plausibility: upper bound only", "hil/plausibility.py",
           "return lo <= p_a <= hi and lo <= p_b <= hi",
           "return p_a <= hi and p_b <= hi",
           ("tests/hil/test_link_parts.py",)),
    Mutant("spool plausibility: a centred drive implausible", "hil/plausibility.py",
           "lo, hi = min(0.0, *setpoints), max(0.0, *setpoints)",
           "lo, hi = min(setpoints), max(setpoints)",
           ("tests/hil/test_plausibility_limits.py",)),
    Mutant("flow check: chamber A's compression left out", "hil/plausibility.py",
           "oa = leg.area_a_m2 * dx + va * (r1[1] - r0[1])",
           "oa = leg.area_a_m2 * dx",
           ("tests/hil/test_flow_check.py",)),
    Mutant("delay fault: jitter fixed at its mean", "hil/busmodel.py",
           "ready += f.delay_s + f.jitter_s * self.rng.random()",
           "ready += f.delay_s + 0.5 * f.jitter_s",
           ("tests/hil/test_busmodel_queues.py",)),
    Mutant("transmit queue holds one frame more", "hil/busmodel.py",
           "if self._queued.get(node, 0) >= self.params.tx_queue_frames:",
           "if self._queued.get(node, 0) > self.params.tx_queue_frames:",
           ("tests/hil/test_busmodel_queues.py",)),
    Mutant("settling band 4 %, not 2 %", "engine/metrics.py",
           "outside = np.flatnonzero(np.abs(dev) > 0.02 * abs(delta))",
           "outside = np.flatnonzero(np.abs(dev) > 0.04 * abs(delta))",
           ("tests/engine/test_metrics_closed_forms.py",)),
    Mutant("hydraulic power: a retracting leg fed through chamber A", "engine/metrics.py",
           "-kv * y * _signed_sqrt(p_s - pb, p_cr)",
           "-kv * y * _signed_sqrt(p_s - pa, p_cr)",
           ("tests/engine/test_metrics_closed_forms.py",)),
)  # fmt: skip


def throwaway_copy(dest: Path) -> Path:
    """The checkout's files as git sees them (tracked, and untracked but not
    ignored) copied under ``dest``; returns the copy's root."""
    r = subprocess.run(
        ["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
        cwd=ROOT, capture_output=True, check=True,
    )  # fmt: skip
    root = dest / "checkout"
    for rel in sorted(set(r.stdout.decode().split("\0")) - {""}):
        src = ROOT / rel
        if src.is_file():  # a file deleted but not yet staged is still listed
            (root / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, root / rel)
    return root


def copy_env(root: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items()
           if k not in ("NUMBA_CACHE_DIR", "HVSC_TEST_FRESH_NUMBA", "PYTHONPATH")}  # fmt: skip
    return {**env, "PYTHONPATH": str(root), "XDG_CACHE_HOME": str(root / ".xdg-cache")}


def check_imports_from(root: Path, env: dict[str, str]) -> None:
    mods = ", ".join(PACKAGES)
    code = f"import {mods}; print('\\n'.join(m.__file__ for m in ({mods})))"
    r = subprocess.run([sys.executable, "-c", code], cwd=root, env=env, capture_output=True,
                       text=True)  # fmt: skip
    files = r.stdout.split()
    if r.returncode != 0 or not files or any(not Path(f).is_relative_to(root) for f in files):
        where = files or r.stderr.strip()
        raise SystemExit(f"mutants: the copy's packages are not the ones imported: {where}")


def run(m: Mutant, root: Path, env: dict[str, str]) -> tuple[str, str]:
    """(verdict, why): killed, SURVIVED or STALE (the original text is not
    once in the file: update the list)."""
    path = root / m.path
    source = path.read_text()
    if source.count(m.original) != 1:
        return "STALE", f"the original text is not (once) in {m.path}"
    try:
        path.write_text(source.replace(m.original, m.mutated))
        tests = [t for t in m.tests if (root / t).exists()]
        r = subprocess.run(
            [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", "-n0", *tests],
            cwd=root, env=env, capture_output=True, text=True,
        )  # fmt: skip
    finally:
        path.write_text(source)
    failed = re.findall(r"^FAILED (\S+)", r.stdout, re.M)
    why = failed[0] if failed else (r.stdout.strip().splitlines() or ["no output"])[-1]
    return ("killed" if r.returncode != 0 else "SURVIVED"), why


def _exit_on_term(signum: int, frame: object) -> None:
    raise SystemExit(143)  # so that the throwaway copy is removed


def main(names: list[str]) -> int:
    signal.signal(signal.SIGTERM, _exit_on_term)
    chosen = [m for m in MUTANTS if not names or any(n in m.name for n in names)]
    bad = 0
    with tempfile.TemporaryDirectory(prefix="hvsc-mutants-") as tmp:
        root = throwaway_copy(Path(tmp))
        env = copy_env(root)
        check_imports_from(root, env)
        for m in chosen:
            verdict, why = run(m, root, env)
            bad += verdict != "killed"
            print(f"{verdict}: {m.name} ({why})", flush=True)
    print(f"mutants_not_killed: {bad} of {len(chosen)}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
