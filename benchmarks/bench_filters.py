"""Filter speed on one core: steps (log rows) per second per filter and needle model.

    python benchmarks/bench_filters.py [--repeat 5] [--json OUT.json]

Targets (issue 7): >= 20 000 steps/s for the two-segment EKF, >= 5 000 for the four-segment
one. Pinned to one CPU (``sched_setaffinity``) with single-threaded BLAS/numba; numba
compilation is excluded (one warm-up run); the best of ``--repeat`` runs is reported (the
machine is shared — the best run is the least disturbed one).

Two figures per filter, both timed here (filters do not time themselves): ``loop`` — the
filter loop alone (``run_states``; for ``ekf`` its model EKF's, without the monitoring), and
``run`` — the whole ``run(log)`` including conversion of the states to tip poses and
quaternions (what ``needlenav estimate`` pays). Then a per-call breakdown of
the model kernels the EKFs call each step, to show where the time goes.
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402


def _pin():
    try:
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    except (AttributeError, OSError):
        pass


def _best(fn, repeat):
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def bench_filters(repeat: int = 5) -> dict:
    from needlenav.estimation.registry import get_model, make_filter

    cases = {"spbn": ("p1", 0.14), "pbn4": ("helix", 0.14)}
    out = {}
    for model, (profile, sigma) in cases.items():
        sim = get_model(model).simulate(profile, sigma, 0)
        T = len(sim.log)
        out[model] = {"rows": T}
        for name in ("ekf", "ekf-gated", "ukf", "pf"):
            f = make_filter(sim.params, name, 0)
            f.run(sim.log)  # compile / cache load
            loop = f.inner.run_states if name == "ekf" else f.run_states
            reps = repeat if name != "pf" else max(1, repeat // 3)
            wall_loop = _best(lambda loop=loop, log=sim.log: loop(log), reps)
            wall = _best(lambda f=f, log=sim.log: f.run(log), reps)
            out[model][name] = {"loop_steps_per_s": T / wall_loop, "run_steps_per_s": T / wall}
            print(f"{model:5s} {name:14s} loop {T / wall_loop:10.0f} steps/s   run {T / wall:10.0f} steps/s",
                  flush=True)
    return out


def breakdown(n: int = 20000) -> dict:
    """Microseconds per call of the kernels one EKF step makes (Python-called: includes
    ~0.2-0.5 us of numba dispatch each, which the compiled loops do not pay)."""
    from needlenav.estimation.filters import kalman
    from needlenav.estimation.needles.pbn4 import model as pm
    from needlenav.estimation.needles.pbn4.simulate import simulate as simulate_pbn4
    from needlenav.estimation.needles.spbn import model as sm

    res = {}
    eps = sm.epsilon(1.25)
    x = np.zeros(sm.N_STATES)
    x[:5] = [10.0, 0.5, 0.05, 6.0, 2e-4]
    offs = np.array([[-1.0, 0.6, 0.0], [-1.0, -0.6, 0.0]])
    P = np.eye(11) * 1e-3
    Q = np.eye(11) * 1e-8
    R = np.eye(6) * 0.02
    valid = np.ones(6, dtype=np.bool_)
    ang = np.zeros(6, dtype=np.bool_)
    z = sm.measurement(x, eps, offs)
    F = sm.transition_jacobian(x, 0.1, 0.0, 0.1, eps)
    h, H = sm.measurement_and_jacobian(x, eps, offs)
    calls = {
        "spbn.transition": lambda: sm.transition(x, 0.1, 0.0, 0.1, eps),
        "spbn.transition_jacobian": lambda: sm.transition_jacobian(x, 0.1, 0.0, 0.1, eps),
        "spbn.measurement_and_jacobian": lambda: sm.measurement_and_jacobian(x, eps, offs),
        "kalman.predict_step(11)": lambda: kalman.predict_step(x.copy(), P.copy(), x, F, Q),
        "kalman.update_step(6x11)": lambda: kalman.update_step(x.copy(), P.copy(), z, h, H, R, valid, ang, 0.0),
    }
    sim = simulate_pbn4("helix", 0.07, 0, length_mm=20.0)
    k, e4 = sim.params.k, pm.epsilon_pbn4(sim.params.radius_mm)
    x4 = pm.state_from_pose(np.array([10.0, 0.5, -0.3, 0.05, 0.04]), sim.log.lengths[100], np.zeros(4), e4)
    o4 = np.ascontiguousarray(sim.params.sensor_offsets_mm, dtype=float)
    L4 = sim.log.lengths[101]
    P4 = np.eye(15) * 1e-3
    Q4 = np.eye(15) * 1e-8
    R4 = np.eye(12) * 0.02
    F4 = pm.transition_jacobian(x4, 0.1, k, e4)
    h4, H4 = pm.measurement_jacobian(x4, k, e4, o4)
    G = np.zeros((3, 15))
    calls.update({
        "pbn4.transition": lambda: pm.transition(x4, L4, 0.1, k, e4),
        "pbn4.transition_jacobian": lambda: pm.transition_jacobian(x4, 0.1, k, e4),
        "pbn4.measurement": lambda: pm.measurement(x4, k, e4, o4),
        "pbn4.measurement_jacobian": lambda: pm.measurement_jacobian(x4, k, e4, o4),
        "pbn4.point_jacobian (x4 per step for pos std)": lambda: pm.point_jacobian(x4, 0, k, e4, np.zeros(3), G, 0),
        "kalman.predict_step(15)": lambda: kalman.predict_step(x4.copy(), P4.copy(), x4, F4, Q4),
        "kalman.update_step(12x15)": lambda: kalman.update_step(x4.copy(), P4.copy(), h4, h4, H4, R4,
                                                               np.ones(12, dtype=np.bool_),
                                                               np.zeros(12, dtype=np.bool_), 0.0),
    })
    for name, fn in calls.items():
        fn()
        m = max(1, n // 10) if name.startswith("pbn4") else n
        t0 = time.perf_counter()
        for _ in range(m):
            fn()
        res[name] = (time.perf_counter() - t0) / m * 1e6
        print(f"  {name:48s} {res[name]:8.2f} us/call", flush=True)
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    _pin()
    print(f"one core, load average {os.getloadavg()[0]:.1f}")
    res = {"filters": bench_filters(args.repeat)}
    print("kernel breakdown:")
    res["kernels_us"] = breakdown()
    res["load_average"] = os.getloadavg()[0]
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(res, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
