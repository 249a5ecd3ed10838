"""Synthetic endoscopy sequences with exact ground truth.

The scene is a closed, curved, tubular cavity ("a colon / sinus passage") seen by
a pinhole camera that moves along it with a light source at the camera.  The
surface is implicit: with ``c(u)`` the centre line (a smooth curve that advances
along the world ``z`` axis, ``u`` its parameter), a point ``p`` has tube
coordinates ``(u, rho, theta)`` (``c(u)`` is the closest centre-line point,
``rho = |p - c(u)|`` and ``theta`` the angle around the tangent) and the cavity is
``{p : g(p) > 0}`` with ``g(p) = radius(u, theta) - rho``.  ``radius`` carries the
slow radius variation, ring folds, branch-like bulges, small bumps and the closed
end caps.  Frames are rendered on the CPU with numpy by sphere tracing ``g``
(conservative steps, bracketing, regula-falsi refinement).

Appearance: smooth low-contrast pink tissue albedo (fractal value noise and faint
vessel-like curves, all functions of the 3D surface point, so texture is attached
to the surface), co-located point light with inverse-square fall-off, Lambert +
wet specular lobes, vignetting, a circular field-of-view mask, mild optical blur
and sensor noise.  ``texture_scarcity`` in ``[0, 1]`` scales the albedo contrast
(1 = almost uniform tissue).  The palette, vessels, texture scale, light power and
specular strength are a ``domain.Appearance``; ``--domain NAME`` picks a named domain
(``domain.DOMAINS``: appearance, field of view and camera speed), e.g. ``stained``, one the
shipped model never saw.

Output layout (docs/CONVENTIONS.md)::

    SEQ/images/{:08d}.png  mask.png  depth/{:08d}.npy  ground_truth.npz  meta.json
    SEQ/sparse/0/{cameras,images,points3D,rigs,frames}.bin

Conventions: pixel ``(x, y)`` with integer values at pixel centres; ``K`` in
``ground_truth.npz`` uses those coordinates (``x = fx X/Z + cx``).  The COLMAP
camera is PINHOLE with principal point ``(cx + 0.5, cy + 0.5)`` and COLMAP 2D
observations are ``ours + 0.5``.  ``cam_from_world`` maps world to camera
(``X_cam = R X_world + t``; camera x right, y down, z forward).  Units: the mean
tube radius is 1.

Usage::

    python -m ddl_jax.data.synthetic --out /tmp/seq --seed 0 --frames 60 \
        --preview /tmp/seq_pair.png
"""

# The renderer lives in submodules (one stage each); everything public is re-exported here.
from ddl_jax.data.synthetic.camera import (
  DEFAULT_OCCLUSION_TOL,
  camera_path,
  camera_rays,
  fov_mask,
  intrinsics,
  sample_bilinear,
  visible_in,
)
from ddl_jax.data.synthetic.domain import DOMAINS, Appearance, Domain, get_domain
from ddl_jax.data.synthetic.noise import fbm3, make_lattice, value_noise2_periodic, value_noise3
from ddl_jax.data.synthetic.render import (
  exposure_gain,
  finish_image,
  march,
  render_frame,
  shade,
  surface_normals,
  tissue_albedo,
  vignette,
)
from ddl_jax.data.synthetic.scene import (
  TubeScene,
  centreline,
  make_scene,
  radius,
  sdf,
  tube_coords,
  tube_frame,
)
from ddl_jax.data.synthetic.sequence import (
  FORMAT_VERSION,
  MIN_SIZE,
  build_scene,
  dense_correspondences,
  generate_sequence,
  main,
  save_preview,
)
from ddl_jax.data.synthetic.sparse import add_sfm_noise, sample_surface_points, write_colmap_model

__all__ = [
  "DOMAINS",
  "Appearance",
  "Domain",
  "get_domain",
  "fbm3",
  "make_lattice",
  "value_noise2_periodic",
  "value_noise3",
  "TubeScene",
  "centreline",
  "make_scene",
  "radius",
  "sdf",
  "tube_coords",
  "tube_frame",
  "DEFAULT_OCCLUSION_TOL",
  "camera_path",
  "camera_rays",
  "fov_mask",
  "intrinsics",
  "sample_bilinear",
  "visible_in",
  "exposure_gain",
  "finish_image",
  "march",
  "render_frame",
  "shade",
  "surface_normals",
  "tissue_albedo",
  "vignette",
  "add_sfm_noise",
  "sample_surface_points",
  "write_colmap_model",
  "FORMAT_VERSION",
  "MIN_SIZE",
  "build_scene",
  "dense_correspondences",
  "generate_sequence",
  "main",
  "save_preview",
]
