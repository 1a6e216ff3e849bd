"""Benchmark: batch performance-index evaluation vs a per-pose numpy SVD loop.

Prints poses per second of both, side by side in one run, their ratio, and
the time for the paper's workspace at 0.1 deg (61 x 61 x 101 poses).
Single core: the kernel is not parallelised and BLAS is limited to one thread.
"""

from __future__ import annotations

import os
import sys

# bench/plant.py is named like the package: keep bench/ off the import path.
_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != _HERE]
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from plant.geometry import Geometry  # noqa: E402
from plant.indices import indices_per_pose_reference, performance_indices  # noqa: E402
from plant.workspace import Workspace, evaluate_grid  # noqa: E402


def best_of(fn, repeats: int) -> float:  # type: ignore[no-untyped-def]
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--loop-poses", type=int, default=5000, help="poses for the per-pose loop")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()

    geom = Geometry()
    ws = Workspace()
    rng = np.random.default_rng(1)
    q = np.radians(rng.uniform(-3, 3, size=(1_000_000, 3)) * [1, 1, 5 / 3])
    performance_indices(geom, q[:10])  # compile / load the cached kernel

    t_batch = best_of(lambda: performance_indices(geom, q), args.repeats)
    batch_rate = q.shape[0] / t_batch
    sub = q[: args.loop_poses]
    t_loop = best_of(lambda: indices_per_pose_reference(geom, sub), max(1, args.repeats // 2))
    loop_rate = sub.shape[0] / t_loop

    t_ws = best_of(lambda: evaluate_grid(geom, ws, 0.1), args.repeats)
    n_ws = evaluate_grid(geom, ws, 0.1)[0].shape[0]

    print(f"per_pose_loop_rate: {loop_rate:.0f} poses/s")
    print(f"workspace_0.1deg_poses: {n_ws} poses")
    print(f"workspace_0.1deg_time: {t_ws * 1e3:.1f} ms")
    print(f"speedup_vs_loop: {batch_rate / loop_rate:.0f} x")
    print(f"batch_rate: {batch_rate / 1e6:.2f} Mposes/s")


if __name__ == "__main__":
    main()
