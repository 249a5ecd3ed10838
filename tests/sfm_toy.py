"""Test helpers of the SfM pipeline: a tiny, fully known scene, an oracle descriptor and a
numpy reference of the dense matcher.

The scene is the inside of a textured box (4 walls + back wall) seen by a pinhole camera
moving sideways while looking at the back wall. Every pixel hits a surface, so depth is
dense; the texture is multi-scale smoothed noise, so DoG/SIFT find features. The folder
layout follows docs/CONVENTIONS.md (images/, mask.png, depth/*.npy, ground_truth.npz,
sparse/0, meta.json).

`oracle_describe_fn(seq_dir)` returns a `describe_fn` whose descriptors are unit-norm
sinusoidal codes of the ground-truth world point seen at each pixel, so plain
nearest-neighbour dense matching of them gives ground-truth correspondences.

`numpy_dense_match(_batched)`: the cycle-consistent dense matcher in numpy, with the API of
`ddl_jax.dense_match(_batched)` (a reference for it, and a matcher without jax).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np

TOY_FORMAT_VERSION = 1

# Box interior: planes n . X = d with inward normals n (camera is inside the box).
_PLANES = (
  (np.array([0.0, 0.0, -1.0]), -5.0),  # back wall z = 5
  (np.array([1.0, 0.0, 0.0]), -2.5),  # left wall x = -2.5
  (np.array([-1.0, 0.0, 0.0]), -2.5),  # right wall x = 2.5
  (np.array([0.0, 1.0, 0.0]), -1.8),  # ceiling y = -1.8
  (np.array([0.0, -1.0, 0.0]), -1.8),  # floor y = 1.8
)


def _texture(rng: np.random.Generator, size: int = 512) -> np.ndarray:
  """Multi-scale smoothed colour noise in [0, 255], shape (size, size, 3) float32."""
  tex = np.zeros((size, size, 3), np.float32)
  for sigma, weight in ((12.0, 1.0), (5.0, 0.8), (2.0, 0.5)):
    noise = rng.standard_normal((size, size, 3)).astype(np.float32)
    noise = cv2.GaussianBlur(noise, (0, 0), sigma, borderType=cv2.BORDER_REFLECT)
    tex += weight * noise / (noise.std() + 1e-8)
  tex -= tex.min()
  tex *= 255.0 / tex.max()
  return tex


def _look_at(centre: np.ndarray, target: np.ndarray) -> np.ndarray:
  """cam_from_world (3, 4) for a camera at `centre` (3,) looking at `target` (3,), y down."""
  z = target - centre
  z /= np.linalg.norm(z)
  x = np.cross(np.array([0.0, 1.0, 0.0]), z)
  x /= np.linalg.norm(x)
  y = np.cross(z, x)
  rot = np.stack([x, y, z])  # rows: camera axes in world
  return np.concatenate([rot, -rot @ centre[:, None]], axis=1)


def toy_poses(frames: int) -> np.ndarray:
  """Camera trajectory: sideways sweep with a little forward motion, (frames, 3, 4)."""
  s = np.linspace(-1.0, 1.0, frames)
  poses = []
  for t in s:
    centre = np.array([0.9 * t, 0.45 * np.sin(2.5 * t), 0.6 * (1.0 - t * t)])
    target = np.array([0.3 * t, 0.1, 5.0])
    poses.append(_look_at(centre, target))
  return np.stack(poses)


def render_world_points(K: np.ndarray, cam_from_world: np.ndarray, height: int, width: int):
  """Ray-cast the box. Returns (world_xyz (H,W,3) float64, depth (H,W) float32, plane (H,W) int)."""
  xs, ys = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
  pix = np.stack([xs, ys, np.ones_like(xs)], -1)  # integer = pixel centre
  rays_cam = pix @ np.linalg.inv(K).T  # z = 1
  rot, trans = cam_from_world[:, :3], cam_from_world[:, 3]
  centre = -rot.T @ trans
  rays_w = rays_cam @ rot  # = (R^T d) per pixel
  best_t = np.full((height, width), np.inf)
  plane_id = np.full((height, width), -1)
  for k, (n, d) in enumerate(_PLANES):
    denom = rays_w @ n
    with np.errstate(divide="ignore", invalid="ignore"):
      t = (d - n @ centre) / denom
    ok = (denom < 0) & (t > 0) & (t < best_t)
    best_t = np.where(ok, t, best_t)
    plane_id = np.where(ok, k, plane_id)
  world = centre + best_t[..., None] * rays_w
  return world, best_t.astype(np.float32), plane_id


def _shade(world: np.ndarray, plane_id: np.ndarray, textures: list) -> np.ndarray:
  """Texture lookup by plane coordinates, (H, W, 3) uint8."""
  out = np.zeros(world.shape[:2] + (3,), np.float32)
  scale = 40.0  # texels per world unit
  for k, (n, _) in enumerate(_PLANES):
    sel = plane_id == k
    if not sel.any():
      continue
    axes = [a for a in range(3) if abs(n[a]) < 0.5]
    u = world[..., axes[0]] * scale + 256.0
    v = world[..., axes[1]] * scale + 256.0
    tex = textures[k]
    sampled = cv2.remap(
      tex, u.astype(np.float32), v.astype(np.float32), cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP
    )
    out[sel] = sampled[sel]
  return np.clip(out, 0, 255).astype(np.uint8)


def write_toy_sequence(
  out_dir,
  seed: int = 0,
  frames: int = 8,
  height: int = 96,
  width: int = 128,
  focal: float = 90.0,
  circular_mask: bool = True,
) -> Path:
  """Write a toy sequence in the CONVENTIONS.md layout; returns the folder.

  Intrinsics K (3,3) use our convention (integer = pixel centre); the sparse/0 COLMAP
  model uses COLMAP's (principal point + 0.5).
  """
  import pycolmap

  out = Path(out_dir)
  (out / "images").mkdir(parents=True, exist_ok=True)
  (out / "depth").mkdir(exist_ok=True)
  rng = np.random.default_rng(seed)
  textures = [_texture(rng) for _ in _PLANES]
  K = np.array([[focal, 0, (width - 1) / 2.0], [0, focal, (height - 1) / 2.0], [0, 0, 1.0]])
  poses = toy_poses(frames)
  names = [f"{i:08d}.png" for i in range(frames)]
  for name, pose in zip(names, poses):
    world, depth, plane = render_world_points(K, pose, height, width)
    img = _shade(world, plane, textures)
    cv2.imwrite(str(out / "images" / name), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    np.save(out / "depth" / (Path(name).stem + ".npy"), depth)
  mask = np.full((height, width), 255, np.uint8)
  if circular_mask:
    yy, xx = np.mgrid[:height, :width]
    r = 0.5 * np.hypot(height, width) * 0.92
    mask[np.hypot(xx - (width - 1) / 2, yy - (height - 1) / 2) > r] = 0
  cv2.imwrite(str(out / "mask.png"), mask)
  np.savez(out / "ground_truth.npz", K=K, cam_from_world=poses, names=np.array(names))
  # COLMAP model with the true poses
  rec = pycolmap.Reconstruction()
  cam = pycolmap.Camera(
    model="PINHOLE",
    width=width,
    height=height,
    params=[focal, focal, K[0, 2] + 0.5, K[1, 2] + 0.5],
    camera_id=1,
  )
  rec.add_camera_with_trivial_rig(cam)
  for i, (name, pose) in enumerate(zip(names, poses), start=1):
    image = pycolmap.Image(name=name, camera_id=1, image_id=i)
    rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pose))
  (out / "sparse" / "0").mkdir(parents=True, exist_ok=True)
  rec.write(out / "sparse" / "0")
  meta = dict(
    generator="tests/sfm_toy.py",
    format_version=TOY_FORMAT_VERSION,
    seed=seed,
    frames=frames,
    height=height,
    width=width,
    focal=focal,
  )
  (out / "meta.json").write_text(json.dumps(meta, indent=1))
  return out


def world_points(seq_dir, index: int):
  """Ground-truth world points of frame `index` from depth + poses: (H,W,3) float64, valid (H,W)."""
  seq = Path(seq_dir)
  gt = np.load(seq / "ground_truth.npz")
  name = str(gt["names"][index])
  depth = np.load(seq / "depth" / (Path(name).stem + ".npy")).astype(np.float64)
  h, w = depth.shape
  xs, ys = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
  rays = np.stack([xs, ys, np.ones_like(xs)], -1) @ np.linalg.inv(gt["K"]).T
  cam = rays * depth[..., None]
  pose = gt["cam_from_world"][index]
  world = (cam - pose[:, 3]) @ pose[:, :3]  # R^T (X_c - t)
  return world, depth > 0


def position_code(xyz: np.ndarray, periods=(24.0, 12.0, 6.0, 3.0, 1.5, 0.75, 0.375)) -> np.ndarray:
  """Unit-norm sinusoidal code of 3D points: (..., 3) -> (..., 6 * len(periods)) float32.

  code(a) . code(b) = mean over axes/periods of cos(2 pi (a - b) / period): a unique maximum
  at a == b within the scene extent (longest period > scene size).
  """
  feats = []
  for p in periods:
    ang = (2.0 * np.pi / p) * xyz
    feats += [np.cos(ang), np.sin(ang)]
  code = np.concatenate(feats, axis=-1)
  return (code / np.sqrt(3.0 * len(periods))).astype(np.float32)


def oracle_describe_fn(seq_dir):
  """describe_fn(images (B,H,W,3) uint8) -> (B,H,W,C) float32 ground-truth position codes.

  Frames are recognised by the hash of their pixels (the images on disk of `seq_dir`).
  """
  seq = Path(seq_dir)
  gt = np.load(seq / "ground_truth.npz")
  table = {}
  for i, name in enumerate(gt["names"]):
    img = cv2.cvtColor(cv2.imread(str(seq / "images" / str(name))), cv2.COLOR_BGR2RGB)
    table[hashlib.sha1(np.ascontiguousarray(img).tobytes()).hexdigest()] = i

  def describe(images: np.ndarray) -> np.ndarray:
    out = []
    for img in np.asarray(images):
      key = hashlib.sha1(np.ascontiguousarray(img).tobytes()).hexdigest()
      if key not in table:
        raise KeyError("oracle_describe_fn: image is not a frame of " + str(seq))
      world, valid = world_points(seq, table[key])
      code = position_code(world)
      code[~valid] = 0.0
      out.append(code)
    return np.stack(out)

  return describe


# ----------------------------------------------------------------------------- reference matcher


def numpy_dense_match(
  desc_a, desc_b, points_a, cycle_threshold: float = 3.0, chunk_size: int = 1024
) -> dict:
  """Reference (numpy) cycle-consistent dense matching with the `ddl_jax.dense_match` API.

  desc_a, desc_b (H, W, C) unit-norm descriptors; points_a (N, 2) (x, y) in image a.
  Each source descriptor's best response in b (argmax of the dot product heat map) is the
  match; that target descriptor's best response back in a must land strictly closer than
  `cycle_threshold` px to the source point (as ddl_jax.dense_match). Returns dict points_b (N, 2) int32 (x, y),
  valid (N,) bool, cycle_error (N,) float32 px, score (N,) float32 (best response).
  """
  desc_a = np.asarray(desc_a, np.float32)
  desc_b = np.asarray(desc_b, np.float32)
  h, w, c = desc_a.shape
  pa = np.rint(np.asarray(points_a, np.float64)).astype(np.int64).reshape(-1, 2)
  pa[:, 0] = np.clip(pa[:, 0], 0, w - 1)
  pa[:, 1] = np.clip(pa[:, 1], 0, h - 1)
  flat_a = desc_a.reshape(-1, c)
  flat_b = desc_b.reshape(-1, c)
  fa = flat_a[pa[:, 1] * w + pa[:, 0]]
  n = len(pa)
  lb = np.zeros(n, np.int64)
  la = np.zeros(n, np.int64)
  score = np.zeros(n, np.float32)
  for s in range(0, n, chunk_size):
    sim = fa[s : s + chunk_size] @ flat_b.T  # (n_c, H*W)
    lb[s : s + chunk_size] = np.argmax(sim, axis=1)
    score[s : s + chunk_size] = sim[np.arange(len(sim)), lb[s : s + chunk_size]]
    back = flat_b[lb[s : s + chunk_size]] @ flat_a.T
    la[s : s + chunk_size] = np.argmax(back, axis=1)
  pb = np.stack([lb % w, lb // w], 1).astype(np.int32)
  back_xy = np.stack([la % w, la // w], 1)
  err = np.hypot(*(back_xy - pa).T).astype(np.float32)
  return dict(points_b=pb, valid=err < cycle_threshold, cycle_error=err, score=score)


def numpy_dense_match_batched(
  desc_a, desc_b, points_a, cycle_threshold: float = 3.0, chunk_size: int = 1024
) -> dict:
  """`numpy_dense_match` over a leading pair axis P: (P,H,W,C), (P,H,W,C), (P,N,2)."""
  outs = [
    numpy_dense_match(a, b, p, cycle_threshold, chunk_size)
    for a, b, p in zip(desc_a, desc_b, points_a)
  ]
  return {k: np.stack([o[k] for o in outs]) for k in outs[0]}
