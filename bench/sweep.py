"""Benchmark: a 200-sample Monte Carlo of the default scenario on Dask.

The sweep is examples/sweep_payload.toml (payload mass, centre of mass and
bulk modulus varied on the default 10 s scenario). Prints, in one run: the
cost of one run in this process (no Dask), runs per second on a local
cluster of 1 and of 2 workers and their ratio, the wall time of the
200 samples on 2 workers (cluster start and kernel loading excluded, shown
apart), and the scheduler's overhead per task (1000 empty tasks).
"""

from __future__ import annotations

import os
import sys

_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != _HERE]
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

from hvsc.sweep_run import dask_client, evaluate, run_sweep, warm_up  # noqa: E402
from hvsc.sweep_spec import load_sweep, samples  # noqa: E402

SWEEP = Path(__file__).resolve().parent.parent / "examples" / "sweep_payload.toml"


def _nothing(i: int) -> int:
    return i


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--samples", type=int, default=200)
    args = ap.parse_args()
    spec = load_sweep(SWEEP, args.samples)
    todo = samples(spec)

    warm_up()
    t0 = time.perf_counter()
    for s in todo[:10]:
        evaluate(s, spec)
    in_process = (time.perf_counter() - t0) / 10
    print(f"run_in_process: {in_process * 1e3:.0f} ms")

    rates = {}
    for workers in (1, 2):
        t0 = time.perf_counter()
        with dask_client(None, workers) as client:
            client.run(warm_up)
            start = time.perf_counter() - t0
            with tempfile.TemporaryDirectory() as tmp:
                t1 = time.perf_counter()
                run_sweep(spec, todo, Path(tmp), client)
                wall = time.perf_counter() - t1
            if workers == 1:
                t2 = time.perf_counter()
                client.gather(client.map(_nothing, range(1000)))
                overhead = (time.perf_counter() - t2) / 1000
        rates[workers] = len(todo) / wall
        print(f"cluster_start_and_warm_up_{workers}_workers: {start:.1f} s")
        print(f"sweep_wall_time_{workers}_workers: {wall:.1f} s")
        print(f"runs_per_second_{workers}_workers: {rates[workers]:.2f} runs/s")
    print(f"scheduler_overhead_per_task: {overhead * 1e3:.2f} ms")
    print(f"dask_overhead_per_run_1_worker: {(1 / rates[1] - in_process) * 1e3:.0f} ms")
    print(f"speedup_2_workers_over_1: {rates[2] / rates[1]:.2f} x")


if __name__ == "__main__":
    main()
