"""Study: why the four-segment EKF's roll converges slowly — which measurements carry roll,
and when — and what each part of the fix in :mod:`needlenav.estimation.needles.pbn4.ekf` buys.

Roll enters the measurement (4.39) only through ``R_x(phi_i)``, so

    d q_i / d phi_i = e_x x q_i,     |d q_i / d phi_i| = rho_i = distance of sensor i from the x axis.

``rho_i`` has two sources: the sensor's lumen offset (0.6 mm, there from the first sample)
and the needle's lateral excursion (zero at the start, mm later). One sample of sensor i
alone pins phi_i to ``sigma / rho_i``; the four sensors together pin the *common* twist to
``sigma / sqrt(sum rho_i^2)``.

But the tangential displacement ``rho_i dphi`` is only roll information if nothing else
can produce it. :func:`roll_information` compares, per sample, the roll information with
the pose known (the filter trusts the kinematics: small Qp on x..psi) and with the pose
free (y, z, theta, psi re-estimated from the same sample, which is what a large uniform
Qp such as the thesis's 1e-2 amounts to): the Schur complement of the sample's Fisher
information H^T H / sigma^2 on the rolls. With the pose free, a common twist at a lateral
excursion is indistinguishable from a sideways shift of the needle; only the lumen pattern
(0.6 mm) is left — that is the thesis's slow convergence. :func:`fix_ablation` runs the
filter with the parts of the fix switched on one by one.

Run ``python -m needlenav.bench.estimation.observability`` for the tables in
docs/estimation_pbn4.md.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ...estimation import metrics
from ...estimation.needles.pbn4 import model as pm
from ...estimation.needles.pbn4.ekf import Pbn4EKF
from ...estimation.needles.pbn4.simulate import simulate, simulate_pbn4

POSE = [pm.IY, pm.IZ, pm.ITH, pm.IPS]
ROLLS = list(range(pm.IPHI, pm.IPHI + 4))


def roll_information(states: np.ndarray, needle: pm.Pbn4Needle, sigma: float) -> dict:
    """Per-sample roll information along a trajectory.

    states ndarray(T, 15) (true or estimated). Returns a dict of ndarray(T, ...):
    ``rho`` (T, 4) sensor distance from the x axis (mm); ``rho_lumen`` (T, 4) the part of it
    from the lumen offset alone (the same sample with the needle's centre on the axis);
    ``std_known_deg`` (T, 4) sigma / rho_i (pose known); ``std_free_deg`` (T, 4) the same with
    y, z, theta, psi free (Schur complement); ``common_std_known_deg``,
    ``common_std_free_deg`` (T,) for the twist common to all four segments.
    """
    T = states.shape[0]
    offs = needle.offsets()
    out = {k: np.zeros((T, 4)) for k in ("rho", "rho_lumen", "std_known_deg", "std_free_deg")}
    out["common_std_known_deg"] = np.zeros(T)
    out["common_std_free_deg"] = np.zeros(T)
    ones = np.ones(4)                # the common twist c: phi = c (1, 1, 1, 1)
    for t in range(T):
        x = states[t]
        q, H = pm.measurement_jacobian(x, needle.k, needle.eps, offs)
        q = q.reshape(4, 3)
        out["rho"][t] = np.hypot(q[:, 1], q[:, 2])
        xc = x.copy()
        xc[[pm.IY, pm.IZ]] = 0.0
        qc = pm.measurement(xc, needle.k, needle.eps, offs).reshape(4, 3)
        out["rho_lumen"][t] = np.hypot(qc[:, 1], qc[:, 2])
        J = H.T @ H / sigma ** 2
        Jrr = J[np.ix_(ROLLS, ROLLS)]
        Jpp = J[np.ix_(POSE, POSE)]
        Jrp = J[np.ix_(ROLLS, POSE)]
        free = Jrr - Jrp @ np.linalg.pinv(Jpp) @ Jrp.T
        with np.errstate(divide="ignore"):
            out["std_known_deg"][t] = np.degrees(1.0 / np.sqrt(np.diag(Jrr)))
            out["std_free_deg"][t] = np.degrees(1.0 / np.sqrt(np.maximum(np.diag(free), 1e-300)))
            out["common_std_known_deg"][t] = math.degrees(1.0 / math.sqrt(ones @ Jrr @ ones))
            out["common_std_free_deg"][t] = math.degrees(1.0 / math.sqrt(max(ones @ free @ ones, 1e-300)))
    return out


def information_table(profile: str = "planar-c", sigma: float = 0.14, depths=(0, 10, 30, 60, 100)) -> list[dict]:
    """Rows of :func:`roll_information` on the true states of a simulated insertion."""
    sim = simulate_pbn4(profile, sigma, 0)
    info = roll_information(sim.truth.states, sim.needle, sigma)
    depth = sim.truth.lengths.min(axis=1)
    rows = []
    for d in depths:
        t = int(np.argmin(np.abs(depth - d)))
        rows.append({"depth_mm": float(depth[t]),
                     "rho_mm": float(info["rho"][t].mean()),
                     "lateral_mm": float(np.hypot(*sim.truth.states[t, 1:3])),
                     "std_known_deg": float(info["std_known_deg"][t].mean()),
                     "std_free_deg": float(info["std_free_deg"][t].mean()),
                     "common_std_known_deg": float(info["common_std_known_deg"][t]),
                     "common_std_free_deg": float(info["common_std_free_deg"][t])})
    return rows


ABLATION = (
    ("thesis (Qp = 1e-2, Qm = 1)", dict(thesis=True, roll_init=False, common_prior=False, torsion_rate=False)),
    ("physics Qp only", dict(thesis=False, roll_init=False, common_prior=False, torsion_rate=False)),
    ("+ common-mode prior/noise", dict(thesis=False, roll_init=False, common_prior=True, torsion_rate=False)),
    ("+ first-sample roll init", dict(thesis=False, roll_init=True, common_prior=True, torsion_rate=False)),
    ("+ torsion-rate state (full fix)", dict(thesis=False, roll_init=True, common_prior=True, torsion_rate=True)),
)


def fix_ablation(profiles=("planar-c", "planar-s", "helix", "helix-tight", "paired"), sigma: float = 0.14,
                 seeds=(0, 1), initial_roll_deg: float = 30.0) -> list[dict]:
    """Roll p95 (after 10 mm) and convergence length per configuration of :data:`ABLATION`."""
    out = []
    for name, cfg in ABLATION:
        p95, conv, et = [], [], []
        for prof in profiles:
            for seed in seeds:
                sim = simulate(prof, sigma, seed)
                p = dataclasses.replace(sim.params, initial_roll_deg=initial_roll_deg)
                if cfg["thesis"]:
                    p = dataclasses.replace(p, Qp=np.array(1e-2), Qm_mm2=np.array(1.0))
                f = Pbn4EKF(p, roll_init=cfg["roll_init"], common_prior=cfg["common_prior"],
                            torsion_rate=cfg["torsion_rate"])
                tr = f.run(sim.log)
                depth = sim.log.lengths.min(axis=1)
                roll = np.abs(metrics.roll_error_deg(tr.roll_deg, sim.truth.roll_deg))
                late = depth >= 10.0
                p95.append(np.percentile(roll[late], 95))
                conv.append(max(metrics.convergence_length(depth, roll[:, i]) for i in range(4)))
                et.append(np.median(metrics.position_error(tr.position, sim.truth.position)[late]))
        conv = np.array(conv)
        out.append({"config": name, "roll_p95_median_deg": float(np.median(p95)),
                    "roll_p95_max_deg": float(np.max(p95)), "convergence_median_mm": float(np.median(conv)),
                    "convergence_max_mm": float(np.max(conv)), "share_within_15mm": float(np.mean(conv <= 15)),
                    "e_t_median_mm": float(np.median(et)), "runs": len(conv)})
    return out


def main() -> None:  # pragma: no cover - a report, run by hand
    for prof in ("planar-c", "helix"):
        print(f"\nroll information, {prof}, sigma = 0.14 mm (per sample, one sensor / all four)")
        print("| depth | lateral | rho | std pose known | std pose free | common known | common free |")
        for r in information_table(prof):
            print(f"| {r['depth_mm']:.0f} | {r['lateral_mm']:.2f} | {r['rho_mm']:.2f} | {r['std_known_deg']:.1f} | "
                  f"{r['std_free_deg']:.1f} | {r['common_std_known_deg']:.1f} | {r['common_std_free_deg']:.1f} |")
    for sigma in (0.07, 0.14):
        print(f"\nablation, sigma = {sigma} mm, wrong initial roll 30 deg")
        for r in fix_ablation(sigma=sigma):
            print(f"| {r['config']} | {r['e_t_median_mm']:.3f} | {r['roll_p95_median_deg']:.2f} | "
                  f"{r['roll_p95_max_deg']:.2f} | {r['convergence_median_mm']:.1f} | {r['convergence_max_mm']:.1f} | "
                  f"{100 * r['share_within_15mm']:.0f} % |")


if __name__ == "__main__":  # pragma: no cover
    main()
