"""The shipped model has learned something: it matches held-out synthetic frames far better
than the same network with fresh random weights (guards against shipping broken weights)."""

import pytest

import ddl_jax
from ddl_jax import evaluation
from ddl_jax.data import synthetic
from ddl_jax.model import init_variables


@pytest.fixture(scope="module")
def heldout_seq(tmp_path_factory):
  # seed 7100: used neither in training (1000-1013) nor in the demo/ablation (5000-5002)
  return synthetic.generate_sequence(
    tmp_path_factory.mktemp("pre") / "s",
    seed=7100,
    frames=4,
    height=128,
    width=160,
    texture_scarcity=0.5,
    num_points=400,
  )


def test_shipped_model_beats_random_weights(heldout_seq):
  model, variables = ddl_jax.load_pretrained()
  random_vars = init_variables(model, seed=123)

  def random_describe(imgs):
    return ddl_jax.describe(model, random_vars, imgs)

  kw = dict(interval=3, max_pairs=3, max_points=150, figures=0)
  shipped = evaluation.pck_task([heldout_seq], ("ddl",), "pretrained", **kw)["ddl"]
  rand = evaluation.pck_task([heldout_seq], ("ddl",), random_describe, **kw)["ddl"]
  assert shipped["correspondences"] == rand["correspondences"] > 100
  print(f"PCK@5 shipped {shipped['pck@5']:.3f}, random weights {rand['pck@5']:.3f}")
  assert shipped["pck@5"] > rand["pck@5"] + 0.1
  assert shipped["pck@10"] > 0.3
