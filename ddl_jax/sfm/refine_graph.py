"""The match graph of the keypoint adjustment (`ddl_jax.sfm.refine`): tracks, roots, edges and
their packing into fixed-size chunks."""

from __future__ import annotations

import numpy as np

from .refine_conf import RefineConf


def match_graph(a: np.ndarray, b: np.ndarray, weight: np.ndarray, conf: RefineConf):
  """Match graph over node ids a, b (E,) -> nodes (P,) used, root (P,) bool, edges ea, eb (into
  nodes) and weights, node_chunk (P,), local_track (P,) (track ids within their chunk). A
  component over chunk_nodes / 2 nodes is cut into pieces of that size (edges between them
  dropped); a track keeps its chunk_edges best edges."""
  from scipy.sparse import coo_matrix
  from scipy.sparse.csgraph import connected_components

  nodes, inv = np.unique(np.concatenate([a, b]), return_inverse=True)
  ea, eb, p = inv[: len(a)], inv[len(a) :], len(nodes)
  _, track = connected_components(coo_matrix((np.ones(len(ea)), (ea, eb)), (p, p)), False)
  piece = conf.chunk_nodes // 2
  if np.bincount(track).max() > piece:
    order = np.argsort(track, kind="stable")
    rank = np.empty(p, np.int64)
    rank[order] = np.arange(p) - np.searchsorted(track[order], track[order])
    _, track = np.unique(track * (p // piece + 1) + rank // piece, return_inverse=True)
  score = np.bincount(ea, weight, p) + np.bincount(eb, weight, p)
  order = np.lexsort((-score, track))  # by track, the best score first
  root = np.zeros(p, bool)
  root[order[np.r_[True, track[order][1:] != track[order][:-1]]]] = True
  if conf.strategy == "reference":  # every other node against its track's root
    degree = np.bincount(ea, minlength=p) + np.bincount(eb, minlength=p)
    root_of = np.zeros(track.max() + 1, np.int64)
    root_of[track[root]] = np.flatnonzero(root)
    ea = np.flatnonzero(~root)
    eb = root_of[track[ea]]
    weight = score[ea] / degree[ea] if conf.weight_by_score else np.ones(len(ea))
  keep = track[ea] == track[eb]
  ea, eb, weight = ea[keep], eb[keep], np.asarray(weight, np.float64)[keep]
  o = np.lexsort((-weight, track[ea]))
  ea, eb, weight = ea[o], eb[o], weight[o]
  te = track[ea]
  keep = np.arange(len(te)) - np.searchsorted(te, te) < conf.chunk_edges
  ea, eb, weight = ea[keep], eb[keep], weight[keep]
  # whole tracks, in order, into chunks (next fit)
  n_tracks = track.max() + 1
  chunk_of = np.zeros(n_tracks, np.int64)
  cur = used_n = used_e = 0
  t_edges = np.bincount(track[ea], minlength=n_tracks).tolist()
  for t, (nn, ne) in enumerate(zip(np.bincount(track).tolist(), t_edges)):
    if used_n + nn > conf.chunk_nodes or used_e + ne > conf.chunk_edges:
      cur, used_n, used_e = cur + 1, 0, 0
    chunk_of[t] = cur
    used_n, used_e = used_n + nn, used_e + ne
  node_chunk = chunk_of[track]
  local_track = track - np.searchsorted(chunk_of, np.arange(cur + 1))[node_chunk]
  return nodes, root, ea, eb, weight, node_chunk, local_track
