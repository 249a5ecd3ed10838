"""Targets for `ddl_jax.colmap_child` tests, imported by the child process (tests/ on PYTHONPATH)."""

import json
import os


def crash_unless_stationary_filtered(marker: str, options: dict) -> None:
  """Abort (SIGABRT) like COLMAP's crash, unless the stationary matches are filtered."""
  if not options.get("filter_stationary_matches"):
    os.abort()
  with open(marker, "w") as f:
    json.dump(options, f)


def always_crash(marker: str, options: dict) -> None:
  os.abort()


def stage_was_rerun(**kwargs) -> None:
  raise AssertionError("stage was re-run")


def scripted_mapping(**job) -> None:
  """`ddl_jax.colmap_child.map_worker` under a test's script: the JSON file named by the
  environment's DDL_TEST_MAP_SCRIPT. Each call appends [random_seed, mapper.random_seed,
  database name] to the script's `log`; call k (from 1) aborts if k <= `crash_first`, makes
  no model if k <= `fail_first` or the database is in `fail_db`, maps only the first
  `limits[k - 1]` of `names` if given, else maps as the worker does; if k <= `pointless_first`,
  its models then lose every 3D point (as when COLMAP's filters remove them all)."""
  from pathlib import Path

  import pycolmap

  from ddl_jax.colmap_child import mapper_options

  script = json.loads(Path(os.environ["DDL_TEST_MAP_SCRIPT"]).read_text())
  opts = mapper_options(job["seed"], job["num_threads"], job["fix_intrinsics"], job["options"])
  db = Path(job["db_path"]).name
  with open(script["log"], "a") as f:
    f.write(json.dumps([opts.random_seed, opts.mapper.random_seed, db]) + "\n")
  call = len(Path(script["log"]).read_text().splitlines())
  if call <= script.get("crash_first", 0):
    os.abort()
  if call <= script.get("fail_first", 0) or db in script.get("fail_db", ()):
    return
  limits = script.get("limits", [])
  if call <= len(limits):
    opts.image_names = script["names"][: limits[call - 1]]
  pycolmap.incremental_mapping(job["db_path"], job["image_dir"], job["models_dir"], opts)
  if call <= script.get("pointless_first", 0):
    for d in Path(job["models_dir"]).iterdir():
      rec = pycolmap.Reconstruction(str(d))
      for point_id in list(rec.point3D_ids()):
        rec.delete_point3D(point_id)
      rec.write(str(d))


def script_mapper(monkeypatch, tmp_path, **script):
  """Route `ddl_jax.sfm.run_mapping`'s child to `scripted_mapping` with `script`; returns a
  function giving the calls so far ([seed, mapper seed, database name] each) and clearing
  them with clear=True."""
  from pathlib import Path

  from ddl_jax.sfm import mapping

  Path(tmp_path).mkdir(parents=True, exist_ok=True)
  log = Path(tmp_path) / "mapper_calls.jsonl"
  path = Path(tmp_path) / "mapper_script.json"
  path.write_text(json.dumps({**script, "log": str(log)}))
  monkeypatch.setenv("PYTHONPATH", str(Path(__file__).parent), prepend=os.pathsep)
  monkeypatch.setenv("DDL_TEST_MAP_SCRIPT", str(path))
  monkeypatch.setattr(mapping, "MAP_TARGET", "crash_helpers:scripted_mapping")

  def calls(clear: bool = False, **update):
    out = [json.loads(line) for line in log.read_text().splitlines()] if log.exists() else []
    if clear:
      log.unlink(missing_ok=True)
    if update:
      path.write_text(json.dumps({**json.loads(path.read_text()), **update}))
    return out

  return calls


def report(events_fd: int, lines: list, crash: bool = False) -> None:
  """Write `lines` to the events pipe, then return or abort."""
  with os.fdopen(events_fd, "w", buffering=1) as f:
    for line in lines:
      f.write(line + "\n")
  if crash:
    os.abort()
