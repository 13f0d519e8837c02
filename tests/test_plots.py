"""Plot helpers."""
from __future__ import annotations

import numpy as np

from adapt_jax.plots import _interp_linear


def test_the_time_axis_extends_linearly_past_the_data():
    steps, secs = np.array([500.0, 1000.0, 2000.0]), np.array([600.0, 1000.0, 1500.0])
    got = _interp_linear(np.array([0.0, 500.0, 1500.0, 2000.0, 3000.0]), steps, secs)
    # before: the first segment's 0.8 s/step; inside: np.interp; after: the last one's 0.5 s/step
    np.testing.assert_allclose(got, [200.0, 600.0, 1250.0, 1500.0, 2000.0])
    back = _interp_linear(got, secs, steps)  # the inverse the axis uses
    np.testing.assert_allclose(back, [0.0, 500.0, 1500.0, 2000.0, 3000.0])
