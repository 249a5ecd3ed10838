"""The documentation's commands and references point at things that exist.

Every figure in the docs names the command that reproduces it, so a renamed script, flag,
config field or API function must not leave a command behind that no longer runs. Checked
statically (nothing is run), in the markdown docs and in the scripts' docstrings: each script
or module a command invokes exists, each `--flag` it passes is one the script defines
(argparse literal, absl flag or `--config.<field>` of the config file the command names),
each `ddl_jax.<name>` in code resolves, each documented signature `ddl_jax.f(a, b=1)` matches
the code (names, order, literal defaults), and each linked or named repository file exists.
"""

from __future__ import annotations

import ast
import importlib
import importlib.util
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [
  ROOT / "README.md",
  *sorted((ROOT / "docs").glob("*.md")),
  *sorted(ROOT.glob("*/README.md")),
]
DOCS = [d for d in DOCS if d.is_file() and "egg-info" not in d.parts[-2]]

_INVOKE = re.compile(
  r"(?:(?:\.venv/bin/)?python3?\s+(?P<mod>-m\s+)?(?P<target>\S+))"
  r"|(?P<bare>(?<![\w/.])(?:experiments|benchmarks)/\w+\.(?:sh|py))"
)
_SEPARATORS = re.compile(r"\s(?:&&|\|\||;|\|)\s")
_PATH = re.compile(
  r"(?<![\w/.-])((?:benchmarks|experiments|configs|ddl_jax|tests|docs)/[\w./-]*\w\.(?:py|sh|md|png|json|txt))"
)


def _code_spans(text: str) -> list[str]:
  """Fenced blocks (one command per logical line) and inline spans of a markdown text."""
  out = []
  for block in re.findall(r"```[^\n]*\n(.*?)```", text, flags=re.S):
    block = block.replace("\\\n", " ")
    out.extend(re.sub(r"\s#\s.*$", "", line) for line in block.splitlines())
  text = re.sub(r"```.*?```", "", text, flags=re.S)
  out.extend(s.replace("\n", " ") for s in re.findall(r"`([^`]+)`", text))
  return [s for s in out if s.strip()]


def _commands(span: str) -> list[tuple[str, bool, list[str]]]:
  """(target, is_module, argument tokens) for each invocation in one code span."""
  hits = list(_INVOKE.finditer(span))
  out = []
  for i, m in enumerate(hits):
    end = hits[i + 1].start() if i + 1 < len(hits) else len(span)
    rest = _SEPARATORS.split(span[m.end() : end])[0]
    target = (m.group("target") or m.group("bare")).rstrip(",;:)")
    out.append((target, bool(m.group("mod")), rest.split()))
  return out


SCRIPTS = sorted(
  [*ROOT.glob("benchmarks/*.py"), *ROOT.glob("experiments/*.py"), *ROOT.glob("configs/*.py")]
  + [ROOT / "train.py", ROOT / "eval.py"]
)


def _docstring_lines(script: Path) -> list[str]:
  """The command lines (`python ...`, `\\`-continued) of a script's module docstring."""
  doc = ast.get_docstring(ast.parse(script.read_text())) or ""
  lines = doc.replace("\\\n", " ").splitlines()
  out = []
  for line in (re.sub(r"\s#\s.*$", "", line) for line in lines):
    spans = re.findall(r"`([^`]+)`", line) or [line]  # a command in prose is in backticks
    out.extend(s for s in spans if re.search(r"python3?\s", s))
  return out


def _all_commands():
  sources = [(doc, _code_spans(doc.read_text())) for doc in DOCS]
  sources += [(script, _docstring_lines(script)) for script in SCRIPTS]
  for doc, spans in sources:
    for span in spans:
      for target, is_module, args in _commands(span):
        yield doc, target, is_module, args


def _script_file(target: str, is_module: bool) -> Path | None:
  """The file a command runs; None for placeholders (`NAME.py`) and foreign programs."""
  if is_module:
    if not target.startswith("ddl_jax"):
      return None
    base = ROOT / Path(*target.split("."))
    for f in (base.with_suffix(".py"), base / "__main__.py"):
      if f.is_file():
        return f
    pytest.fail(f"python -m {target}: no such module")
  if not target.endswith((".py", ".sh")) or Path(target).stem.isupper():
    return None
  return ROOT / target


def _config_fields(config_arg: str) -> set[str]:
  """Dotted field names of `get_config(arg)` of `configs/X.py[:arg]`."""
  path, _, arg = config_arg.partition(":")
  spec = importlib.util.spec_from_file_location("_doc_config", ROOT / path)
  mod = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(mod)
  cfg = mod.get_config(arg) if arg else mod.get_config()

  def walk(d, prefix):
    for k, v in d.items():
      yield prefix + k
      if hasattr(v, "items"):
        yield from walk(v, prefix + k + ".")

  return set(walk(cfg, ""))


def _source_with_imports(script: Path) -> str:
  """A script's text and that of the repository modules it imports (where flags may be defined)."""
  text = script.read_text()
  if script.suffix != ".py":
    return text
  parts = [text]
  for mod in re.findall(r"^\s*(?:from|import)\s+([\w.]+)", text, flags=re.M):
    for f in (script.parent / f"{mod}.py", ROOT / Path(*mod.split(".")).with_suffix(".py")):
      if f.is_file():
        parts.append(f.read_text())
  return "\n".join(parts)


def _flag_problems(script: Path, args: list[str]) -> list[str]:
  source = _source_with_imports(script)
  config = next((a.split("=", 1)[1] for a in args if a.startswith("--config=")), None)
  fields = _config_fields(config) if config else set()
  problems = []
  for a in args:
    if not a.startswith("--") or a == "--":
      continue
    name = a.split("=", 1)[0]
    if name.startswith("--config."):
      if config is None or name[len("--config.") :] not in fields:
        problems.append(f"{name} (config {config})")
    elif name == "--config":
      if not (ROOT / config.partition(":")[0]).is_file():
        problems.append(f"--config={config}: no such file")
    elif script.suffix == ".sh":
      if name not in source:
        problems.append(name)
    elif f'"{name}"' not in source:
      absl = re.search(rf"DEFINE_\w+\(\s*\"{re.escape(name[2:])}\"", source)
      if not absl:
        problems.append(name)
  return problems


def test_the_docs_have_commands_to_check():
  commands = list(_all_commands())
  scripts = {t for _, t, _, _ in commands}
  # The readme and results name some 40 commands; a parser that finds few has broken.
  assert len(commands) > 30 and len(scripts) > 15, (len(commands), sorted(scripts))


def test_every_documented_command_runs_an_existing_script_with_its_flags():
  problems = []
  for doc, target, is_module, args in _all_commands():
    script = _script_file(target, is_module)
    if script is None:
      continue
    if not script.is_file():
      problems.append(f"{doc.name}: {target}: no such file")
      continue
    for p in _flag_problems(script, args):
      problems.append(f"{doc.name}: {target} {p}")
  assert not problems, "\n".join(sorted(set(problems)))


def test_every_ddl_jax_name_in_the_docs_resolves():
  names = set()
  for doc in DOCS:
    for span in _code_spans(doc.read_text()):
      names |= {(doc.name, n) for n in re.findall(r"(?<![\w/.])ddl_jax(?:\.\w+)+", span)}
  problems = []
  for doc, name in sorted(names):
    parts = name.split(".")
    obj, i = None, len(parts)
    while i > 0:  # the longest importable prefix, then attributes
      try:
        obj = importlib.import_module(".".join(parts[:i]))
        break
      except ModuleNotFoundError:
        i -= 1
    for attr in parts[i:]:
      if not hasattr(obj, attr):
        problems.append(f"{doc}: {name}")
        break
      obj = getattr(obj, attr)
  assert not problems, "\n".join(problems)


def test_every_file_the_docs_link_or_name_exists():
  problems = []
  for doc in DOCS:
    text = doc.read_text()
    for link in re.findall(r"\]\(([^)#\s]+)", text):
      if "://" not in link and not (doc.parent / link).exists():
        problems.append(f"{doc.name}: link {link}")
    for path in set(_PATH.findall(text)):
      if not Path(path).stem.isupper() and not (ROOT / path).exists():
        problems.append(f"{doc.name}: {path}")
  assert not problems, "\n".join(sorted(problems))


def test_documented_signatures_match_the_code():
  """`ddl_jax.f(a, b=1)` in a doc: f takes a and b, in that order, and b defaults to 1."""
  import inspect

  problems, checked = [], 0
  for doc in DOCS:
    for span in _code_spans(doc.read_text()):
      for name, params in re.findall(r"^(ddl_jax(?:\.\w+)+)\(([^()]*)\)$", span.strip()):
        obj = importlib.import_module("ddl_jax")
        for attr in name.split(".")[1:]:
          obj = (
            getattr(obj, attr)
            if hasattr(obj, attr)
            else importlib.import_module(f"{obj.__name__}.{attr}")
          )
        sig = inspect.signature(obj)
        names = list(sig.parameters)
        checked += 1
        for p in (p.strip() for p in params.split(",") if p.strip()):
          key, _, default = p.partition("=")
          if not key.isidentifier():  # a call's literal argument (`load("pretrained")`)
            continue
          if key not in sig.parameters:
            problems.append(f"{doc.name}: {name}: no parameter {key!r} (has {names})")
            continue
          want = sig.parameters[key].default
          try:
            doc_default = ast.literal_eval(default) if default else inspect.Parameter.empty
          except ValueError:
            continue  # not a literal (SfMConf()): not compared
          if default and doc_default != want:
            problems.append(f"{doc.name}: {name}: {key}={default}, the code's default {want!r}")
        order = [p.strip().partition("=")[0] for p in params.split(",") if p.strip()]
        order = [k for k in order if k in names]  # (literals and unknown names left out)
        if order != sorted(order, key=names.index):
          problems.append(f"{doc.name}: {name}: parameters out of order {order}")
  assert checked >= 5, checked  # the README's API table
  assert not problems, "\n".join(problems)
