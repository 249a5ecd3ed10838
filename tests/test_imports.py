"""The import graph of `ddl_jax/` has no cycle, function-level imports included.

Every module is parsed with `ast` (nothing is imported); every `import` and `from ... import`
statement anywhere in it (module level, functions, methods, `if` blocks) is an edge to the
`ddl_jax` module it names, relative imports resolved. `from PKG import NAME` is an edge to
`PKG.NAME` when that is a module, else to `PKG` itself. A package's `__init__` lazy-export
table (module names as strings) is not an import.
"""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _modules(src: Path, package: str) -> dict[str, Path]:
  """Dotted module name -> file, for every module under `src` (the folder of `package`)."""
  out = {}
  for f in sorted(src.rglob("*.py")):
    parts = list(f.relative_to(src).with_suffix("").parts)
    if parts[-1] == "__init__":
      parts = parts[:-1]
    out[".".join([package, *parts])] = f
  return out


def _imports(name: str, path: Path, modules: dict[str, Path], package: str) -> set[str]:
  """The modules of `package` that module `name` (file `path`) imports, anywhere in it."""
  is_pkg = path.name == "__init__.py"
  here = name if is_pkg else name.rpartition(".")[0]  # the package relative imports start at
  found = set()
  for node in ast.walk(ast.parse(path.read_text(), str(path))):
    if isinstance(node, ast.Import):
      targets = [a.name for a in node.names]
    elif isinstance(node, ast.ImportFrom):
      if node.level:
        base = here.split(".")
        base = base[: len(base) - (node.level - 1)]
        mod = ".".join(base + ([node.module] if node.module else []))
      else:
        mod = node.module or ""
      targets = []
      for a in node.names:
        sub = f"{mod}.{a.name}"
        targets.append(sub if sub in modules else mod)
    else:
      continue
    for t in targets:
      # `import ddl_jax.data.colmap`: that module; a name inside a module: that module
      while t and t not in modules and "." in t:
        t = t.rpartition(".")[0]
      if t in modules and (t == package or t.startswith(package + ".")) and t != name:
        found.add(t)
  return found


def import_graph(src: Path, package: str) -> dict[str, set[str]]:
  modules = _modules(src, package)
  return {m: _imports(m, f, modules, package) for m, f in modules.items()}


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
  """One cycle `[a, b, ..., a]` of the directed graph, or None."""
  state: dict[str, int] = {}  # 1: on the current path, 2: done
  path: list[str] = []

  def visit(n):
    state[n] = 1
    path.append(n)
    for m in sorted(graph.get(n, ())):
      if state.get(m) == 1:
        return path[path.index(m) :] + [m]
      if m not in state:
        found = visit(m)
        if found:
          return found
    path.pop()
    state[n] = 2
    return None

  for n in sorted(graph):
    if n not in state:
      found = visit(n)
      if found:
        return found
  return None


def test_the_checker_sees_function_level_and_relative_imports(tmp_path):
  pkg = tmp_path / "pkg"
  (pkg / "sub").mkdir(parents=True)
  (pkg / "__init__.py").write_text('_EXPORTS = {"f": "a"}\n')
  (pkg / "a.py").write_text("import os\n\n\ndef f():\n  from pkg.sub import b\n  return b\n")
  (pkg / "sub" / "__init__.py").write_text("")
  (pkg / "sub" / "b.py").write_text("from .. import c\n")
  (pkg / "c.py").write_text("class K:\n  def m(self):\n    from .a import f\n    return f\n")
  graph = import_graph(pkg, "pkg")
  assert graph["pkg.a"] == {"pkg.sub.b"} and graph["pkg.sub.b"] == {"pkg.c"}
  assert graph["pkg.c"] == {"pkg.a"} and graph["pkg"] == set()
  assert find_cycle(graph) == ["pkg.a", "pkg.sub.b", "pkg.c", "pkg.a"]
  (pkg / "c.py").write_text("import pkg.sub\n")  # the package, not a module inside it
  graph = import_graph(pkg, "pkg")
  assert graph["pkg.c"] == {"pkg.sub"} and find_cycle(graph) is None


def test_ddl_jax_import_graph_has_no_cycle():
  graph = import_graph(ROOT / "ddl_jax", "ddl_jax")
  assert len(graph) > 30 and "ddl_jax.checkpoints" in graph
  assert "ddl_jax.checkpoints" in graph["ddl_jax.train"]  # edges are found
  cycle = find_cycle(graph)
  assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_checkpoints_and_errors_are_leaves():
  """Model I/O and the error types import nothing that leads back to training or evaluation."""
  graph = import_graph(ROOT / "ddl_jax", "ddl_jax")

  def reach(start):
    seen, todo = set(), [start]
    while todo:
      for m in graph[todo.pop()] - seen:
        seen.add(m)
        todo.append(m)
    return seen

  assert graph["ddl_jax.errors"] == set()
  below = reach("ddl_jax.checkpoints")
  assert not below & {"ddl_jax.train", "ddl_jax.inputs", "ddl_jax.evaluation"}, below
