"""Numerical helpers of the experiment scripts (experiments/ is not a package)."""
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
from match_lag import fit_bias  # noqa: E402


def test_fit_bias_recovers_a_lag_a_radial_pull_and_an_offset():
  rng = np.random.default_rng(0)
  h, w = 128, 160
  pts = rng.uniform([0, 0], [w, h], size=(4000, 2))
  flow = rng.normal(size=(4000, 2)) * 6.0
  unit = flow / np.linalg.norm(flow, axis=1, keepdims=True)
  err = -0.2 * unit - 0.003 * (pts - [w / 2, h / 2]) + [0.05, -0.04] + rng.normal(size=(4000, 2)) * 0.5
  f = fit_bias(err, flow, pts, (h, w))
  assert f["n"] == 4000
  np.testing.assert_allclose([f["lag"], f["radial"], f["cx"], f["cy"]], [-0.2, -0.003, 0.05, -0.04],
                             atol=4 * max(f["lag_se"], 0.01))
  assert 4 * f["lag_se"] < 0.1 and f["radial_se"] < 0.001
  # independent errors: no lag, no pull
  g = fit_bias(rng.normal(size=(4000, 2)) * 0.5, flow, pts, (h, w))
  assert abs(g["lag"]) < 4 * g["lag_se"] and abs(g["radial"]) < 4 * g["radial_se"]
