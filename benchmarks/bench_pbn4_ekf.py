"""EKF steps per second for the four-segment PBN filter, one core (issue 6 target: >= 5000).

    python benchmarks/bench_pbn4_ekf.py [--repeat 5]

Times the compiled filter loop (``Pbn4EKF.run_states``) on a simulated 110 mm insertion
(1101 samples, four 3-D sensors) after a warm-up run (numba compile / cache load excluded),
for the 15-state filter of (4.33) and the 16-state one with the torsion-rate state (the
``estimate --filter ekf`` default). Reports the best and the median of ``--repeat`` runs.
Pin to one core with ``taskset -c 0`` for a clean one-core number (numba loops are
single-threaded; NumPy's BLAS is not used on these small matrices).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from needlenav.estimation.needles.pbn4 import ekf as pe
from needlenav.estimation.needles.pbn4 import simulate as ps


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--profile", default="helix")
    args = ap.parse_args(argv)
    sim = ps.simulate(args.profile, 0.14, 0)
    for name, filt in (("15-state (4.33)", pe.Pbn4EKF(sim.params)),
                       ("16-state (+ torsion rate, estimate default)", pe.make_ekf(sim.params))):
        filt.run_states(sim.log)
        rates = []
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            filt.run_states(sim.log)
            rates.append(len(sim.log) / (time.perf_counter() - t0))
        print(f"{name}: best {max(rates):,.0f} steps/s, median {np.median(rates):,.0f} steps/s "
              f"({len(sim.log)} steps, 12 measurements per step)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
