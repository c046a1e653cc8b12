"""Defaults of the two-segment needle's filters, shared with its simulator (which writes
``Qp`` into the ``params.toml`` it makes) — the reasons are in :mod:`.ekf`'s docstring.

State order as :mod:`.model` (4.13): x, y, psi, delta, k1, phi_A, dphi_A, ddphi_A, phi_B,
dphi_B, ddphi_B; derivatives of the torsion per mm of the rear's insertion.
"""

from __future__ import annotations

import math

import numpy as np

#: process noise per state per step (``[filter] Qp`` when the file gives none)
DEFAULT_QP = np.array([1e-6, 1e-6, 1e-8, 1e-8, 1e-13,
                       1e-8, 1e-8, 1e-9,
                       1e-8, 1e-8, 1e-9])
#: sensor noise variance per axis, mm^2 (``[filter] Qm_mm2``)
DEFAULT_QM_MM2 = 0.08
#: std of the follow-the-leader pseudo-measurement, deg (``[filter] coupling_deg``; 0 = off)
DEFAULT_COUPLING_DEG = 1.5
#: the follow-the-leader lag tau is capped at this much of cruise (mm)
MAX_FOLLOW_LAG_MM = 60.0
#: initial covariance diagonal for a log that starts aligned (``[filter] P0``)
DEFAULT_P0 = np.array([1e-6, 1e-6, 1e-8, 1e-8, (4e-4) ** 2,
                       math.radians(45.0) ** 2, 0.005 ** 2, 0.0002 ** 2,
                       math.radians(45.0) ** 2, 0.005 ** 2, 0.0002 ** 2])
#: torsion-rate bound of the thesis's torsion model (4.41): at most
#: a (1 - 1/(1 + e^{bc})) = 0.055 deg per 0.1 mm of cruise, i.e. ~0.0096 rad/mm
MAX_TORSION_RATE = 0.0096

#: the thesis's filter, Table 4.1 (column group "EKF"): one process-noise variance Qp for every
#: state, and the measurement-noise variance Qm. The table prints "Q_p 10^-9" and "Q_m [mm] 1":
#: Qm is a variance, so we read its unit as mm^2 (a 1 mm std per axis); Qp, printed without a
#: unit, is applied as printed to each of the 11 states in the filter's own units, per step
#: (the protocol's 10 Hz at 1 mm/s, where per step, per 0.1 mm and per 0.1 s coincide).
THESIS_QP = 1e-9
THESIS_QM_MM2 = 1.0
