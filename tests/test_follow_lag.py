"""follow_lag (vectorised) against its definition written out row by row."""

import numpy as np
import pytest

from needlenav.estimation.needles.spbn.ekf import follow_lag


def lag_by_definition(clock, lengths):
    """For each row k: the first clock value at which the running front depth reached the
    rear's depth (linear between rows, searching rows 0..k), subtracted from clock[k]."""
    t = np.asarray(clock, dtype=float)
    front = np.maximum.accumulate(lengths.max(axis=1))
    rear = lengths.min(axis=1)
    out = np.zeros(len(t))
    for k in range(len(t)):
        j = int(np.searchsorted(front[:k + 1], rear[k], side="left"))
        if j == 0:
            tstar = t[0]
        elif j > k:
            tstar = t[k]
        else:
            f0, f1 = front[j - 1], front[j]
            w = 0.0 if f1 <= f0 else (rear[k] - f0) / (f1 - f0)
            tstar = t[j - 1] + w * (t[j] - t[j - 1])
        out[k] = max(t[k] - tstar, 0.0)
    return out


@pytest.mark.parametrize("n_segments", [2, 4])
def test_vectorised_lag_equals_the_definition_on_random_insertions(n_segments):
    rng = np.random.default_rng(7)
    for _ in range(100):
        T = int(rng.integers(2, 150))
        rear = np.cumsum(rng.uniform(0, 1, T) * (rng.uniform(0, 1, T) > 0.2))  # pauses included
        lengths = rear[:, None] + np.abs(rng.normal(0, 4, (T, n_segments)))
        lengths[:, int(rng.integers(n_segments))] = rear
        for clock in (lengths.min(axis=1), np.arange(T) * 0.1):
            np.testing.assert_allclose(follow_lag(clock, lengths), lag_by_definition(clock, lengths), atol=1e-12)


def test_aligned_segments_have_no_lag_and_a_lead_gives_its_length():
    rear = np.linspace(0, 50, 501)
    aligned = np.column_stack([rear, rear])
    assert np.all(follow_lag(rear, aligned) == 0)
    led = np.column_stack([rear + 5.0, rear])  # segment 1 leads by 5 mm throughout
    lag = follow_lag(rear, led)
    assert np.allclose(lag[rear >= 5.0], 5.0)
