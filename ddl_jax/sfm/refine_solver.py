"""The solver of the keypoint adjustment (`ddl_jax.sfm.refine`): interpolated patch features
and their derivatives, the robust loss, and the jitted Levenberg-Marquardt over one chunk of
tracks (block-Jacobi preconditioned conjugate gradients per track, segment sums)."""

from __future__ import annotations

import functools

import numpy as np

from .refine_conf import RefineConf


def _taps(t, interpolation: str):
  """Offsets (T,) and weights w, dw/dt (P, T) of the interpolation at fractions t (P,)."""
  import jax.numpy as jnp

  t = t[:, None]
  if interpolation == "bilinear":
    return (0, 1), jnp.concatenate([1 - t, t], 1), jnp.concatenate([-t * 0 - 1, t * 0 + 1], 1)
  t2, t3 = t * t, t * t * t  # Catmull-Rom (cubic convolution, a = -0.5)
  w = jnp.concatenate([-t3 + 2 * t2 - t, 3 * t3 - 5 * t2 + 2, -3 * t3 + 4 * t2 + t, t3 - t2], 1)
  dw = jnp.concatenate(
    [-3 * t2 + 4 * t - 1, 9 * t2 - 10 * t, -9 * t2 + 8 * t + 1, 3 * t2 - 2 * t], 1
  )
  return (-1, 0, 1, 2), 0.5 * w, 0.5 * dw


def _features(maps, img, xy, conf: RefineConf):
  """Features F (P, D) of nodes img (P,) at xy (P, 2) and dF/dxy (P, D, 2), D = patch^2 k."""
  import jax.numpy as jnp

  n, h, w, c = maps.shape
  k = conf.patch
  o = (np.arange(k) - (k - 1) / 2) * conf.spacing
  offs = np.stack(np.meshgrid(o, o, indexing="xy"), -1).reshape(-1, 2).astype(np.float32)
  pts = (xy[:, None, :] + offs[None]).reshape(-1, 2)
  x0, y0 = jnp.floor(pts[:, 0]), jnp.floor(pts[:, 1])
  taps, wx, dwx = _taps(pts[:, 0] - x0, conf.interpolation)
  _, wy, dwy = _taps(pts[:, 1] - y0, conf.interpolation)
  t = jnp.asarray(taps, jnp.int32)
  xs = jnp.clip(x0.astype(jnp.int32)[:, None] + t, 0, w - 1)
  ys = jnp.clip(y0.astype(jnp.int32)[:, None] + t, 0, h - 1)
  im = jnp.repeat(img, k * k)
  idx = (im[:, None, None] * h + ys[:, :, None]) * w + xs[:, None, :]  # (S, T, T)
  v = jnp.take(maps.reshape(-1, c), idx.reshape(len(pts), -1), axis=0).astype(jnp.float32)
  v = v.reshape(len(pts), len(taps), len(taps), c)
  f = jnp.einsum("si,sj,sijc->sc", wy, wx, v)
  g = jnp.stack(
    [jnp.einsum("si,sj,sijc->sc", wy, dwx, v), jnp.einsum("si,sj,sijc->sc", dwy, wx, v)], -1
  )
  norm = jnp.maximum(jnp.linalg.norm(f, axis=-1), 1e-12) * k  # unit samples, |F| = 1
  f = f / norm[:, None]
  fg = jnp.einsum("sc,sck->sk", f, g) * (k * k) / norm[:, None]
  g = g / norm[:, None, None] - f[:, :, None] * fg[:, None, :]
  return f.reshape(len(img), -1), g.reshape(len(img), -1, 2)


def _robust(s, conf: RefineConf):
  """rho(s) of squared distances s and rho'(s) (the IRLS weight)."""
  import jax.numpy as jnp

  a = conf.loss_scale
  if conf.loss == "cauchy":
    return a * a * jnp.log1p(s / (a * a)), 1.0 / (1.0 + s / (a * a))
  if conf.loss == "huber":
    r = jnp.sqrt(jnp.maximum(s, a * a))
    return jnp.where(s > a * a, 2 * a * r - a * a, s), jnp.where(s > a * a, a / r, 1.0)
  return s, jnp.ones_like(s)


def _solve2(m, v):
  """m (P, 2, 2) x = v (P, 2), closed form."""
  import jax.numpy as jnp

  a, b, c, d = m[:, 0, 0], m[:, 0, 1], m[:, 1, 0], m[:, 1, 1]
  det = a * d - b * c
  det = jnp.where(jnp.abs(det) > 1e-30, det, 1e-30)[:, None]
  return jnp.stack([d * v[:, 0] - b * v[:, 1], a * v[:, 1] - c * v[:, 0]], -1) / det


def _lm_chunk(maps, img, xy0, free, track, ea, eb, ew, *, conf: RefineConf):
  """LM over one chunk: maps (N, H, W, k); nodes img (P,) int32, xy0 (P, 2), free (P,) bool,
  track (P,) int32 < P; edges ea, eb (E,) int32, ew (E,) (0: padding).
  Returns xy (P, 2) and the cost per track (P,) before and after."""
  import jax
  import jax.numpy as jnp

  p = img.shape[0]
  seg = functools.partial(jax.ops.segment_sum, num_segments=p)
  lim = jnp.asarray([maps.shape[2] - 1, maps.shape[1] - 1], jnp.float32)
  te, couple = track[ea], (free[ea] & free[eb]).astype(jnp.float32)
  fr = free[:, None].astype(jnp.float32)
  eye = jnp.eye(2, dtype=jnp.float32)

  def evaluate(xy):
    f, g = _features(maps, img, xy, conf)
    r = f[ea] - f[eb]
    return f, g, r, seg(ew * _robust(jnp.sum(r * r, -1), conf)[0], te)

  def tdot(u, v):  # inner products per track of (P, 2) fields
    return seg(jnp.sum(u * v, -1), track)[track]

  def step(state, _):
    xy, f, g, r, cost, lam = state
    wr = ew * _robust(jnp.sum(r * r, -1), conf)[1]
    wrr = wr[:, None] * r
    grad = jnp.einsum("pdk,pd->pk", g, seg(wrr, ea) - seg(wrr, eb)) * fr
    hd = (seg(wr, ea) + seg(wr, eb))[:, None, None] * jnp.einsum("pdk,pdl->pkl", g, g)
    ho = -(wr * couple)[:, None, None] * jnp.einsum("edk,edl->ekl", g[ea], g[eb])  # block (a, b)
    damp = hd + (lam[track][:, None] * (jnp.einsum("pkk->pk", hd) + 1e-9))[:, :, None] * eye
    damp = jnp.where(free[:, None, None], damp, eye)

    def matvec(v):
      out = jnp.einsum("pkl,pl->pk", damp, v) + seg(jnp.einsum("ekl,el->ek", ho, v[eb]), ea)
      return out + seg(jnp.einsum("elk,el->ek", ho, v[ea]), eb)

    def cg(_, s):  # preconditioned conjugate gradients, one system per track
      x, res, z, d, rz = s
      ad = matvec(d)
      dad = tdot(d, ad)
      alpha = jnp.where(dad > 0, rz / jnp.where(dad > 0, dad, 1.0), 0.0)[:, None]
      x, res = x + alpha * d, res - alpha * ad
      z = _solve2(damp, res)
      rz_new = tdot(res, z)
      beta = jnp.where(rz > 0, rz_new / jnp.where(rz > 0, rz, 1.0), 0.0)[:, None]
      return x, res, z, z + beta * d, rz_new

    z = _solve2(damp, -grad)
    delta = jax.lax.fori_loop(0, conf.cg_iterations, cg, (0 * grad, -grad, z, z, tdot(-grad, z)))
    moved = xy + delta[0] * fr - xy0  # into the disc around the start, and the image
    n = jnp.linalg.norm(moved, axis=-1, keepdims=True)
    xy_new = jnp.clip(
      xy0 + moved * jnp.minimum(1.0, conf.max_shift / jnp.maximum(n, 1e-12)), 0, lim
    )
    f_n, g_n, r_n, cost_n = evaluate(xy_new)
    ok = cost_n < cost  # per track
    okn, oke = ok[track], ok[te]
    xy, f = jnp.where(okn[:, None], xy_new, xy), jnp.where(okn[:, None], f_n, f)
    g, r = jnp.where(okn[:, None, None], g_n, g), jnp.where(oke[:, None], r_n, r)
    lam = jnp.clip(jnp.where(ok, lam * 0.3, lam * 10.0), 1e-9, 1e9)
    return (xy, f, g, r, jnp.where(ok, cost_n, cost), lam), None

  f, g, r, cost0 = evaluate(xy0)
  lam = jnp.full((p,), conf.damping, jnp.float32)
  state, _ = jax.lax.scan(step, (xy0, f, g, r, cost0, lam), None, length=conf.iterations)
  return state[0], cost0, state[4]


@functools.lru_cache(maxsize=8)
def chunk_solver(conf: RefineConf):
  import jax

  return jax.jit(functools.partial(_lm_chunk, conf=conf))
