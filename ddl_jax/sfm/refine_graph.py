"""The match graph of the keypoint adjustment (`ddl_jax.sfm.refine`): tracks, roots, edges and
their packing into fixed-size chunks."""

from __future__ import annotations

import numpy as np

from .refine_conf import RefineConf


def match_graph(a: np.ndarray, b: np.ndarray, weight: np.ndarray, conf: RefineConf):
  """Match graph over node ids a, b (E,) -> nodes (P,) used, root (P,) bool, edges ea, eb (into
  nodes) and weights, node_chunk (P,), local_track (P,) (track ids within their chunk). A
  component over chunk_nodes / 2 nodes is cut into connected pieces of at most that size
  (`split_components`; edges between pieces dropped); a track keeps its chunk_edges best edges."""
  from scipy.sparse import coo_matrix
  from scipy.sparse.csgraph import connected_components

  nodes, inv = np.unique(np.concatenate([a, b]), return_inverse=True)
  ea, eb, p = inv[: len(a)], inv[len(a) :], len(nodes)
  _, track = connected_components(coo_matrix((np.ones(len(ea)), (ea, eb)), (p, p)), False)
  piece = conf.chunk_nodes // 2
  if np.bincount(track).max() > piece:
    track = split_components(ea, eb, track, piece)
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


def split_components(ea: np.ndarray, eb: np.ndarray, track: np.ndarray, piece: int) -> np.ndarray:
  """Component labels (P,) -> labels with every component over `piece` nodes cut into
  connected pieces of at most `piece` nodes, so that few edges ea-eb (E,) run between pieces.

  Dense matches merged per pixel chain most keypoints of a sequence into one component.
  Pieces are grown breadth first (balls in the graph: patches of the surface with their
  observations in every view) from seeds taken in reverse Cuthill-McKee order, which starts
  at the rim of the graph; on a 20-frame video with a 2-px grid they keep about 0.9 of the
  edges, where cutting the nodes in index order kept 0.002. Deterministic."""
  from collections import deque

  from scipy.sparse import coo_matrix
  from scipy.sparse.csgraph import reverse_cuthill_mckee

  p = len(track)
  big = np.bincount(track)[track] > piece
  sel = big[ea] & big[eb]  # (edges stay inside a component)
  adj = coo_matrix((np.ones(int(sel.sum())), (ea[sel], eb[sel])), (p, p)).tocsr()
  adj = (adj + adj.T).tocsr()
  ptr, ind = adj.indptr.tolist(), adj.indices.tolist()
  label = np.where(big, -1, track).tolist()
  nxt = int(track.max()) + 1
  for s in reverse_cuthill_mckee(adj, symmetric_mode=True).tolist():
    if label[s] >= 0:
      continue
    label[s], n, queue = nxt, 1, deque([s])
    while queue and n < piece:
      u = queue.popleft()
      for v in ind[ptr[u] : ptr[u + 1]]:
        if label[v] < 0:
          label[v], n = nxt, n + 1
          queue.append(v)
          if n >= piece:
            break
    nxt += 1
  return np.unique(np.asarray(label, np.int64), return_inverse=True)[1]
