"""Domains of the synthetic generator (`ddl_jax.data.synthetic.domain`, `--domain NAME`)."""

import json

import cv2
import numpy as np
import pytest

from ddl_jax.data import synthetic as syn


def _frames(seq):
  return np.stack(
    [cv2.imread(str(p))[..., ::-1] for p in sorted((seq / "images").iterdir())]
  ).astype(np.float64)


def test_named_domain_changes_the_rendering(tmp_path):
  kw = dict(seed=6006, frames=3, height=48, width=64, num_points=20)
  default = syn.generate_sequence(tmp_path / "default", **kw)
  shifted = tmp_path / "stained"
  assert syn.main(["--out", str(shifted), "--domain", "stained"] + [
    f"--{k.replace('_', '-')}={v}" for k, v in kw.items()
  ]) == 0  # fmt: skip
  meta = json.loads((shifted / "meta.json").read_text())
  dom = syn.DOMAINS["stained"]
  assert meta["domain"] == "stained" and meta["fov_deg"] == dom.fov_deg
  assert meta["speed"] == dom.speed and meta["appearance"] == dom.appearance.to_dict()
  assert json.loads((default / "meta.json").read_text())["domain"] == "default"
  mask = cv2.imread(str(default / "mask.png"), cv2.IMREAD_GRAYSCALE) > 0
  a, b = _frames(default)[:, mask], _frames(shifted)[:, mask]  # (N, M, 3)
  assert a[..., 0].mean() > a[..., 2].mean() + 20  # pink tissue
  assert b[..., 2].mean() > b[..., 0].mean() + 5  # stained: blue over red
  assert np.abs(a - b).mean() > 20
  k_a = np.load(default / "ground_truth.npz")["K"]
  k_b = np.load(shifted / "ground_truth.npz")["K"]
  assert k_b[0, 0] < 0.8 * k_a[0, 0]  # a wider field of view


def test_appearance_parameters():
  scene, _, _ = syn.build_scene(6007, 4, texture_scarcity=0.3)
  p = np.random.default_rng(0).uniform(-1, 1, (500, 3)) + np.array([0, 0, 4.0])
  base, wet = syn.tissue_albedo(scene, p)
  same = syn.build_scene(6007, 4, texture_scarcity=0.3, appearance=syn.Appearance())[0]
  np.testing.assert_array_equal(syn.tissue_albedo(same, p)[0], base)  # defaults: unchanged
  for change in (
    dict(palette=((0.3, 0.3, 0.7), (0.5, 0.6, 0.8), (0.3, 0.1, 0.4))),
    dict(texture_scale=2.0),
    dict(vessel_density=2.5, vessel_contrast=2.0),
  ):
    other = syn.build_scene(6007, 4, 0.3, appearance=syn.Appearance(**change))[0]
    assert np.abs(syn.tissue_albedo(other, p)[0] - base).mean() > 1e-3, change
  n = np.tile([0.0, 0.0, -1.0], (len(p), 1))
  view, dist = n.copy(), np.full(len(p), 1.5)
  lit = syn.shade(scene, p, n, view, dist)
  shiny = syn.build_scene(6007, 4, 0.3, appearance=syn.Appearance(specular=3.0))[0]
  assert (syn.shade(shiny, p, n, view, dist) >= lit - 1e-12).all()
  assert syn.shade(shiny, p, n, view, dist).sum() > lit.sum()
  with pytest.raises(ValueError, match="unknown domain"):
    syn.get_domain("nope")
  with pytest.raises(ValueError, match="texture_scale"):
    syn.Appearance(texture_scale=0)
