"""Shared helpers of the benchmark scripts: timing, peak-memory probes, subprocesses, output."""

from __future__ import annotations

import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from ddl_jax.configs import TINY_MODEL  # noqa: F401  (the network of the `--tiny` smoke runs)

ROOT = Path(__file__).resolve().parents[1]


def cpu_seconds() -> float:
  r = resource.getrusage(resource.RUSAGE_SELF)
  return r.ru_utime + r.ru_stime


def time_calls(fn, repeats: int, warmup: int = 1) -> dict:
  """Median / min wall and process-CPU seconds of `fn()` (which must block until done)."""
  for _ in range(warmup):
    fn()
  wall, cpu = [], []
  for _ in range(repeats):
    c0, t0 = cpu_seconds(), time.perf_counter()
    fn()
    wall.append(time.perf_counter() - t0)
    cpu.append(cpu_seconds() - c0)
  return {
    "median_s": float(np.median(wall)),
    "min_s": float(np.min(wall)),
    "cpu_median_s": float(np.median(cpu)),
    "all_s": [round(w, 4) for w in wall],
  }


def _status_kb(key: str) -> int | None:
  try:
    with open("/proc/self/status") as f:
      for line in f:
        if line.startswith(key + ":"):
          return int(line.split()[1])
  except OSError:
    pass
  return None


class PeakRSS:
  """Extra peak resident memory of this process over a region, in MB.

  Resets the kernel's high-water mark (`/proc/self/clear_refs`, value 5) at the start
  when allowed, so earlier peaks (imports, compilation) do not hide the region's; falls
  back to `getrusage` max RSS otherwise. `extra_mb = peak - RSS at the start`.
  """

  def __enter__(self):
    self.reset = False
    try:
      with open("/proc/self/clear_refs", "w") as f:
        f.write("5")
      self.reset = True
    except OSError:
      pass
    self.start_kb = _status_kb("VmRSS") or 0
    self.maxrss0_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return self

  def __exit__(self, *exc):
    if self.reset and _status_kb("VmHWM") is not None:
      peak_kb = _status_kb("VmHWM")
    else:
      peak_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
      if peak_kb <= self.maxrss0_kb:  # high-water mark from before the region: unknown
        peak_kb = self.start_kb
    self.extra_mb = max(0.0, (peak_kb - self.start_kb) / 1024.0)
    self.start_mb = self.start_kb / 1024.0
    self.peak_mb = peak_kb / 1024.0
    return False


def run_child(script: str, args: list[str], timeout: float = 3600, env: dict | None = None) -> dict:
  """Run `python script --_child ...args` and return the JSON it prints on its last line."""
  e = dict(os.environ)
  e.update(env or {})
  e.setdefault("PYTHONPATH", str(ROOT))
  if str(ROOT) not in e["PYTHONPATH"].split(os.pathsep):
    e["PYTHONPATH"] = str(ROOT) + os.pathsep + e["PYTHONPATH"]
  p = subprocess.run(
    [sys.executable, script, "--_child", *args],
    capture_output=True,
    text=True,
    timeout=timeout,
    env=e,
  )
  if p.returncode != 0:
    raise RuntimeError(f"child {script} {args} failed ({p.returncode}):\n{p.stderr[-4000:]}")
  lines = [l for l in p.stdout.strip().splitlines() if l.startswith("{")]
  return json.loads(lines[-1])


def machine_info() -> dict:
  model = platform.processor() or ""
  try:
    out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
    for line in out.splitlines():
      if line.startswith("Model name:"):
        model = line.split(":", 1)[1].strip()
  except (OSError, subprocess.SubprocessError):
    pass
  info = {"cpu_model": model, "cpu_count": os.cpu_count(), "python": platform.python_version()}
  try:
    import jax
    import jaxlib

    info.update(jax=jax.__version__, jaxlib=jaxlib.__version__)
  except ImportError:
    pass
  try:
    import torch

    info["torch"] = torch.__version__
  except ImportError:
    pass
  try:
    info["loadavg_1m"] = os.getloadavg()[0]
  except OSError:
    pass
  info["XLA_FLAGS"] = os.environ.get("XLA_FLAGS", "")
  return info


def write_json(path: str | None, payload: dict) -> None:
  if not path:
    return
  p = Path(path)
  p.parent.mkdir(parents=True, exist_ok=True)
  p.write_text(json.dumps(payload, indent=2, sort_keys=False) + "\n")


def print_table(headers: list[str], rows: list[list]) -> str:
  """Print (and return) a Markdown table."""

  def fmt(v):
    if isinstance(v, float):
      return f"{v:.3g}" if abs(v) < 1000 else f"{v:.0f}"
    return str(v)

  lines = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
  lines += ["| " + " | ".join(fmt(v) for v in r) + " |" for r in rows]
  text = "\n".join(lines)
  print(text, flush=True)
  return text


def unit_maps(h: int, w: int, c: int, shift=(2, 3), noise: float = 0.3, seed: int = 0):
  """Random unit descriptor maps A and B = A shifted by `shift` (dy, dx) plus noise (float32)."""
  rng = np.random.default_rng(seed)
  a = rng.standard_normal((h, w, c), dtype=np.float32)
  a /= np.linalg.norm(a, axis=-1, keepdims=True)
  b = np.roll(a, shift, axis=(0, 1)) + np.float32(noise / np.sqrt(c)) * rng.standard_normal(
    (h, w, c), dtype=np.float32
  )
  b /= np.linalg.norm(b, axis=-1, keepdims=True)
  return a.astype(np.float32), b.astype(np.float32)


def random_points(n: int, h: int, w: int, seed: int = 1) -> np.ndarray:
  rng = np.random.default_rng(seed)
  return np.stack([rng.integers(0, w, n), rng.integers(0, h, n)], -1).astype(np.float32)


def _blur(x: np.ndarray, sigma: float) -> np.ndarray:
  """Separable Gaussian blur of `(H, W, C)` along H and W (reflect borders)."""
  r = max(1, int(3 * sigma))
  k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2).astype(np.float32)
  k /= k.sum()
  for axis in (0, 1):
    pad = [(0, 0)] * 3
    pad[axis] = (r, r)
    xp = np.pad(x, pad, mode="reflect")
    n = x.shape[axis]
    x = sum(k[i] * np.take(xp, np.arange(i, i + n), axis=axis) for i in range(2 * r + 1))
  return x.astype(np.float32)


def smooth_pair(
  h: int, w: int, c: int, sigma: float = 2.0, white: float = 0.5, noise: float = 0.3, seed: int = 0
):
  """A synthetic image pair's descriptor maps with known dense correspondences.

  Map A is a spatially smooth random field (Gaussian blur `sigma` px, plus a `white`
  fraction of per-pixel noise, as real descriptor maps are: neighbours are similar but
  distinguishable), unit-normalised. Map B is A warped by a smooth integer flow
  `f(p) = (3 + 2 sin(2 pi y / H), 2 + 2 cos(2 pi x / W))`, i.e. `B[p] = A[p - f(p)]`,
  plus `noise` (relative) and re-normalised; pixels whose source falls outside A are fresh
  random data. Returns `a, b, src` where `src (H, W, 2)` int is the (x, y) source in A of
  each B pixel (-1 where none).
  """
  rng = np.random.default_rng(seed)

  def field():
    f = _blur(rng.standard_normal((h, w, c), dtype=np.float32), sigma)
    f /= np.linalg.norm(f, axis=-1, keepdims=True)
    g = rng.standard_normal((h, w, c), dtype=np.float32)
    g /= np.linalg.norm(g, axis=-1, keepdims=True)
    f = f + np.float32(white) * g
    return (f / np.linalg.norm(f, axis=-1, keepdims=True)).astype(np.float32)

  a = field()
  ys, xs = np.mgrid[0:h, 0:w]
  dx = np.rint(3 + 2 * np.sin(2 * np.pi * ys / h)).astype(int)
  dy = np.rint(2 + 2 * np.cos(2 * np.pi * xs / w)).astype(int)
  sx, sy = xs - dx, ys - dy
  ok = (sx >= 0) & (sx < w) & (sy >= 0) & (sy < h)
  b = field()
  b[ok] = a[sy[ok], sx[ok]]
  b = b + np.float32(noise / np.sqrt(c)) * rng.standard_normal((h, w, c), dtype=np.float32)
  b /= np.linalg.norm(b, axis=-1, keepdims=True)
  src = np.where(ok[..., None], np.stack([sx, sy], -1), -1)
  return a, b.astype(np.float32), src


def pair_queries(src: np.ndarray, n: int, seed: int = 1):
  """`n` query points in A with a ground-truth target in B: `(points_a, targets_b)` (x, y)."""
  rng = np.random.default_rng(seed)
  h, w = src.shape[:2]
  ok = np.flatnonzero(src[..., 0].reshape(-1) >= 0)
  pick = rng.choice(ok, size=min(n, ok.size), replace=False)
  tb = np.stack([pick % w, pick // w], -1)
  qa = src.reshape(-1, 2)[pick]
  return qa.astype(np.float32), tb.astype(np.float32)


#: held-out evaluation seeds: never rendered by a benchmark (development seeds: 6000-6023)
EVALUATION_SEEDS = frozenset(range(5000, 5003)) | frozenset(range(7000, 7005))


def parse_seeds(text: str, endoscopy: bool = True) -> list[int]:
  """Seeds from "6000,6002-6005"; endoscopy seeds may not be evaluation seeds (exit 2)."""
  out = []
  for part in filter(None, text.split(",")):
    lo, _, hi = part.partition("-")
    out += list(range(int(lo), int(hi or lo) + 1))
  bad = sorted(set(out) & EVALUATION_SEEDS) if endoscopy else []
  if bad:
    raise SystemExit(f"error: seeds {bad} are evaluation seeds; use development seeds 6000-6023")
  return out


#: the planes test bed's photographs (Debian's opencv-doc): the benchmarks render with these
#: only, so their sequences are the same on every machine that has them
PLANES_TEXTURES = "/usr/share/doc/opencv-doc/examples/data"


def planes_textures(folder: str = PLANES_TEXTURES) -> str:
  """`folder` if it holds photographs, else exit 2 naming it (install opencv-doc)."""
  if not Path(folder).is_dir():
    raise SystemExit(
      f"error: no texture photographs at {folder}: install Debian's opencv-doc, "
      "or pass --textures DIR"
    )
  return folder


#: stage files a refinement run takes over from the same conf's run without it (same options,
#: so they are skipped): with the default `refine_verify="merged"`, the verified database too
REFINE_SHARED = (
  "keypoints.h5",
  "pairs.txt",
  "dense_matches.h5",
  "database.db",
  "database.db.verified",
  "features.h5",
  "matches.h5",
)


def share_stage_files(src: Path, dst: Path, names=REFINE_SHARED) -> None:
  """Copy the finished stage files `names` (and their stamps) of run `src` into run `dst`."""
  import shutil

  if not Path(src).is_dir():
    return
  Path(dst).mkdir(parents=True, exist_ok=True)
  for f in names:
    for g in (f, f + ".meta.json"):
      if (Path(src) / g).exists() and not (Path(dst) / g).exists():
        shutil.copy2(Path(src) / g, Path(dst) / g)
