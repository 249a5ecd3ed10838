"""Build the ``sfm_pairs`` TFDS dataset from COLMAP sequence folders.

Usage::

    python -m ddl_jax.data.build --manual_dir SEQS --data_dir OUT [--downsample 4] \
        [--validation_sequences seqA,seqB | --validation_fraction 0.2] [--config_name NAME]
    python -m ddl_jax.data.build --synthetic 4 --data_dir OUT     # synthetic sequences first

``SEQS`` holds one sequence folder per sub-folder (``images/``, ``sparse/0``, optional
``mask.png``; see docs/CONVENTIONS.md). Read the result with
``ddl_jax.data.tfds_sfm_pairs.load_tfds_sequences(OUT, split, config_name)``.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
from pathlib import Path


def _size(text: str) -> tuple[int, int]:
  h, w = text.lower().split("x")
  return int(h), int(w)


def parse_args(argv=None) -> argparse.Namespace:
  p = argparse.ArgumentParser(
    prog="python -m ddl_jax.data.build", description=__doc__.split("\n\n")[0]
  )
  p.add_argument("--manual_dir", type=Path, help="folder of sequence folders")
  p.add_argument("--data_dir", type=Path, required=True, help="TFDS data dir to write")
  p.add_argument(
    "--config_name", default="default", help="name of this build (TFDS builder config)"
  )
  p.add_argument(
    "--synthetic",
    type=int,
    default=0,
    metavar="N",
    help="first generate N synthetic sequences (ddl_jax.data.synthetic) and build from them",
  )
  p.add_argument("--synthetic_frames", type=int, default=30, help="frames per synthetic sequence")
  p.add_argument("--synthetic_size", type=_size, default=(256, 320), help="synthetic HxW")
  p.add_argument("--seed", type=int, default=0, help="seed of the first synthetic sequence")
  p.add_argument("--downsample", type=int, default=1, help="integer downsampling factor (paper: 4)")
  p.add_argument("--stride", type=int, default=32, help="crop to multiples of this (0 = no crop)")
  p.add_argument("--target_size", type=_size, default=None, help="exact crop HxW, e.g. 256x320")
  p.add_argument("--sparse_subdir", default="sparse/0")
  p.add_argument("--mask_name", default="mask.png")
  p.add_argument(
    "--inlier_percentage",
    type=float,
    default=None,
    help="outlier pruning by depth^2 x brightness (e.g. 0.99); default off",
  )
  p.add_argument("--outlier_frame_fraction", type=float, default=0.5)
  p.add_argument("--validation_sequences", default="", help="comma-separated sequence names")
  p.add_argument("--validation_fraction", type=float, default=0.0)
  args = p.parse_args(argv)
  if args.manual_dir is None and args.synthetic <= 0:
    p.error("give --manual_dir or --synthetic N")
  return args


def generate_synthetic(
  out_dir: Path, n: int, frames: int, size: tuple[int, int], seed: int
) -> None:
  """Write ``n`` synthetic sequences ``synth_000`` ... into ``out_dir``."""
  try:
    from ddl_jax.data import synthetic
  except ImportError as err:
    raise SystemExit(f"--synthetic needs ddl_jax.data.synthetic ({err})") from err
  from tqdm import tqdm

  for k in tqdm(range(n), desc="synthetic sequences", unit="seq"):
    synthetic.generate_sequence(
      out_dir / f"synth_{k:03d}", seed=seed + k, frames=frames, height=size[0], width=size[1]
    )


def main(argv=None) -> int:
  args = parse_args(argv)
  from ddl_jax.data.colmap import ProcessingConfig
  from ddl_jax.data.tfds_sfm_pairs import SfmPairsConfig, build_tfds

  processing = ProcessingConfig(
    downsample=args.downsample,
    stride=args.stride or None,
    target_size=args.target_size,
    sparse_subdir=args.sparse_subdir,
    mask_name=args.mask_name,
    inlier_percentage=args.inlier_percentage,
    outlier_frame_fraction=args.outlier_frame_fraction,
  )
  val = tuple(s for s in args.validation_sequences.split(",") if s)
  config = SfmPairsConfig(
    name=args.config_name,
    processing=processing,
    validation_sequences=val,
    validation_fraction=args.validation_fraction,
  )
  # the folders this build would create: removed again if it fails (nothing half-made is left)
  new = [
    d
    for d in (
      args.data_dir,
      args.data_dir / "downloads",
      args.data_dir / "sfm_pairs",
      args.data_dir / "sfm_pairs" / args.config_name,
    )
    if not d.exists()
  ]
  try:
    with tempfile.TemporaryDirectory(prefix="ddl_synthetic_") as tmp:
      manual = args.manual_dir
      if args.synthetic > 0:
        manual = Path(tmp)
        generate_synthetic(
          manual, args.synthetic, args.synthetic_frames, args.synthetic_size, args.seed
        )
      builder = build_tfds(manual, args.data_dir, config)
  except BaseException:
    for d in new:  # shallowest first: a removed folder takes the newer ones inside it along
      shutil.rmtree(d, ignore_errors=True)
    raise
  for name, split in builder.info.splits.items():
    print(f"{name}: {split.num_examples} records")
  print(f"built sfm_pairs/{args.config_name} in {builder.data_dir}")
  return 0


def cli(argv=None) -> int:
  """`main` for the command line: bad input is one line naming it and exit status 2."""
  from ddl_jax.errors import DDLError

  try:
    return main(argv)
  except (DDLError, FileNotFoundError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 2


if __name__ == "__main__":
  sys.exit(cli())
