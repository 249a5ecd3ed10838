"""Domains of the synthetic generator: appearance and camera parameters, and named shifts.

`Appearance` holds what the renderer's tissue and light look like; its defaults are the
generator's own look (what the shipped model was trained on), so a sequence rendered with
`Appearance()` is byte-identical to one rendered before these parameters existed:

* `palette`: the tissue's base, pale and red linear-RGB albedos (3 x 3);
* `vessel_density` (x the vessel noise frequency), `vessel_contrast` (x their darkening);
* `texture_scale`: > 1 coarser blotches and grain (every texture frequency divided by it);
* `light_power`: the lamp's power relative to the ambient light (the exposure follows it);
* `specular`: x the wet specular lobes and glints.

`DOMAINS` names whole domains: an `Appearance` plus the camera's field of view (`fov_deg`)
and mean advance per frame (`speed`), used by `generate_sequence(..., domain=NAME)` and
`python -m ddl_jax.data.synthetic --domain NAME`:

* `default`: the generator's defaults (100 deg, 0.05 radii per frame);
* `stained`: a shifted domain the shipped model never saw: dye-stained (blue-violet)
  mucosa with dense high-contrast vessels, coarser texture, a weaker lamp, strong glints,
  a 130 deg field of view and a camera that moves 1.6 x as fast.
"""

from __future__ import annotations

import dataclasses

import numpy as np

#: the generator's tissue albedos (linear RGB): base, pale, red
DEFAULT_PALETTE = ((0.80, 0.30, 0.20), (0.85, 0.45, 0.30), (0.66, 0.14, 0.10))


@dataclasses.dataclass(frozen=True)
class Appearance:
  """Tissue and light parameters of the renderer (defaults: the generator's own look)."""

  palette: tuple = DEFAULT_PALETTE
  vessel_density: float = 1.0
  vessel_contrast: float = 1.0
  texture_scale: float = 1.0
  light_power: float = 1.0
  specular: float = 1.0

  def __post_init__(self):
    pal = np.asarray(self.palette, np.float64)
    if pal.shape != (3, 3) or not np.all((pal >= 0) & (pal <= 1)):
      raise ValueError(f"palette must be 3 RGB colours in [0, 1], got {self.palette!r}")
    object.__setattr__(self, "palette", tuple(tuple(float(v) for v in c) for c in pal))
    for name in ("vessel_density", "texture_scale", "light_power"):
      if not float(getattr(self, name)) > 0:
        raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
    for name in ("vessel_contrast", "specular"):
      if not float(getattr(self, name)) >= 0:
        raise ValueError(f"{name} must be >= 0, got {getattr(self, name)!r}")

  def to_dict(self) -> dict:
    """The parameters as JSON values (the palette as lists), as meta.json records them."""
    return {**dataclasses.asdict(self), "palette": [list(c) for c in self.palette]}


@dataclasses.dataclass(frozen=True)
class Domain:
  """A named domain: the appearance, the field of view (deg) and the camera speed."""

  appearance: Appearance = dataclasses.field(default_factory=Appearance)
  fov_deg: float = 100.0
  speed: float = 0.05


DOMAINS = {
  "default": Domain(),
  "stained": Domain(
    Appearance(
      palette=((0.32, 0.36, 0.70), (0.55, 0.62, 0.85), (0.30, 0.12, 0.45)),
      vessel_density=2.2,
      vessel_contrast=2.5,
      texture_scale=2.0,
      light_power=0.35,
      specular=3.0,
    ),
    fov_deg=130.0,
    speed=0.08,
  ),
}


def get_domain(name: str) -> Domain:
  """The named domain; ValueError naming the choices for an unknown name."""
  if name not in DOMAINS:
    raise ValueError(f"unknown domain {name!r}; choose one of {sorted(DOMAINS)}")
  return DOMAINS[name]
