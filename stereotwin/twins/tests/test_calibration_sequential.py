"""The calibration's sequential averaging and monotone shortcut (issue 12, item 3)."""

import numpy as np
import pytest

from stereotwin.twins.calibration import _implied_by, _probe_midpoint, calibrate_packing
from stereotwin.twins.closing import close_packing
from stereotwin.twins.virtual_views import HullNoise, judge_step, secant_slope

from .conftest import EllipsoidHullModel


class _FakeHulls:
    """gamma_O of hull k at delta: a falling line plus a fixed per-hull offset."""

    def __init__(self, offsets, slope=-0.02, at_zero=1.10):
        self.offsets, self.slope, self.at_zero = offsets, slope, at_zero
        self.calls = []

    def gammas(self, k, delta_nm):
        self.calls.append((k, delta_nm))
        g = self.at_zero + self.slope * delta_nm + self.offsets[k]
        return [g, g, g], [None, None, None]


def test_a_clear_step_stops_at_min_hulls_and_a_close_one_at_the_cap():
    hulls = _FakeHulls([0.004, -0.004, 0.002, -0.002, 0.0, 0.001])
    far = judge_step(hulls, 10.0, 1.05, HullNoise(), min_hulls=2, max_hulls=6,
                     slope_per_nm=None, tolerance_nm=0.05)
    assert far["n_hulls_used"] == 2 and far["stopped_by"] == "side_clear"
    near = judge_step(hulls, 2.5, 1.05, HullNoise(), min_hulls=2, max_hulls=6,
                      slope_per_nm=None, tolerance_nm=0.05)
    assert near["n_hulls_used"] == 6 and near["stopped_by"] == "cap"
    assert len(near["gammas"]) == 18 and near["gamma_simulated"] == pytest.approx(1.05 + 1e-3 / 6)
    # a known slope: SE <= |slope| tolerance stops before the cap
    precise = judge_step(hulls, 2.5, 1.05, HullNoise(), min_hulls=2, max_hulls=6,
                         slope_per_nm=-0.02, tolerance_nm=0.5)
    assert precise["stopped_by"] == "precise" and precise["n_hulls_used"] < 6


def test_pooled_noise_and_secant():
    noise = HullNoise()
    noise.add([1.0, 1.2])
    assert noise.sd([2.0, 2.2]) == pytest.approx(np.sqrt(0.04 / 2))  # pooled: 2 df
    assert np.isnan(HullNoise().sd([1.0]))
    # the secant uses the hulls both steps share
    assert secant_slope({1.0: [1.10, 1.20], 2.0: [1.08, 1.18, 5.0]}, 1.4) == pytest.approx(-0.02)
    assert secant_slope({1.0: [1.1]}, 1.0) is None


def test_probe_is_a_bisection_midpoint_and_implies_only_the_far_side():
    assert _probe_midpoint(0.0, 20.0, 0.051, 3.2) == 2.5
    assert _probe_midpoint(0.0, 20.0, 0.051, 20.0) is None  # the first midpoint itself
    lo, hi, seen = 0.3, 7.7, []
    while hi - lo > 0.05:
        seen.append(0.5 * (lo + hi))
        hi = seen[-1]
    assert _probe_midpoint(0.3, 7.7, 0.05, 1.0) in seen
    judged = {2.5: {"gamma_simulated": 1.04}}  # too smooth already at 2.5
    assert _implied_by(judged, 10.0, 1.05) == 2.5 and _implied_by(judged, 1.25, 1.05) is None
    judged = {2.5: {"gamma_simulated": 1.06}}  # too rough at 2.5
    assert _implied_by(judged, 1.25, 1.05) == 2.5 and _implied_by(judged, 5.0, 1.05) is None


def test_shortcut_skips_the_large_steps_with_the_same_bracket():
    rng = np.random.default_rng(3)
    centres = rng.uniform(-2.0, 2.0, (25, 3))
    closed, _ = close_packing(centres, 1.6, 0.3, voxel_size_nm=0.1)
    masks = [(closed.any(axis=a), 0.1) for a in range(3)]
    kw = dict(n_hulls=2, min_hulls=2, n_axes=3, seed=0, voxel_size_nm=0.1, max_iterations=50,
              delta_range_nm=(0.0, 6.4), tolerance_nm=0.4)
    model = EllipsoidHullModel(3.0, 0.1)
    plain = calibrate_packing(model, masks, monotone_shortcut=False, **kw)
    fast = calibrate_packing(model, masks, probe_nm=1.0, **kw)
    steps = [e for e in fast.bisection_trace if isinstance(e["step"], int)]
    implied = [e["delta_nm"] for e in steps if e["implied_by_nm"] is not None]
    assert fast.delta_nm == plain.delta_nm
    assert len(steps) == len(plain.bisection_trace) == 4
    assert plain.delta_nm < 0.8  # so the probe (0.8 nm, too smooth) decides 3.2 and 1.6 nm
    assert implied == [3.2, 1.6] and fast.n_closings == plain.n_closings - 4
    assert fast.n_hulls_packed == 2 and fast.min_hulls == 2
