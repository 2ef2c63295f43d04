"""Onset-envelope matching and its sub-hop peak refinement (pandora_data.music.onsets)."""

from __future__ import annotations

import numpy as np
import pytest

from pandora_data.music import onsets

# A peak this far (in steps) from the nearest grid lag: refining toward the wrong neighbour lands
# 2 * 0.3 = 0.6 steps off, far outside the tolerances below.
_OFF_GRID = 0.3


@pytest.mark.parametrize("offset", [_OFF_GRID, -_OFF_GRID])
def test_parabolic_finds_the_vertex_of_a_parabola(offset):
    y = [-(x - offset) ** 2 for x in (-1.0, 0.0, 1.0)]
    assert onsets.parabolic(*y) == pytest.approx(offset)


def test_parabolic_of_a_flat_or_upward_curve_is_zero():
    assert onsets.parabolic(1.0, 1.0, 1.0) == 0.0
    assert onsets.parabolic(1.0, 0.0, 1.0) == 0.0  # a minimum, not a peak


@pytest.mark.parametrize("peak_steps", [7.0 + _OFF_GRID, 7.0 - _OFF_GRID, -12.0 + _OFF_GRID])
def test_best_lag_refines_an_off_grid_peak(peak_steps):
    step = 0.01
    lags = np.arange(-40, 41)
    scores = 1.0 - 0.01 * (lags - peak_steps) ** 2  # a parabola: the refinement is exact
    est = onsets.best_lag(scores, lags, step)
    assert est.lag_s == pytest.approx(peak_steps * step, abs=1e-9)


@pytest.mark.parametrize("shift_hops", [23.35, 23.65, 40.3])
def test_match_envelopes_recovers_a_sub_hop_shift(shift_hops):
    """Two trains of onset bumps, the second shifted by a non-integer number of hops."""
    rng = np.random.default_rng(1)
    n = 1500
    events = np.sort(rng.choice(np.arange(50, n - 100), 40, replace=False)).astype(float)
    t = np.arange(n, dtype=float)
    sigma = 2.0  # hops: wide enough for a smooth peak, narrow enough to separate onsets

    def bumps(at):
        return np.exp(-0.5 * ((t[:, None] - at[None, :]) / sigma) ** 2).sum(axis=1)

    a = bumps(events + shift_hops)  # "audio": the MIDI's onsets, shift_hops later
    b = bumps(events)
    est = onsets.match_envelopes(a, b)
    # The grid lag alone is off by 0.35 hop; the refinement must bring it within 0.1 hop.
    assert est.lag_s == pytest.approx(shift_hops * onsets.HOP_S, abs=0.1 * onsets.HOP_S)
    assert est.confidence > 0.5
