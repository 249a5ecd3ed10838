"""Featuremetric keypoint adjustment (`ddl_jax.sfm.refine`)."""

import numpy as np
import pytest

from ddl_jax.errors import ConfigError
from ddl_jax.sfm.refine import FeatureStore, RefineConf, adjust_keypoints, refine_keypoints

H, W, C = 40, 48, 8


def smooth_maps(shifts, h=H, w=W, c=C, seed=0):
  """Unit maps (N, H, W, C) float64 of one smooth analytic field: map k at p is the field at
  p + shifts[k], so a point p of map 0 lies at p + shifts[0] - shifts[k] in map k."""
  rng = np.random.default_rng(seed)
  freq = rng.uniform(0.06, 0.2, (c, 2)) * rng.choice([-1, 1], (c, 2))
  phase = rng.uniform(0, 2 * np.pi, c)
  ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
  out = []
  for dx, dy in shifts:
    f = np.sin((xs[..., None] + dx) * freq[:, 0] + (ys[..., None] + dy) * freq[:, 1] + phase)
    out.append(f / np.linalg.norm(f, axis=-1, keepdims=True))
  return np.stack(out)


def _points(n, seed=1, margin=8):
  rng = np.random.default_rng(seed)
  return np.stack([rng.integers(margin, W - margin, n), rng.integers(margin, H - margin, n)], 1)


def _chain(n, images):
  """Matches joining keypoint k of every image pair (tracks of len(images) nodes)."""
  rows = [
    np.stack([np.full(n, i), np.arange(n), np.full(n, j), np.arange(n)], 1)
    for i in images
    for j in images
    if i < j
  ]
  return np.concatenate(rows)


@pytest.mark.parametrize("interpolation, tol", [("bilinear", 0.05), ("bicubic", 0.01)])
def test_recovers_a_known_subpixel_shift(interpolation, tol):
  shifts = np.array([(0.0, 0.0), (0.37, -0.61), (-0.78, 0.44)])
  maps = smooth_maps(shifts).astype(np.float32)
  p0 = _points(30).astype(np.float64)
  truth = [p0 + shifts[0] - s for s in shifts]  # float64 ground truth
  kps = [p0] + [np.rint(t) for t in truth[1:]]
  conf = RefineConf(interpolation=interpolation)
  res = adjust_keypoints(maps, kps, _chain(30, [0, 1, 2]), conf)
  assert res.stats["tracks"] == 30 and res.stats["edges"] == 90
  assert res.stats["cost_after"] < 0.1 * res.stats["cost_before"]
  assert [k.shape for k in res.keypoints] == [k.shape for k in kps]
  # equal scores: each track's root is its first observation (image 0), which stays put
  np.testing.assert_array_equal(res.keypoints[0], p0.astype(np.float32))
  for k in (1, 2):
    before = np.abs(kps[k] - truth[k]).max()
    after = np.abs(res.keypoints[k] - truth[k]).max()
    assert before > 0.3 and after < tol, (k, before, after)


def test_max_shift_is_respected_and_moves_towards_the_truth():
  shifts = np.array([(0.0, 0.0), (2.6, -1.9)])
  maps = smooth_maps(shifts).astype(np.float32)
  p0 = _points(20).astype(np.float64)
  truth = p0 - shifts[1]
  out = refine_keypoints(maps, [p0, p0], _chain(20, [0, 1]), RefineConf(max_shift=1.0))
  moved = np.linalg.norm(out[1] - p0, axis=1)
  assert moved.max() <= 1.0 + 1e-5 and moved.min() > 0.99
  dist = np.linalg.norm(out[1] - truth, axis=1)
  np.testing.assert_allclose(dist, np.linalg.norm(truth - p0, axis=1) - 1.0, atol=0.05)


def test_one_edge_empty_input_and_unmatched_keypoints():
  shifts = np.array([(0.0, 0.0), (0.4, 0.3), (0.0, 0.0)])
  maps = smooth_maps(shifts).astype(np.float32)
  kps = [np.array([[20.0, 20.0], [5.0, 5.0]]), np.array([[20.0, 20.0]]), np.zeros((0, 2))]
  res = adjust_keypoints(maps, kps, np.array([[0, 0, 1, 0]]), RefineConf())
  assert res.stats["nodes"] == 2 and res.stats["edges"] == 1 and res.stats["tracks"] == 1
  np.testing.assert_allclose(res.keypoints[1][0], [19.6, 19.7], atol=0.05)
  np.testing.assert_array_equal(res.keypoints[0], kps[0])  # the root, and an unmatched point
  assert res.keypoints[2].shape == (0, 2) and res.keypoints[2].dtype == np.float32
  for matches in (np.zeros((0, 4), np.int64), []):
    empty = adjust_keypoints(maps, kps, matches)
    assert empty.stats["nodes"] == 0
    for a, b in zip(empty.keypoints, kps):
      np.testing.assert_array_equal(a, b)


def test_chunks_and_feature_inputs_give_the_same_result():
  shifts = np.array([(0.0, 0.0), (0.37, -0.61), (-0.78, 0.44)])
  maps = smooth_maps(shifts).astype(np.float32)
  p0 = _points(12).astype(np.float64)
  kps = [np.rint(p0 + shifts[0] - s) for s in shifts]
  matches = _chain(12, [0, 1, 2])
  whole = adjust_keypoints(maps, kps, matches)
  small = RefineConf(chunk_nodes=8, chunk_edges=8)  # two 3-node tracks per chunk
  chunked = adjust_keypoints(list(maps), kps, matches, small)
  called = adjust_keypoints(lambda i: maps[i], kps, matches, small)
  assert whole.stats["chunks"] == 1 and chunked.stats["chunks"] == 6
  for a, b, c in zip(whole.keypoints, chunked.keypoints, called.keypoints):
    np.testing.assert_allclose(a, b, atol=1e-4)
    np.testing.assert_array_equal(b, c)
  # a track larger than half a chunk is cut into pieces, each with its own fixed root
  cut = adjust_keypoints(maps, kps, matches, RefineConf(chunk_nodes=4, chunk_edges=8))
  assert cut.stats["tracks"] == 24 and cut.stats["edges"] == 12
  assert adjust_keypoints(maps, [], np.zeros((0, 4), int)).keypoints == []
  # maps kept as they come (any order), reduced to principal directions like an array's
  pca = RefineConf(channels=4)
  store = FeatureStore(3, pca)
  for i in (2, 0, 1, 0):
    store.add(i, maps[i])
  assert store.maps().shape == (3, H, W, 4)
  a = adjust_keypoints(store, kps, matches, pca).keypoints
  b = adjust_keypoints(maps, kps, matches, pca).keypoints
  for x, y in zip(a, b):
    np.testing.assert_allclose(x, y, atol=1e-4)
  with pytest.raises(ValueError, match="FeatureStore of other"):
    adjust_keypoints(store, kps, matches)
  half = FeatureStore(2)
  half.add(0, maps[0])
  with pytest.raises(ValueError, match=r"no map of images \[1\]"):
    adjust_keypoints(half, kps[:2], matches[:12])


def test_bad_input_gives_clear_errors():
  maps = np.zeros((2, H, W, C), np.float32)
  kps = [np.array([[3.0, 4.0]]), np.array([[5.0, 6.0]])]
  m = np.array([[0, 0, 1, 0]])
  cases = [
    ((maps[0], kps, m), "features must be"),
    ((maps[:1], kps, m), "features has 1 maps for 2"),
    ((maps, kps[0], m), "keypoints must be a list"),
    ((maps, [kps[0], np.zeros((1, 3))], m), r"keypoints\[1\] must be \(K, 2\)"),
    ((maps, [kps[0], np.array([[np.nan, 1.0]])], m), r"keypoints\[1\] contains NaN"),
    ((maps, [kps[0], np.array([[W + 1.0, 1.0]])], m), r"keypoints\[1\] has points outside"),
    ((maps, kps, m[:, :3]), r"matches must be \(M, 4\)"),
    ((maps, kps, m.astype(float)), r"matches must be \(M, 4\) integer"),
    ((maps, kps, np.array([[0, 0, 2, 0]])), "image index is outside"),
    ((maps, kps, np.array([[0, 0, 1, 1]])), "keypoint index is outside"),
    ((maps, kps, np.array([[1, 0, 1, 0]])), "image_i == image_j"),
  ]
  for args, message in cases:
    with pytest.raises(ValueError, match=message):
      adjust_keypoints(*args)
  with pytest.raises(ValueError, match=r"scores must be \(1,\)"):
    adjust_keypoints(maps, kps, m, scores=[1.0, 2.0])
  with pytest.raises(ValueError, match=r"features\[1\] must be an \(H, W, C\) map like the first"):
    adjust_keypoints(lambda i: maps[i][: H - i], kps, m)
  for field, value in [("max_shift", 0), ("strategy", "x"), ("patch", 0), ("channels", 0.5)]:
    with pytest.raises(ConfigError, match=f"refine.{field} must be"):
      RefineConf(**{field: value})
  with pytest.raises(ConfigError, match="conf must be a RefineConf"):
    adjust_keypoints(maps, kps, m, conf={"max_shift": 1.0})


def _gt_at(field, valid, p):
  """Ground truth (M, 2) at points p bilinearly, and where defined (all 4 pixels valid)."""
  h, w = valid.shape
  x0 = np.clip(np.floor(p[:, 0]).astype(int), 0, w - 2)
  y0 = np.clip(np.floor(p[:, 1]).astype(int), 0, h - 2)
  fx, fy = (p[:, 0] - x0)[:, None], (p[:, 1] - y0)[:, None]
  ok = valid[y0, x0] & valid[y0, x0 + 1] & valid[y0 + 1, x0] & valid[y0 + 1, x0 + 1]
  top = (1 - fx) * field[y0, x0] + fx * field[y0, x0 + 1]
  return (1 - fy) * top + fy * ((1 - fx) * field[y0 + 1, x0] + fx * field[y0 + 1, x0 + 1]), ok


def test_refined_dense_matches_are_closer_to_the_ground_truth(tmp_path):
  import ddl_jax
  from ddl_jax.data import synthetic
  from ddl_jax.sequences import list_images, load_image

  seq = synthetic.generate_sequence(
    tmp_path / "s", seed=6010, frames=4, height=64, width=80, num_points=20
  )
  model, variables = ddl_jax.load("pretrained")
  images = np.stack([load_image(seq, n) for n in list_images(seq)])
  maps = np.asarray(ddl_jax.describe(model, variables, images))
  ys, xs = np.mgrid[6:58:4, 6:74:4]
  src = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.int32)
  pairs = [(i, j) for i in range(4) for j in range(4) if i != j and abs(i - j) <= 2]
  points = {k: [src] for k in range(4)}  # every point occurrence per image, then merged
  raw = []
  for i, j in pairs:
    out = ddl_jax.dense_match(maps[i], maps[j], src)
    ok = out["valid"]
    raw.append((i, j, len(points[i]), len(points[j]), out["score"][ok]))
    points[i].append(src[ok])
    points[j].append(out["points_b"][ok])
  kps, index = [], []
  for k in range(4):  # one keypoint per pixel
    allp = np.concatenate(points[k])
    uniq, inv = np.unique(allp[:, 1] * 80 + allp[:, 0], return_inverse=True)
    kps.append(np.stack([uniq % 80, uniq // 80], 1).astype(np.float64))
    index.append(np.split(inv.reshape(-1), np.cumsum([len(p) for p in points[k]])[:-1]))
  matches = np.concatenate(
    [
      np.stack([np.full(len(s), i), index[i][a], np.full(len(s), j), index[j][b]], 1)
      for i, j, a, b, s in raw
    ]
  )
  scores = np.concatenate([r[4] for r in raw])
  refined = refine_keypoints(maps, kps, matches, RefineConf(), scores)
  for k in range(4):
    assert np.linalg.norm(refined[k] - kps[k], axis=1).max() <= RefineConf().max_shift + 1e-5

  def errors(points):
    err = []
    for i, j in pairs:
      sel = (matches[:, 0] == i) & (matches[:, 2] == j)
      pa, pb = points[i][matches[sel, 1]], points[j][matches[sel, 3]]
      tab, oka = _gt_at(*synthetic.dense_correspondences(seq, i, j), pa)
      tba, okb = _gt_at(*synthetic.dense_correspondences(seq, j, i), pb)
      e = 0.5 * (np.linalg.norm(tab - pb, axis=1) + np.linalg.norm(tba - pa, axis=1))
      err.append(np.where(oka & okb, e, np.nan))
    return np.concatenate(err)

  before, after = errors(kps), errors([np.asarray(k, np.float64) for k in refined])
  ok = np.isfinite(before) & np.isfinite(after)
  assert ok.sum() > 300
  before, after = before[ok], after[ok]
  print(
    f"mean {before.mean():.3f} -> {after.mean():.3f} px, median {np.median(before):.3f} -> "
    f"{np.median(after):.3f} px over {ok.sum()} matches"
  )
  assert after.mean() < 0.95 * before.mean()
  assert np.median(after) < 0.9 * np.median(before)


def test_large_components_are_cut_into_connected_pieces_that_keep_most_edges():
  """split_components on a 40x40 lattice (one component, like dense matches merged per pixel)
  with its nodes numbered at random, plus a small 3-node chain: pieces of at most 64 connected
  nodes that keep most lattice edges (cutting in node order keeps few), the chain untouched."""
  from scipy.sparse import coo_matrix
  from scipy.sparse.csgraph import connected_components

  from ddl_jax.sfm.refine_graph import split_components

  n = 40
  idx = np.random.default_rng(0).permutation(n * n).reshape(n, n)
  ea = np.r_[idx[:, :-1].ravel(), idx[:-1, :].ravel(), n * n, n * n + 1]
  eb = np.r_[idx[:, 1:].ravel(), idx[1:, :].ravel(), n * n + 1, n * n + 2]
  track = np.r_[np.zeros(n * n, np.int64), np.ones(3, np.int64)]
  label = split_components(ea, eb, track, 64)
  sizes = np.bincount(label)
  assert sizes.max() <= 64 and sizes.sum() == n * n + 3
  assert len(set(label[n * n :])) == 1 and not set(label[n * n :]) & set(label[: n * n])
  for k in np.unique(label):  # every piece is connected
    nodes = np.flatnonzero(label == k)
    inside = np.isin(ea, nodes) & np.isin(eb, nodes)
    remap = {v: i for i, v in enumerate(nodes)}
    m = len(nodes)
    rows = [remap[v] for v in ea[inside]]
    cols = [remap[v] for v in eb[inside]]
    graph = coo_matrix((np.ones(len(rows)), (rows, cols)), (m, m))
    assert connected_components(graph, directed=False)[0] == 1, k
  kept = (label[ea] == label[eb]).mean()
  naive = (np.arange(n * n + 3)[ea] // 64 == np.arange(n * n + 3)[eb] // 64).mean()
  assert kept > 0.7 and naive < 0.2, (kept, naive)
  np.testing.assert_array_equal(label, split_components(ea, eb, track, 64))
