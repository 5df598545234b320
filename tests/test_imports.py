"""The package's import graph: no cycles, and nothing imports the host loop (swil_jax.train).

Reads the sources with `ast` (nothing is imported), so lazy imports inside functions count
as much as the ones at the top of a file. docs/architecture.md describes the layers.
"""
import ast
import pathlib
import sys

PACKAGE = "swil_jax"
ROOT = pathlib.Path(__file__).resolve().parent.parent / PACKAGE
# The only modules allowed to import swil_jax.train (the entry points above it).
TRAIN_IMPORTERS = {f"{PACKAGE}.cli", f"{PACKAGE}.__main__"}


def _module_name(path: pathlib.Path) -> str:
  parts = list(path.relative_to(ROOT.parent).with_suffix("").parts)
  if parts[-1] == "__init__":
    parts.pop()
  return ".".join(parts)


def _modules() -> dict[str, pathlib.Path]:
  return {_module_name(p): p for p in sorted(ROOT.rglob("*.py"))}


def _target(name: str, modules: dict[str, pathlib.Path]) -> str | None:
  """The package module that `import name` loads last (name or its longest module prefix)."""
  while name:
    if name in modules:
      return name
    name = name.rpartition(".")[0]
  return None


def _imports(module: str, path: pathlib.Path, modules: dict[str, pathlib.Path]
             ) -> dict[str, int]:
  """{imported package module: first line} of every import in the file, at any depth."""
  is_package = path.name == "__init__.py"
  out: dict[str, int] = {}

  def add(name: str | None, line: int):
    target = _target(name, modules) if name else None
    if target is not None and target != module:
      out.setdefault(target, line)

  for node in ast.walk(ast.parse(path.read_text(), str(path))):
    if isinstance(node, ast.Import):
      for alias in node.names:
        add(alias.name, node.lineno)
    elif isinstance(node, ast.ImportFrom):
      if node.level:   # relative: from . import x / from .x import y
        base = module if is_package else module.rpartition(".")[0]
        for _ in range(node.level - 1):
          base = base.rpartition(".")[0]
        source = f"{base}.{node.module}" if node.module else base
      else:
        source = node.module or ""
      for alias in node.names:   # `from pkg import submodule` imports the submodule
        full = f"{source}.{alias.name}"
        add(full if full in modules else source, node.lineno)
    elif (isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", ""))
          == "import_module" and node.args and isinstance(node.args[0], ast.Constant)
          and isinstance(node.args[0].value, str)):
      add(node.args[0].value, node.lineno)
  return out


def import_graph() -> dict[str, dict[str, int]]:
  modules = _modules()
  return {m: _imports(m, p, modules) for m, p in modules.items()}


def find_cycle(graph: dict[str, dict[str, int]]) -> list[str] | None:
  """One cycle [a, b, ..., a] of the directed graph, or None."""
  state: dict[str, int] = {}   # 1: on the DFS stack, 2: finished
  stack: list[str] = []

  def visit(m: str) -> list[str] | None:
    state[m] = 1
    stack.append(m)
    for n in sorted(graph.get(m, {})):
      if state.get(n) == 1:
        return stack[stack.index(n):] + [n]
      if n not in state:
        found = visit(n)
        if found:
          return found
    stack.pop()
    state[m] = 2
    return None

  for m in sorted(graph):
    if m not in state:
      found = visit(m)
      if found:
        return found
  return None


def _describe(cycle: list[str], graph: dict[str, dict[str, int]]) -> str:
  return " -> ".join(f"{a} (line {graph[a][b]})" for a, b in zip(cycle, cycle[1:])) + \
      f" -> {cycle[-1]}"


def test_the_graph_sees_lazy_and_relative_imports(tmp_path, monkeypatch):
  pkg = tmp_path / PACKAGE
  (pkg / "sub").mkdir(parents=True)
  (pkg / "__init__.py").write_text("")
  (pkg / "a.py").write_text("def f():\n  from swil_jax import b\n")
  (pkg / "b.py").write_text("import swil_jax.sub.c as c\n")
  (pkg / "sub" / "__init__.py").write_text("")
  (pkg / "sub" / "c.py").write_text("from ..a import f\nfrom . import d\n")
  (pkg / "sub" / "d.py").write_text("")
  monkeypatch.setattr(sys.modules[__name__], "ROOT", pkg)
  graph = import_graph()
  assert set(graph["swil_jax.a"]) == {"swil_jax.b"}
  assert set(graph["swil_jax.b"]) == {"swil_jax.sub.c"}
  assert set(graph["swil_jax.sub.c"]) == {"swil_jax.a", "swil_jax.sub.d"}
  assert find_cycle(graph) == ["swil_jax.a", "swil_jax.b", "swil_jax.sub.c", "swil_jax.a"]


def test_no_import_cycles():
  graph = import_graph()
  assert len(graph) > 10, f"found only {sorted(graph)} under {ROOT}"
  cycle = find_cycle(graph)
  assert cycle is None, f"import cycle: {_describe(cycle, graph)}"


def test_only_the_entry_points_import_train():
  graph = import_graph()
  train = f"{PACKAGE}.train"
  importers = {m: lines[train] for m, lines in graph.items()
               if train in lines and m not in TRAIN_IMPORTERS}
  assert not importers, (f"{train} is the host loop at the top; only {sorted(TRAIN_IMPORTERS)} "
                         f"may import it, but these do: "
                         + ", ".join(f"{m} (line {n})" for m, n in sorted(importers.items())))



def test_ruff_is_clean():
  """The lint rules of pyproject.toml's [tool.ruff] hold on the whole tree."""
  import shutil
  import subprocess
  root = pathlib.Path(__file__).resolve().parent.parent
  ruff = shutil.which("ruff") or str(pathlib.Path(sys.executable).parent / "ruff")
  out = subprocess.run([ruff, "check", "swil_jax", "tests", "experiments"], cwd=root,
                       capture_output=True, text=True, timeout=120)
  assert out.returncode == 0, out.stdout + out.stderr
