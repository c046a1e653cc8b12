"""Defaults of the four-segment needle's filters, shared with its simulator (which writes
``Qp`` into the ``params.toml`` it makes) — the reasons are in :mod:`.ekf`'s docstring.

State order as :mod:`.model` (4.33): x, y, z, theta, psi, phi_1..4, delta_V, delta_H,
delta_t1..4, then (when on) the common torsion rate omega.
"""

from __future__ import annotations

import math

import numpy as np

from .model import IDV

#: process variances (mm^2, rad^2) per 0.1 mm of insertion (ADVANCE_REF_MM; one sample of the
#: thesis's protocol), set from the physics (module docstring of :mod:`.ekf`):
#: x, y, z: 0.1 um — the Euler step's error kappa dl^2 / 2 is ~2e-5 mm per 0.1 mm;
#: theta, psi: 3e-5 rad — a 10 % error of k at kappa = 3e-3 /mm over 0.1 mm;
#: phi: 0.1 deg — about twice the largest torsion change per 0.1 mm that (4.41) allows
#: (0.055 deg); delta_V/H: encoder 0.01 mm; delta_t: 0.03 mm of unmodelled compression.
_PHI_STEP = math.radians(0.1)
DEFAULT_QP = np.array([1e-8, 1e-8, 1e-8, 1e-9, 1e-9,
                       _PHI_STEP ** 2, _PHI_STEP ** 2, _PHI_STEP ** 2, _PHI_STEP ** 2,
                       1e-4, 1e-4, 1e-3, 1e-3, 1e-3, 1e-3])
#: sensor noise variance per axis, mm^2 (``[filter] Qm_mm2``)
DEFAULT_QM_MM2 = 0.08
#: initial covariance: the contract fixes the rear tip's pose at the first row (tight);
#: torsion unknown (45 deg); offsets from the encoders.
DEFAULT_P0 = np.array([1e-6, 1e-6, 1e-6, 1e-8, 1e-8,
                       math.radians(45.0) ** 2, math.radians(45.0) ** 2,
                       math.radians(45.0) ** 2, math.radians(45.0) ** 2,
                       1e-4, 1e-4, 1e-3, 1e-3, 1e-3, 1e-3])
#: spread of the four initial rolls around their common value (common-mode prior)
DIFFERENTIAL_ROLL_STD = math.radians(3.0)
#: share of the torsion random walk common to the four segments (follow-the-leader)
COMMON_FRACTION = 0.9
#: the Qp variances of the pose, torsion and rate states are per this much of the rear's
#: advance (one sample of the thesis's protocol, 1 mm/s at 10 Hz) and scale with it, so
#: another sample rate or speed gets the same noise per mm of insertion; the offsets'
#: variances (reset from the encoders every row) are per row.
ADVANCE_REF_MM = 0.1
SCALED_STATES = tuple(range(IDV))             # x, y, z, theta, psi, phi_1..4 (+ omega)

#: common torsion-rate state omega (rad per mm of depth): (4.41) caps |omega| at
#: 0.55 deg/mm; its random walk can cover that whole range within one insertion
#: (0.55 / sqrt(1000 samples) = 0.018 deg/mm per sample)
RATE_P0 = math.radians(0.55) ** 2
RATE_QP = math.radians(0.018) ** 2

#: the thesis's four-segment filter (§4.3.2, in-gel, the only settings the thesis gives for
#: it — there is no four-segment simulation study and no table): "Q_p = 1 10^-2 and
#: Q_m = 1 mm^2", one Qp for all 15 states of (4.33) in the filter's units; applied per
#: sample of the log (at 10 Hz and 1 mm/s our per-0.1-mm scaling of the pose and torsion
#: states is exactly per sample; the thesis sampled at 2 Hz in gel and does not say how Qp
#: would change with the rate).
THESIS_QP = 1e-2
THESIS_QM_MM2 = 1.0

#: the steering coefficient on line (``estimate_k``): the state is ln k (dimensionless: its
#: variance is the relative variance (sigma_k / k)^2, and k stays > 0). Prior std 0.5 on ln k:
#: the closed loop's truth is off by up to ×0.6..×1.4 (CONTRACTS §6, severe) and the bench's
#: mismatch table tries ×0.5 and ×2 (ln 2 = 0.69, 1.4 prior std), all inside 2 std.
LOGK_P0 = 0.5 ** 2
#: its random walk per 0.1 mm of the rear's advance (scaled like the pose's, SCALED_STATES):
#: std 0.008 per 0.1 mm, i.e. 0.025 per mm — about the steepest change of ln k per mm of the
#: closed loop's nominal preset (curvature ±15 % over a 50 mm period: 0.15 x 2 pi / 50 =
#: 0.019 per mm), so the walk can follow tissue that steers differently with depth. Measured
#: (docs/estimation_online.md): 4e-6 .. 4e-4 all learn a constant k×0.5..×2; larger values
#: follow curvature-with-depth better and cost a little roll accuracy without mismatch
#: (helix roll p95 2.34 deg with k fixed, 2.37 / 2.48 / 2.58 deg at 4e-6 / 6.4e-5 / 1.6e-4).
LOGK_QP = 0.008 ** 2
