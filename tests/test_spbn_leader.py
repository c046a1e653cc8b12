"""The follow-the-leader coupling's leader is sign(delta_t) = sign(delta - eps psi) of the state
(eq. 4.5), not the encoders' l1 >= l2."""

import math

import numpy as np

from needlenav.estimation.needles.spbn import model as sm
from needlenav.estimation.needles.spbn.adapter import SpbnAdapter
from needlenav.estimation.needles.spbn.ekf import _run
from needlenav.estimation.needles.spbn.simulate import simulate_spbn

EPS = sm.epsilon(1.25)


def _state(delta, psi, phi_a=0.0, phi_b=0.0, dphi_a=0.0, dphi_b=0.0):
    x = np.zeros(sm.N_STATES)
    x[sm.IDELTA], x[sm.IPSI], x[sm.IK1] = delta, psi, 1.85e-4
    x[sm.IPHI_A], x[sm.IPHI_A + 1] = phi_a, dphi_a
    x[sm.IPHI_B], x[sm.IPHI_B + 1] = phi_b, dphi_b
    return x


def test_leader_is_the_sign_of_the_tip_offset():
    assert sm.leads_a(_state(0.2, 0.0), EPS)
    assert not sm.leads_a(_state(-0.2, 0.0), EPS)
    # l1 > l2 (delta > 0) but the bent needle's tip offset delta - eps psi is negative: B leads
    x = _state(0.2, 0.5)
    assert 0.2 - EPS * 0.5 < 0 and not sm.leads_a(x, EPS)
    assert sm.leads_a(_state(-0.2, -0.5), EPS)


def _couple_once(x0, lead_a_encoder, tau, from_state):
    """One row of the compiled loop with no sensor sample: only the coupling update acts."""
    P0 = np.diag(np.full(sm.N_STATES, 1e-2))
    xs, stds, d2s = np.empty((1, sm.N_STATES)), np.empty((1, 2)), np.empty(1)
    zero = np.zeros(1)
    _run(x0, P0, np.eye(sm.N_STATES) * 1e-9, np.eye(6), zero, zero, zero, np.zeros((1, 6)),
         np.zeros((1, 6), dtype=np.bool_), EPS, np.zeros((2, 3)), 0.0, np.array([lead_a_encoder]),
         np.array([tau]), math.radians(0.01) ** 2, from_state, xs, stds, d2s)
    return xs[0]


def test_ekf_coupling_ties_the_segment_sign_delta_t_names():
    # encoders say A leads (l1 >= l2); the state's delta_t < 0 says B leads
    x0 = _state(0.2, 0.5, phi_a=0.1, phi_b=0.0, dphi_a=0.0, dphi_b=0.05)
    tau = 1.0
    x = _couple_once(x0, True, tau, True)
    # B leads: the rear A has B's torsion of tau mm ago, phi_A = phi_B - tau dphi_B; the
    # pseudo-measurement involves the leader's rate only (P0 diagonal: A's rate is untouched)
    assert abs(x[sm.IPHI_A] - x[sm.IPHI_B] + tau * x[sm.IPHI_B + 1]) < 1e-4
    assert x[sm.IPHI_A + 1] == x0[sm.IPHI_A + 1] and abs(x[sm.IPHI_B + 1] - x0[sm.IPHI_B + 1]) > 1e-3
    old = _couple_once(x0, True, tau, False)  # the encoder rule: A leads
    assert abs(old[sm.IPHI_B] - old[sm.IPHI_A] + tau * old[sm.IPHI_A + 1]) < 1e-4
    assert old[sm.IPHI_B + 1] == x0[sm.IPHI_B + 1] and abs(old[sm.IPHI_A + 1] - x0[sm.IPHI_A + 1]) > 1e-3


def test_sequential_filters_take_the_leader_from_the_estimate():
    sim = simulate_spbn("p1", 0.07, 0, length_mm=15.0)  # delta > 0 throughout: encoders say A
    k = 120
    x = _state(0.2, 0.5)
    for leader, rear, lead in (("state", sm.IPHI_A, sm.IPHI_B), ("encoder", sm.IPHI_B, sm.IPHI_A)):
        ad = SpbnAdapter(sim.params, leader=leader)
        ad.prepare(sim.log)
        assert ad.lead_a[k]
        G, _ = ad.coupling(k, x)
        assert G[rear] == 1.0 and G[lead] == -1.0 and G[lead + 1] == ad.tau[k]
