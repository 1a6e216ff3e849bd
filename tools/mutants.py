"""Deliberate mutations of formulas the tests must guard, each run against
the tests that should kill it: ``python tools/mutants.py [NAME ...]``.

One line per mutant (killed / SURVIVED and the test that failed); exits 1 if
any survives. The source file is restored after each run, also on Ctrl-C or SIGTERM.
Run it in the checkout the environment imports from (a copy would test the
installed checkout's code and report every mutant as surviving), and not
beside other test runs of the same tree: they would see the mutant.
Runs serially (each mutant compiles its kernels afresh: about a minute each).
"""

from __future__ import annotations

import re
import signal
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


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
    Mutant("feed-forward velocity: the estimate only", "controller/vsc.py",
           "v += je[i, k] * (ff_reference_share * qdot_ref[k]",
           "v += je[i, k] * (0.0 * qdot_ref[k]",
           ("tests/controller/test_parts.py",)),
    Mutant("reference return: rate not the pose's derivative", "controller/vsc.py",
           "dw = -30.0 * x * x * (1.0 - x) ** 2 / t_return",
           "dw = -25.0 * x * x * (1.0 - x) ** 2 / t_return",
           ("tests/controller/test_parts.py",)),
    Mutant("a quiet drive taken as passive however long", "hil/link.py",
           "return known or dropped_for_s >= watchdog_s - 1e-9",
           "return known",
           ("tests/hil/test_faults.py",)),
    Mutant("RMS computed as std", "engine/metrics.py",
           "rms = float(np.sqrt(np.mean(e[:, i] ** 2)))",
           "rms = float(np.std(e[:, i]))",
           ("tests/engine/test_metrics.py",)),
    Mutant("stale-heartbeat limit 3 periods", "hil/link.py",
           "hb_limit = 1.5 * self.heartbeat_ms / 1000.0 + 1e-9",
           "hb_limit = 3.0 * self.heartbeat_ms / 1000.0 + 1e-9",
           ("tests/hil/test_link_parts.py",)),
    Mutant("a faulted drive's fault reaction ignored", "hil/link.py",
           "locked = (alive and w.sensor_fault) or (confirmed and w.blocks_on_fault)",
           "locked = alive and w.sensor_fault",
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
)  # fmt: skip


def run(m: Mutant) -> tuple[bool, str]:
    path = ROOT / m.path
    source = path.read_text()
    if source.count(m.original) != 1:
        raise SystemExit(f"{m.name}: the original text is not (once) in {m.path}: update the list")
    try:
        path.write_text(source.replace(m.original, m.mutated))
        tests = [t for t in m.tests if (ROOT / t).exists()]
        r = subprocess.run(
            [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *tests],
            cwd=ROOT, capture_output=True, text=True,
        )  # fmt: skip
    finally:
        path.write_text(source)
    failed = re.findall(r"^FAILED (\S+)", r.stdout, re.M)
    return r.returncode != 0, failed[0] if failed else r.stdout.strip().splitlines()[-1]


def _exit_on_term(signum: int, frame: object) -> None:
    raise SystemExit(143)  # so that run() restores the source file


def main(names: list[str]) -> int:
    signal.signal(signal.SIGTERM, _exit_on_term)
    chosen = [m for m in MUTANTS if not names or any(n in m.name for n in names)]
    survived = 0
    for m in chosen:
        killed, why = run(m)
        survived += not killed
        print(f"{'killed' if killed else 'SURVIVED'}: {m.name} ({why})", flush=True)
    print(f"mutants_survived: {survived} of {len(chosen)}")
    return 1 if survived else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
