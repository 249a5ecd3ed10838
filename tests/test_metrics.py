"""PCK and flow metrics against independent formulas."""

import numpy as np

from ddl_jax import metrics


def test_pck_against_loop():
  rng = np.random.default_rng(0)
  gt = rng.uniform(0, 100, (50, 2))
  pred = gt + rng.normal(0, 8, (50, 2))
  valid = rng.random(50) > 0.2
  got = metrics.pck(pred, gt, valid)
  for t in (5, 10, 20):
    n_ok = sum(1 for p, g, v in zip(pred, gt, valid) if v and np.hypot(*(p - g)) < t)
    assert abs(got[f"pck@{t}"] - n_ok / valid.sum()) < 1e-6
  # strictly below: a distance of exactly 5 is not correct at 5 px
  assert metrics.pck(np.array([[5.0, 0.0]]), np.zeros((1, 2)))["pck@5"] == 0.0
  assert np.isnan(metrics.pck(pred, gt, np.zeros(50, bool))["pck@5"])


def test_flow_metrics_definitions():
  gt = np.zeros((4, 2))
  pred = np.array([[0, 0], [3, 4], [20, 0], [1, 1]], float)
  putative = np.array([True, True, True, False])
  gt_valid = np.array([True, True, True, True])
  m = metrics.flow_metrics(pred, putative, gt, gt_valid, inlier_threshold=10)
  assert m == {"putative_match_ratio": 0.75, "precision": 2 / 3, "matching_score": 0.5}
  # pixels without ground truth are not features and cannot be putative
  m2 = metrics.flow_metrics(pred, putative, gt, np.array([True, True, False, False]))
  assert m2 == {"putative_match_ratio": 1.0, "precision": 1.0, "matching_score": 1.0}
