"""EKF speed: filter steps per second on one core (sPBN, 11 states, 6 measurements).

    python benchmarks/bench_ekf.py [--steps N] [--repeat R]

Measures the compiled filter loop (``SpbnEKF.run_states``: predict, Joseph update, the
follow-the-leader coupling update and the tip-position covariance per step) on a simulated
insertion tiled to N steps, after a warm-up run (numba compile / cache load excluded), and
the readable pure-Python reference filter for comparison. Target: >= 10 000 steps/s.
Run it with one thread for one core: NUMBA_NUM_THREADS=1 OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1.
"""

import argparse
import dataclasses
import os
import time

for var in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(var, "1")

import numpy as np  # noqa: E402

from needlenav.estimation.data import InsertionLog  # noqa: E402
from needlenav.estimation.needles.spbn.ekf import SpbnEKF, run_reference  # noqa: E402
from needlenav.estimation.needles.spbn.simulate import simulate_spbn  # noqa: E402


def tiled_log(n_steps: int) -> InsertionLog:
    sim = simulate_spbn("p2", 0.28, 0)
    log = sim.log
    reps = int(np.ceil(n_steps / len(log)))
    T = len(log)
    t = np.concatenate([log.t + r * (log.t[-1] + 0.1) for r in range(reps)])[:n_steps]
    span = log.lengths[-1].min() + 0.1
    L = np.concatenate([log.lengths + r * span for r in range(reps)])[:n_steps]
    S = np.concatenate([log.sensors] * reps)[:n_steps]
    V = np.concatenate([log.valid] * reps)[:n_steps]
    del T
    return InsertionLog(t=t, lengths=L, sensors=S, valid=V), sim.params


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=200_000)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    log, params = tiled_log(args.steps)
    f = SpbnEKF(params)
    f.run_states(log)  # warm-up
    best = 0.0
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        f.run_states(log)
        best = max(best, len(log) / (time.perf_counter() - t0))
    print(f"compiled sPBN EKF: {best:,.0f} steps/s (best of {args.repeat}, {len(log)} steps, one thread)")
    short = InsertionLog(t=log.t[:2000], lengths=log.lengths[:2000], sensors=log.sensors[:2000],
                         valid=log.valid[:2000])
    plain = dataclasses.replace(params, coupling_deg=0.0)
    t0 = time.perf_counter()
    run_reference(plain, short)
    print(f"pure-Python reference EKF: {2000 / (time.perf_counter() - t0):,.0f} steps/s")


if __name__ == "__main__":
    main()
