"""Results of an evaluation: `WORKDIR/results.json` and a paper-style markdown table."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

RESULTS_VERSION = 1

_LABELS = {
  "pck@5": "PCK@5",
  "pck@10": "PCK@10",
  "pck@20": "PCK@20",
  "putative_match_ratio": "Putative match ratio",
  "precision": "Precision",
  "matching_score": "Matching score",
  "registered": "Registered views",
  "total": "Frames",
  "points": "Sparse points",
  "track_length": "Mean track length",
  "distinct_images_per_track": "Distinct images / track",
  "rotation_error_deg": "Rotation error (deg)",
  "rotation_error_deg_centre_aligned": "Rotation error, centre-aligned (deg)",
  "translation_error": "Translation error",
  "correspondences": "Correspondences",
  "features": "#Features",
  "mapping_attempts": "Mapper runs (> 1: retried, no model)",
}
_PERCENT = {"pck@5", "pck@10", "pck@20", "putative_match_ratio", "precision", "matching_score"}


def markdown_table(task: str, results: dict) -> str:
  """Methods as columns, metrics as rows (percentages for ratios), as in the paper."""
  methods = list(results)
  metrics = [k for k in _LABELS if any(k in results[m] for m in methods)]
  lines = [f"| {task} | " + " | ".join(methods) + " |", "|---|" + "---:|" * len(methods)]
  for k in metrics:
    cells = []
    for m in methods:
      v = results[m].get(k)
      if v is None or (isinstance(v, float) and not np.isfinite(v)):
        cells.append("-")
      elif k in _PERCENT:
        cells.append(f"{100 * v:.1f}")
      elif isinstance(v, float) and not float(v).is_integer():
        cells.append(f"{v:.2f}")
      else:
        cells.append(f"{int(v)}")
    label = _LABELS[k] + (" (%)" if k in _PERCENT else "")
    lines.append(f"| {label} | " + " | ".join(cells) + " |")
  return "\n".join(lines) + "\n"


def results_payload(task: str, results: dict, extra: dict | None = None) -> dict:
  """What results.json holds: `{"task", "methods", "format_version", **extra}`."""
  return {"task": task, "methods": results, "format_version": RESULTS_VERSION, **(extra or {})}


def write_results(workdir, task: str, results: dict, extra: dict | None = None) -> Path:
  """`WORKDIR/results.json` (`results_payload`) and `results.md`; returns the JSON's path."""
  workdir = Path(workdir)
  workdir.mkdir(parents=True, exist_ok=True)
  payload = results_payload(task, results, extra)
  tmp = workdir / ".results.json.tmp"
  tmp.write_text(json.dumps(payload, indent=2, default=float))
  tmp.replace(workdir / "results.json")
  (workdir / "results.md").write_text(markdown_table(task, results))
  return workdir / "results.json"
