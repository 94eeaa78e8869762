"""The windowed solve's slices of the data the start stage supplies (vilma_opt/refine/api.py):
rests held between profile pairs and instants without floor in view."""

from __future__ import annotations

import numpy as np

from vilma_opt.refine.api import Blind, Rests


def test_rests_window_keeps_the_pairs_of_its_profiles():
    """``pairs[k]`` holds profile k+1 to profile k: profiles lo..hi-1 have the hi-lo-1 pairs
    lo..hi-2, none for a single profile, and keep the rest's sigma."""
    pairs = np.array([True, False, True, True, False, False, True, False, True])  # 10 profiles
    rests = Rests(pairs, sigma_rad=3e-4)
    w = rests.window(2, 6)
    np.testing.assert_array_equal(w.pairs, [True, True, False])
    assert w.sigma_rad == 3e-4
    np.testing.assert_array_equal(rests.window(0, 10).pairs, pairs)
    assert rests.window(4, 5).pairs.size == 0 and rests.window(4, 4).pairs.size == 0


def test_blind_window_keeps_its_instants_ends_included():
    """The windowed solve cuts at profile instants (t_lo = tau[lo], t_hi = tau[hi - 1]): a
    blind instant on either end belongs to the window; the bound and its sigma stay."""
    blind = Blind(np.array([0.0, 0.5, 1.0, 1.5, 2.0]), cos_max=0.1, sigma=0.02)
    w = blind.window(0.5, 1.5)
    np.testing.assert_array_equal(w.t_s, [0.5, 1.0, 1.5])
    assert (w.cos_max, w.sigma) == (0.1, 0.02)
    assert blind.window(2.1, 3.0).t_s.size == 0
