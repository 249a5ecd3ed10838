"""Training logs: `metrics.jsonl` (one JSON object per logged step) and TensorBoard events.

`MetricWriter` writes both, on process 0 only; `last_metrics` reads a workdir's last logged
training and validation values back (what a finished run reports when it is run again).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np


def summary_writer_class():
  """tensorboardX's SummaryWriter, imported without PyTorch.

  tensorboardX imports torch whenever it is installed (only for type hints of its
  torch-tensor inputs; we log numpy values), which costs seconds at start-up. Unless
  torch is already loaded, its import is blocked while tensorboardX loads, then unblocked.
  """
  if "tensorboardX" in sys.modules or "torch" in sys.modules:
    from tensorboardX import SummaryWriter

    return SummaryWriter
  sys.modules["torch"] = None  # `import torch` raises ImportError meanwhile
  try:
    from tensorboardX import SummaryWriter
  finally:
    if sys.modules.get("torch", 0) is None:
      del sys.modules["torch"]
  return SummaryWriter


def _read(jsonl: Path) -> list[dict]:
  if not jsonl.is_file():
    return []
  return [json.loads(line) for line in jsonl.read_text().splitlines() if line.strip()]


class MetricWriter:
  """TensorBoard (tensorboardX, no TensorFlow) + JSON lines; a no-op unless `active`.

  Lines of `metrics.jsonl` from after `resume_step` (written by a run that went on past the
  checkpoint it is resumed from) are dropped, and TensorBoard purges its events after it.
  """

  def __init__(self, workdir, resume_step: int, active: bool = True):
    self.active = active
    self.jsonl = Path(workdir) / "metrics.jsonl"
    self.tb = None
    if not self.active:
      return
    if self.jsonl.exists():
      lines = [line for line in self.jsonl.read_text().splitlines() if line.strip()]
      keep = [line for line in lines if json.loads(line).get("step", 0) <= resume_step]
      self.jsonl.write_text("".join(k + "\n" for k in keep))
    self.tb = summary_writer_class()(str(Path(workdir) / "tensorboard"), purge_step=resume_step + 1)

  def scalars(self, step: int, values: dict, prefix: str = ""):
    if not self.active:
      return
    with self.jsonl.open("a") as f:
      f.write(
        json.dumps({"step": int(step), **{prefix + k: float(v) for k, v in values.items()}}) + "\n"
      )
    for k, v in values.items():
      self.tb.add_scalar(prefix + k, float(v), int(step))

  def image(self, step: int, tag: str, image_rgb: np.ndarray):
    if self.active:
      self.tb.add_image(tag, image_rgb, int(step), dataformats="HWC")

  def close(self):
    if self.tb is not None:
      self.tb.close()


def last_metrics(workdir, step: int | None = None) -> tuple[dict, dict]:
  """`(train, val)`: the last logged `train/` and `val/` values (up to `step`), unprefixed."""
  out = ({}, {})
  for r in _read(Path(workdir) / "metrics.jsonl"):
    if step is not None and r.get("step", 0) > step:
      continue
    for d, prefix in zip(out, ("train/", "val/")):
      vals = {k[len(prefix) :]: v for k, v in r.items() if k.startswith(prefix)}
      if vals:
        d.clear()
        d.update(vals)
  return out
