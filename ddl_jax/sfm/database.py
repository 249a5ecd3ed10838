"""Stage 4: COLMAP database (pycolmap.Database) and hloc-compatible HDF5 files from raw matches.

Per image, the keypoints are the union of its source keypoints and of every location
matched into it, quantised to the pixel (when `quantize`) and de-duplicated: a pixel that
is a target of several source frames, or also a source keypoint, becomes one keypoint,
so COLMAP's correspondence graph chains matches into tracks spanning many views
(without it, target locations of different pairs stay distinct keypoints and tracks
cannot grow through the target frames). With sub-pixel dense targets (raw file attribute
`subpixel`), a merged keypoint lies at the mean of the locations that fell into its pixel
(source keypoints counted at their pixel centre, where they were matched from).
Keypoints are written with +0.5 (COLMAP's pixel-corner origin). Per pair, matches become keypoint index pairs and are made
one-to-one: exact duplicates are dropped and of several matches sharing a keypoint only
the best-scoring one is kept ("many-to-one removal").

The database gets one camera (known intrinsics, or a SIMPLE_RADIAL guess), a trivial rig
and one frame per image (required by COLMAP >= 3.12's mapper).

hloc-compatible files (h5py):
  features.h5: group per image name -> keypoints (K, 2) float32, hloc convention (= ours:
               integer = pixel centre); attrs image_size (W, H), ddl format version.
  matches.h5:  group per pair '{name0}/{name1}' -> matches0 (K0,) int32 (-1 = none) and
               matching_scores0 (K0,) float32; attr ddl format version.
"""

from __future__ import annotations

import os
from pathlib import Path

import h5py
import numpy as np

from ddl_jax.errors import SequenceError
from ddl_jax.sequences import image_size, list_images

from .common import (
  FORMAT_KEY,
  FORMAT_VERSION,
  default_camera,
  is_done,
  logger,
  pair_key,
  remove_output,
  write_stamp,
)
from .conf import DatabaseConf
from .dense import read_raw_matches, upstream_params
from .output import bar

STAGE = "database"


def merge_points(
  point_sets: list[np.ndarray],
  shape: tuple[int, int],
  quantize: bool = True,
  merge: bool = True,
  average: bool = False,
):
  """Union of point sets of one image -> (keypoints (K, 2) float32, [index arrays]).

  point_sets: list of (M_s, 2) (x, y) arrays. quantize rounds to the nearest pixel (clipped
  to the image) so equal pixels merge; otherwise only exactly equal coordinates merge.
  Returns the unique points (sorted by 1D location l = x + y W when quantised) and, per
  input set, the (M_s,) index of each of its points in them. merge=False (ablation) keeps
  every occurrence as its own keypoint (each pair's points stay separate).
  average=True (with quantize) places each merged keypoint at the mean of the points that
  fell into its pixel instead of the pixel centre (sub-pixel dense targets).
  """
  h, w = shape
  sizes = [len(p) for p in point_sets]
  allp = (
    np.concatenate([np.asarray(p, np.float64).reshape(-1, 2) for p in point_sets])
    if sizes
    else np.zeros((0, 2))
  )
  if not merge:
    kps = np.rint(allp) if quantize else allp
    inv = np.arange(len(allp))
    kps = kps.astype(np.float32)
  elif quantize:
    q = np.rint(allp).astype(np.int64)
    q[:, 0] = np.clip(q[:, 0], 0, w - 1)
    q[:, 1] = np.clip(q[:, 1], 0, h - 1)
    loc = q[:, 1] * w + q[:, 0]
    uniq, inv = np.unique(loc, return_inverse=True)
    kps = np.stack([uniq % w, uniq // w], 1).astype(np.float64)
    if average and len(allp):
      inv1 = inv.reshape(-1)
      cnt = np.bincount(inv1, minlength=len(uniq))
      for c in range(2):
        kps[:, c] = np.bincount(inv1, weights=allp[:, c], minlength=len(uniq)) / cnt
      kps[:, 0] = np.clip(kps[:, 0], 0, w - 1)
      kps[:, 1] = np.clip(kps[:, 1], 0, h - 1)
    kps = kps.astype(np.float32)
  else:
    a32 = allp.astype(np.float32)
    kps, inv = np.unique(a32, axis=0, return_inverse=True)
    kps = kps.astype(np.float32)
  inv = inv.reshape(-1)
  out, s = [], 0
  for m in sizes:
    out.append(inv[s : s + m])
    s += m
  return kps.reshape(-1, 2), out


def one_to_one(idx0: np.ndarray, idx1: np.ndarray, scores: np.ndarray) -> np.ndarray:
  """Indices of matches kept so each keypoint appears at most once on each side.

  idx0, idx1, scores (M,). Best score wins (ties: first). Returns sorted int indices.
  """
  if len(idx0) == 0:
    return np.zeros(0, np.int64)
  order = np.argsort(-scores, kind="stable")
  _, first1 = np.unique(idx1[order], return_index=True)
  cand = order[first1]
  cand = cand[np.argsort(-scores[cand], kind="stable")]
  _, first0 = np.unique(idx0[cand], return_index=True)
  return np.sort(cand[first0])


def _write_colmap_db(tmp_path: Path, names: list[str], camera, keypoints: dict, matches: dict):
  """Create a COLMAP database: one camera, trivial rig, one frame per image, kps, matches."""
  import pycolmap

  db = pycolmap.Database.open(tmp_path)
  try:
    cam = pycolmap.Camera(
      model=camera.model_name, width=camera.width, height=camera.height, params=list(camera.params)
    )
    cam.has_prior_focal_length = bool(getattr(camera, "has_prior_focal_length", False))
    cam_id = db.write_camera(cam)
    cam = db.read_camera(cam_id)  # now with a valid sensor id
    rig = pycolmap.Rig()
    rig.add_ref_sensor(cam.sensor_id)
    rig_id = db.write_rig(rig)
    ids = {}
    for name in names:
      image_id = db.write_image(pycolmap.Image(name=name, camera_id=cam_id))
      frame = pycolmap.Frame()
      frame.rig_id = rig_id
      frame.add_data_id(pycolmap.data_t(cam.sensor_id, image_id))
      db.write_frame(frame)
      ids[name] = image_id
      db.write_keypoints(image_id, (keypoints[name] + 0.5).astype(np.float32))
    for (a, b), m in matches.items():
      if len(m):
        db.write_matches(ids[a], ids[b], m.astype(np.uint32))
  finally:
    db.close()
  return ids


def _quantize(raw_matches_path, quantize: bool | None) -> tuple[bool, bool]:
  """(quantize, subpixel) of a raw matches file: quantize None -> True for dense matches."""
  with h5py.File(raw_matches_path, "r") as f:
    kind = f.attrs.get("kind", "dense")
    subpixel = bool(f.attrs.get("subpixel", False))
  return (kind == "dense" if quantize is None else bool(quantize)), subpixel


def merged_graph(
  seq_dir,
  keypoints_path,
  raw_matches_path,
  conf: DatabaseConf | None = None,
  allow_gaps: bool = False,
  progress: bool = True,
) -> dict:
  """The keypoints and matches `build_database` writes (module docs), before writing them.

  Returns dict(names, shape (H, W), keypoints {name: (K, 2) float32}, matches {(name0,
  name1): (M, 2) int64 keypoint indices, name0 first in frame order}, scores {pair: (M,)
  float32}, removed (many-to-one removals), quantize).
  """
  conf = conf or DatabaseConf()
  seq = Path(seq_dir)
  names = list_images(seq, allow_gaps=allow_gaps)
  quantize, subpixel = _quantize(raw_matches_path, conf.quantize)
  shape = image_size(seq, names)
  raw = read_raw_matches(raw_matches_path)
  index = {n: k for k, n in enumerate(names)}
  for r in raw:
    if r["name0"] not in index or r["name1"] not in index:
      raise SequenceError(
        f"matches file {raw_matches_path} has pair {r['name0']} {r['name1']} "
        f"not in {seq / 'images'}"
      )
  # gather every point occurrence per image: source keypoints first, then matched points
  sets: dict[str, list[np.ndarray]] = {n: [] for n in names}
  with h5py.File(keypoints_path, "r") as kf:
    for n in names:
      if n not in kf:
        raise SequenceError(f"keypoints file {keypoints_path} has no image {n}")
      kp = kf[n]["keypoints"][()]
      # sub-pixel dense targets: a source keypoint was matched from its pixel centre
      sets[n].append(np.rint(kp) if subpixel and quantize else kp)
  slots = []
  for r in raw:
    slots.append((len(sets[r["name0"]]), len(sets[r["name1"]])))
    sets[r["name0"]].append(r["points0"])
    sets[r["name1"]].append(r["points1"])
  keypoints, indices = {}, {}
  for n in bar(progress, names, desc="database: keypoints", unit="frame"):
    keypoints[n], indices[n] = merge_points(sets[n], shape, quantize, conf.merge, subpixel)
  # per unordered pair: index pairs, merged over both directions, made one-to-one
  per_pair: dict[tuple[str, str], list] = {}
  for r, (s0, s1) in zip(raw, slots):
    a, b = r["name0"], r["name1"]
    i0, i1 = indices[a][s0], indices[b][s1]
    sc = np.asarray(r["scores"], np.float32)
    if index[a] > index[b]:
      a, b, i0, i1 = b, a, i1, i0
    per_pair.setdefault((a, b), []).append((i0, i1, sc))
  matches, scores = {}, {}
  n_removed = 0
  for key in bar(
    progress, sorted(per_pair, key=lambda k: (index[k[0]], index[k[1]])), desc="database: matches"
  ):
    i0 = np.concatenate([p[0] for p in per_pair[key]])
    i1 = np.concatenate([p[1] for p in per_pair[key]])
    sc = np.concatenate([p[2] for p in per_pair[key]])
    keep = one_to_one(i0, i1, sc)
    n_removed += len(i0) - len(keep)
    if len(keep) < max(conf.min_matches, 1):
      continue
    matches[key] = np.stack([i0[keep], i1[keep]], 1)
    scores[key] = sc[keep]
  return dict(
    names=names,
    shape=shape,
    keypoints=keypoints,
    matches=matches,
    scores=scores,
    removed=n_removed,
    quantize=quantize,
  )


def read_refined(path, keypoints: dict) -> dict:
  """Refined keypoints {name: (K, 2) float32} of a `refine_matches` output, checked against the
  keypoints {name: (K, 2)} they refine (SequenceError naming the file if they differ)."""
  out = {}
  with h5py.File(path, "r") as f:
    for n, kp in keypoints.items():
      if n not in f or not np.array_equal(f[n]["keypoints"][()], kp):
        raise SequenceError(f"refined keypoints {path} do not match image {n}'s keypoints")
      out[n] = f[n]["refined"][()].astype(np.float32)
  return out


def build_database(
  seq_dir,
  keypoints_path,
  raw_matches_path,
  db_path,
  features_path=None,
  hloc_matches_path=None,
  camera=None,
  conf: DatabaseConf | None = None,
  allow_gaps: bool = False,
  overwrite: bool = False,
  progress: bool = True,
  refined_path=None,
) -> Path:
  """Stage 4: COLMAP database + hloc features/matches files from the raw matches.

  camera: pycolmap.Camera with known intrinsics (COLMAP convention; its
  has_prior_focal_length is kept) or None (SIMPLE_RADIAL guess). conf (`DatabaseConf`):
  quantize (None: True for dense raw matches, False for SIFT, whose subpixel keypoints stay
  as detected), merge, min_matches (pairs with fewer one-to-one matches are not written;
  `conf.intrinsics` is for `run_sfm`, which resolves it to `camera`). refined_path: a
  `refine_matches` output of the same inputs and conf, whose refined keypoints are written in
  place of the merged ones. Written atomically (temp file, then rename); skips when done.
  Returns db_path.
  """
  conf = conf or DatabaseConf()
  seq, db_path = Path(seq_dir), Path(db_path)
  features_path = Path(features_path or db_path.with_name("features.h5"))
  hloc_matches_path = Path(hloc_matches_path or db_path.with_name("matches.h5"))
  cam_desc = (
    None
    if camera is None
    else dict(
      model=camera.model_name, params=list(camera.params), prior=bool(camera.has_prior_focal_length)
    )
  )
  params = dict(
    camera=cam_desc,
    quantize=_quantize(raw_matches_path, conf.quantize)[0],
    merge=conf.merge,
    min_matches=conf.min_matches,
    keypoints=upstream_params(keypoints_path),
    matches=upstream_params(raw_matches_path),
  )
  if refined_path is not None:  # only then, so outputs of earlier versions stay valid
    params["refined"] = upstream_params(refined_path)
  if (
    is_done(db_path, STAGE, params, overwrite)
    and features_path.exists()
    and hloc_matches_path.exists()
  ):
    return db_path
  for p in (db_path, features_path, hloc_matches_path):
    remove_output(p)
  db_path.parent.mkdir(parents=True, exist_ok=True)
  g = merged_graph(seq, keypoints_path, raw_matches_path, conf, allow_gaps, progress)
  names, shape, keypoints, matches = g["names"], g["shape"], g["keypoints"], g["matches"]
  if refined_path is not None:
    keypoints = read_refined(refined_path, keypoints)
  cam = camera if camera is not None else default_camera(shape)
  tmp = db_path.with_name(db_path.name + ".tmp")
  if tmp.exists():
    tmp.unlink()
  _write_colmap_db(tmp, names, cam, keypoints, matches)
  write_hloc_features(features_path, names, keypoints, shape)
  num_kps = {n: len(k) for n, k in keypoints.items()}
  write_hloc_matches(hloc_matches_path, matches, g["scores"], num_kps)
  os.replace(tmp, db_path)
  stats = dict(
    num_keypoints=int(sum(num_kps.values())),
    num_pairs=len(matches),
    num_matches=int(sum(len(m) for m in matches.values())),
    many_to_one_removed=int(g["removed"]),
  )
  write_stamp(db_path, STAGE, params, **stats)
  logger.info("database %s: %s", db_path, stats)
  return db_path


def write_hloc_features(path, names: list[str], keypoints: dict, shape: tuple[int, int]) -> Path:
  """hloc features file: group per image -> keypoints (K, 2) float32 (hloc = our convention)."""
  path = Path(path)
  tmp = path.with_name(path.name + ".tmp")
  with h5py.File(tmp, "w") as f:
    f.attrs[FORMAT_KEY] = FORMAT_VERSION
    for n in names:
      g = f.create_group(n)
      g.create_dataset("keypoints", data=keypoints[n].astype(np.float32))
      g.attrs["image_size"] = np.array([shape[1], shape[0]], np.int64)
      g.attrs[FORMAT_KEY] = FORMAT_VERSION
  os.replace(tmp, path)
  return path


def write_hloc_matches(path, matches: dict, scores: dict, num_keypoints: dict) -> Path:
  """hloc matches file: group per pair -> matches0 (K0,) int32 (-1 none), matching_scores0."""
  path = Path(path)
  tmp = path.with_name(path.name + ".tmp")
  with h5py.File(tmp, "w") as f:
    f.attrs[FORMAT_KEY] = FORMAT_VERSION
    for (a, b), m in matches.items():
      m0 = np.full(num_keypoints[a], -1, np.int32)
      s0 = np.zeros(num_keypoints[a], np.float32)
      m0[m[:, 0]] = m[:, 1]
      s0[m[:, 0]] = scores[(a, b)]
      g = f.create_group(pair_key(a, b))
      # gzip: matches0 is mostly -1 (K0 ~ all keypoints of image 0, dense unions are large)
      g.create_dataset("matches0", data=m0, compression="gzip", compression_opts=4)
      g.create_dataset("matching_scores0", data=s0, compression="gzip", compression_opts=4)
      g.attrs[FORMAT_KEY] = FORMAT_VERSION
  os.replace(tmp, path)
  return path


_REQUIRED_TABLES = ("cameras", "images", "keypoints", "matches", "two_view_geometries")


def _query_ro(db_path: Path, sql_list: list[str], all_rows: bool = False) -> list:
  """Run read-only queries (the file is not modified: COLMAP's open would touch it).

  A writable file is opened read-write all the same (only read): closing the last
  connection to a WAL database then removes its -wal and -shm files, which a read-only
  connection leaves beside it."""
  import sqlite3

  writable = os.access(db_path, os.W_OK) and os.access(Path(db_path).parent, os.W_OK)
  con = sqlite3.connect(f"file:{db_path}?mode={'rw' if writable else 'ro'}", uri=True)
  try:
    if all_rows:
      return [con.execute(q).fetchall() for q in sql_list]
    return [con.execute(q).fetchone()[0] for q in sql_list]
  finally:
    con.close()


def check_database(db_path) -> Path:
  """Validate an existing COLMAP database read-only; SequenceError naming it if missing/corrupt."""
  import sqlite3

  db_path = Path(db_path)
  if not db_path.is_file():
    raise SequenceError(f"COLMAP database {db_path} does not exist")
  with open(db_path, "rb") as fh:
    head = fh.read(16)
  if head != b"SQLite format 3\x00":
    raise SequenceError(f"COLMAP database {db_path} is corrupt (not an SQLite file)")
  try:
    ok, rows = _query_ro(
      db_path,
      ["PRAGMA quick_check", "SELECT name FROM sqlite_master WHERE type='table'"],
      all_rows=True,
    )
    ok = ok[0][0]
    tables = {r[0] for r in rows}
  except sqlite3.Error as exc:
    raise SequenceError(f"COLMAP database {db_path} is corrupt or unreadable: {exc}") from exc
  if ok != "ok":
    raise SequenceError(f"COLMAP database {db_path} is corrupt: {ok}")
  missing = [t for t in _REQUIRED_TABLES if t not in tables]
  if missing:
    raise SequenceError(f"{db_path} is not a COLMAP database (no table {', '.join(missing)})")
  return db_path


def open_database(db_path):
  """pycolmap.Database of an existing, validated file (see check_database). Close it after use."""
  import pycolmap

  db_path = check_database(db_path)
  try:
    return pycolmap.Database.open(db_path)
  except Exception as exc:  # noqa: BLE001
    raise SequenceError(f"COLMAP database {db_path} is corrupt or unreadable: {exc}") from exc


def database_summary(db_path) -> dict:
  """Counts of a COLMAP database (read-only): images, keypoints, matched/verified pairs,
  matches, inlier matches."""
  db_path = check_database(db_path)
  vals = _query_ro(
    db_path,
    [
      "SELECT COUNT(*) FROM images",
      "SELECT COALESCE(SUM(rows), 0) FROM keypoints",
      "SELECT COUNT(*) FROM matches WHERE rows > 0",
      "SELECT COALESCE(SUM(rows), 0) FROM matches",
      "SELECT COUNT(*) FROM two_view_geometries WHERE rows > 0",
      "SELECT COALESCE(SUM(rows), 0) FROM two_view_geometries",
    ],
  )
  keys = ("images", "keypoints", "matched_pairs", "matches", "verified_pairs", "inlier_matches")
  return {k: int(v) for k, v in zip(keys, vals)}
